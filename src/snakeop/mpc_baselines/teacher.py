"""Teachers: privileged optimisers that produce the target correction fields u*(s).

Every teacher maps a `PlantState` (a MuJoCo full-physics state plus the gait's phase
state) in a known scene to a correction field in the compact `FieldBasis`, and every
label is checked in MuJoCo before it is accepted (`check_label`):

* the field, applied open loop from the state it was computed for over the check
  horizon (twice the solve horizon), must beat both the nominal gait (zero field) and
  the best constant-amplitude gait (the best of a grid of uniform ΔA, no phase or
  impedance change) on centreline progress; the outcome and margins are stored.

Teachers:

* `ShootingTeacher` — the cross-entropy method over the basis coefficients, scored by
  batched `mujoco.rollout` in the true plant (privileged: it simulates the scene);
* `snakeop.mpc_baselines.ocp.OCPTeacher` — the CasADi optimal-control problem on the
  Pinocchio-derived model with smooth contacts (same interface).

Objective (Eq. 4's terms, as available to each teacher): progress speed, minus
λ_r ∫(∂_s u)² ds (exact in the Legendre basis), minus an actuator-margin penalty on
amplitudes near the saturation limit.

Labels of the shooting teacher are a function of the scene and the state, not of the
random seed: each solve runs ``n_restarts`` independent CEM restarts (seeds
``(seed, restart)``, fresh per solve, no warm start carried between solves), pools
every candidate it scored, and among the near-optimal ones (objective within
``near_opt_tol_m_s`` of the best) returns the one closest to zero correction (smallest
coefficient norm), after trying that one shrunk towards zero (``shrink_fractions``).
The CEM's local optima thus collapse to one unimodal choice: the least correction that
is as good as the best found.

Labels respect the output bounds (`CorrectionBounds`): every candidate's coefficients
are *bounded so that the field stays inside* — each channel's coefficients are scaled
down by max_s |u_c(s)| / bound_c where the field exceeds it (`bound_coefs`, max over a
dense s-grid that contains the dataset grid) — so the field the teacher scores is the
one the pipeline executes and the one stored, with no clip-and-refit mismatch.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np

from snakeop.core.bounds import CorrectionBounds
from snakeop.dynamics.scene import Scene
from snakeop.mpc_baselines.field_basis import FieldBasis, FieldEvaluator, PlantState

__all__ = ["TeacherConfig", "TeacherResult", "LabelCheck", "ShootingTeacher", "check_label", "check_bend_label",
           "roughness_matrix", "bound_coefs", "BOUND_GRID", "CONST_TIE_M"]

#: progress (m) within which a label ties the best constant amplitude in the check (the
#: rollouts of one field from one state agree to well below this)
CONST_TIE_M = 1e-3

#: body coordinates where `bound_coefs` enforces the bounds: 249 points, containing the
#: 32-point dataset grid (k / 31) and the ends
BOUND_GRID = np.linspace(0.0, 1.0, 31 * 8 + 1)


@dataclass(frozen=True)
class TeacherConfig:
    """Settings shared by the teachers.

    Attributes:
        horizon_s: optimisation horizon (s), a fraction of a gait cycle up to a few cycles.
        skip_s: start-up part of the horizon not scored (steady-state progress).
        n_coef: basis polynomials per channel.
        population, iterations, elite_frac: CEM settings (shooting teacher).
        coef_bound: |coefficient| bound.
        lambda_rough: weight of ∫(∂_s u)² (per unit coefficient scale).
        lambda_margin: weight of the amplitude-margin penalty.
        check_factor: check horizon = check_factor × horizon_s.
        const_amp_grid: uniform ΔA coefficients tried as the constant-amplitude baseline.
        seed: base seed; restart r of every solve draws from ``default_rng((seed, r))``.
        n_restarts: independent CEM restarts per solve (shooting teacher); 0 with a grid
            stage: the grid alone (then the label is deterministic: no random draw at all).
        near_opt_tol_m_s: candidates whose objective is within this of the best (m/s)
            count as near-optimal; the smallest-norm one is the label (0: the best).
        shrink_fractions: fractions of the chosen label tried as well (towards zero).
        grid_amp, grid_phase: a deterministic first stage: every pair of constant (P_0)
            corrections (ΔA, Δφ), given as fractions of the ΔA and Δφ bounds, is scored, and
            the CEM restarts start from the best pair; empty: no grid stage (restarts start
            from zero or the warm start).
        polish_passes: deterministic simplification passes after the choice: each pass tries
            the label with one coefficient set to zero or halved (every coefficient in one
            batch) and keeps the smallest-norm try that stays near-optimal; stops when none does.
        restart_sigma: initial CEM std of the restarts.
        accept_margin_m: the check's margin (m). With a margin, a correcting label is accepted
            when it beats the nominal by more than this on the check horizon and no constant
            amplitude does better (within `CONST_TIE_M`: the label may itself be a constant
            ΔA, which cannot beat itself); a zero label ("keep the nominal") is accepted when
            no constant amplitude beats the nominal by the margin. 0: the first landing's
            strict rule (beat both; a zero label is never accepted).
    """

    horizon_s: float = 4.0
    skip_s: float = 1.0
    n_coef: int = 3
    population: int = 12
    iterations: int = 4
    elite_frac: float = 0.25
    coef_bound: float = 1.5
    lambda_rough: float = 2e-4
    lambda_margin: float = 2e-3
    check_factor: float = 2.0
    const_amp_grid: tuple[float, ...] = (-1.4, -1.0, -0.6, -0.3, 0.3)
    seed: int = 0
    n_restarts: int = 1
    near_opt_tol_m_s: float = 0.0
    shrink_fractions: tuple[float, ...] = ()
    grid_amp: tuple[float, ...] = ()
    grid_phase: tuple[float, ...] = ()
    restart_sigma: float = 0.6
    polish_passes: int = 0
    accept_margin_m: float = 0.0

    def __post_init__(self) -> None:
        if not 0 < self.horizon_s <= 20:
            raise ValueError(f"horizon_s={self.horizon_s} is outside its valid range (0, 20]")
        if not 0 <= self.skip_s < self.horizon_s:
            raise ValueError(f"skip_s={self.skip_s} must be in [0, horizon_s)")
        if self.population < 4 or self.iterations < 1:
            raise ValueError("population must be >= 4 and iterations >= 1")
        if not 0 <= self.n_restarts <= 64:
            raise ValueError(f"n_restarts={self.n_restarts} is outside its valid range [0, 64]")
        if self.n_restarts == 0 and not (self.grid_amp and self.grid_phase):
            raise ValueError("n_restarts=0 (no CEM) needs a grid stage (grid_amp and grid_phase)")
        if not 0.0 <= self.near_opt_tol_m_s <= 1.0:
            raise ValueError(f"near_opt_tol_m_s={self.near_opt_tol_m_s} is outside its valid range [0, 1] (m/s)")
        if not 0.0 <= self.accept_margin_m <= 1.0:
            raise ValueError(f"accept_margin_m={self.accept_margin_m} is outside its valid range [0, 1] (m)")
        if not 0 <= self.polish_passes <= 32:
            raise ValueError(f"polish_passes={self.polish_passes} is outside its valid range [0, 32]")
        if not all(-1.0 <= f <= 1.0 for f in (*self.grid_amp, *self.grid_phase)):
            raise ValueError("grid_amp and grid_phase are fractions of the bounds, in [-1, 1]")
        if not all(0.0 <= f < 1.0 for f in self.shrink_fractions):
            raise ValueError(f"shrink_fractions={self.shrink_fractions} must lie in [0, 1)")


@dataclass
class LabelCheck:
    """The MuJoCo check of one label (progress in m over the check horizon)."""

    accepted: bool
    progress_label: float
    progress_nominal: float
    progress_best_const: float
    best_const_coef: float
    horizon_s: float
    # a bend label's check (`check_bend_label`): the nominal wave with the rule's bend and
    # with none; ``progress_nominal`` is the better of the two
    progress_rule: float | None = None
    progress_no_bend: float | None = None

    @property
    def margin_m(self) -> float:
        return self.progress_label - max(self.progress_nominal, self.progress_best_const)


@dataclass
class TeacherResult:
    coefs: np.ndarray  # (3, n_coef)
    objective: float
    status: str  # "solved" | "max_iter" | "failed: ..."
    solve_time_s: float
    n_evals: int
    iterations: int
    speed_m_s: float
    teacher: str
    check: LabelCheck | None = None
    extra: dict = field(default_factory=dict)
    # the curvature channel (a teacher that bends): the bend gain g on the rule's bend, and
    # the label's travelling offsets g u_i (rad, (n_joints,)); None: the label does not bend
    gain: float | None = None
    offsets_rad: np.ndarray | None = None

    @property
    def converged(self) -> bool:
        return self.status == "solved"

    def to_dict(self) -> dict:
        d = asdict(self)
        d["coefs"] = self.coefs.tolist()
        if self.offsets_rad is not None:
            d["offsets_rad"] = np.asarray(self.offsets_rad).tolist()
        return d


def roughness_matrix(basis: FieldBasis, n_quad: int = 64) -> np.ndarray:
    """R (n_coef, n_coef) with ∫_0^1 (d/ds Σ c_k P_k(2s-1))² ds = cᵀ R c (Gauss-Legendre)."""
    x, w = np.polynomial.legendre.leggauss(n_quad)
    s = 0.5 * (x + 1)
    D = np.stack([2.0 * np.polynomial.legendre.Legendre.basis(k).deriv()(2 * s - 1) for k in range(basis.n_coef)], -1)
    return (D * (0.5 * w)[:, None]).T @ D


def bound_coefs(coefs: np.ndarray, basis: FieldBasis, bounds: CorrectionBounds) -> np.ndarray:
    """Coefficients (..., 3, n_coef) scaled per channel so that |u_c(s)| <= bound_c on `BOUND_GRID`.

    A channel already inside is unchanged; one outside is scaled by bound_c / max_s |u_c(s)|
    (its shape kept, its peak on the bound).
    """
    c = np.asarray(coefs, dtype=float)
    peak = np.max(np.abs(basis.field(c, BOUND_GRID)), axis=-1)  # (..., 3)
    b = np.asarray(bounds.magnitudes, dtype=float)
    factor = np.where(peak > b, b / np.maximum(peak, 1e-300), 1.0)
    return c * factor[..., None]


def _penalties(coefs: np.ndarray, basis: FieldBasis, R: np.ndarray, cfg: TeacherConfig, amp0: float,
               amp_limit: float, joint_B: np.ndarray) -> np.ndarray:
    """Roughness and margin penalties of candidates (B, 3, n_coef)."""
    scale = np.asarray(basis.scale)
    rough = np.einsum("bck,kl,bcl,c->b", coefs, R, coefs, scale**2)
    amp = amp0 + (coefs[:, 0] @ joint_B.T) * scale[0]
    margin = np.mean(np.maximum(np.abs(amp) - 0.8 * amp_limit, 0.0) ** 2, axis=1)
    return cfg.lambda_rough * rough + cfg.lambda_margin * margin


def check_label(ev: FieldEvaluator, state: PlantState, coefs: np.ndarray, cfg: TeacherConfig) -> LabelCheck:
    """Apply the label in MuJoCo from its state and compare with nominal and constant amplitude."""
    nb = ev.basis.n_coef
    grid = list(cfg.const_amp_grid)
    C = np.zeros((2 + len(grid), 3, nb))
    C[0] = coefs
    for j, a in enumerate(grid):
        C[2 + j, 0, 0] = a
    H = cfg.check_factor * cfg.horizon_s
    r = ev.evaluate(state, C, horizon_s=H)
    p = r["progress_m"]
    j = int(np.argmax(p[2:]))
    return LabelCheck(accepted=_accepted(p[0], p[1], p[2 + j], not np.any(np.asarray(coefs)), cfg.accept_margin_m),
                      progress_label=float(p[0]), progress_nominal=float(p[1]), progress_best_const=float(p[2 + j]),
                      best_const_coef=float(grid[j]), horizon_s=H)


def _accepted(label: float, nominal: float, best_const: float, keeps_nominal: bool, m: float) -> bool:
    """The acceptance rule of a label's check (progress in m over the check horizon)."""
    if m == 0:  # the first landing's strict rule
        return bool(label > nominal and label > best_const)
    if keeps_nominal:  # "keep the nominal": confirmed if no constant ΔA beats it by m
        return bool(nominal >= best_const - m)
    # a correction: beats the nominal by m, and no constant ΔA does better (the label may be one)
    return bool(label > nominal + m and label >= best_const - CONST_TIE_M)


def check_bend_label(ev: FieldEvaluator, state: PlantState, coefs: np.ndarray, offsets_rad: np.ndarray,
                     unit_offsets_rad: np.ndarray, cfg: TeacherConfig) -> LabelCheck:
    """`check_label` for a label that bends: the field with its travelling offsets ``offsets_rad``.

    The nominal it must beat is the better of the nominal wave with the rule's bend
    (``unit_offsets_rad``, what the steering controllers do) and with no bend; the
    constant amplitudes carry the rule's bend. A label that is the rule itself (no field,
    offsets equal to the rule's) "keeps the nominal". Held offsets go through the gait's
    own clip and rate limit (`FieldEvaluator.controls`)."""
    nb = ev.basis.n_coef
    unit = np.asarray(unit_offsets_rad, dtype=float)
    offs = np.asarray(offsets_rad, dtype=float)
    grid = list(cfg.const_amp_grid)
    C = np.zeros((3 + len(grid), 3, nb))
    C[0] = coefs
    for j, a in enumerate(grid):
        C[3 + j, 0, 0] = a
    T = np.tile(unit, (len(C), 1))
    T[0], T[2] = offs, 0.0
    H = cfg.check_factor * cfg.horizon_s
    p = ev.evaluate(state, C, horizon_s=H, travel_offsets=T)["progress_m"]
    j = int(np.argmax(p[3:]))
    nominal = max(p[1], p[2])
    keeps = not np.any(np.asarray(coefs)) and np.array_equal(offs, unit)
    return LabelCheck(accepted=_accepted(p[0], nominal, p[3 + j], keeps, cfg.accept_margin_m),
                      progress_label=float(p[0]), progress_nominal=float(nominal), progress_best_const=float(p[3 + j]),
                      best_const_coef=float(grid[j]), horizon_s=H, progress_rule=float(p[1]),
                      progress_no_bend=float(p[2]))


class ShootingTeacher:
    """CEM over the field basis, scored in MuJoCo (privileged); restarts, min-norm choice, bounded labels.

    Args:
        scene: the scene (simulated).
        config: the teacher's settings.
        basis: the field basis.
        bounds: output bounds every candidate field is kept inside (`bound_coefs`); the
            pipeline that executes the labels must use the same (default `CorrectionBounds()`).
        nthread: rollout threads.
    """

    name = "shooting"

    def __init__(self, scene: Scene, *, config: TeacherConfig = TeacherConfig(), basis: FieldBasis | None = None,
                 bounds: CorrectionBounds | None = None, nthread: int = 1) -> None:
        self.scene = scene
        self.config = config
        self.basis = basis or FieldBasis(n_coef=config.n_coef)
        self.bounds = bounds or CorrectionBounds()
        n_shrink = len(config.shrink_fractions)
        n_grid = len(config.grid_amp) * len(config.grid_phase)
        self.evaluator = FieldEvaluator(scene, basis=self.basis,
                                        max_batch=max(config.population, 2 + len(config.const_amp_grid), n_shrink,
                                                      n_grid, 2 * 3 * self.basis.n_coef),
                                        nthread=nthread)
        self.R = roughness_matrix(self.basis)

    def _objective(self, state: PlantState, C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Objective and speed (m/s) of candidates (B, 3, n_coef), in batches of the evaluator's size."""
        cfg = self.config
        n = len(self.evaluator.models)
        v = np.concatenate([self.evaluator.evaluate(state, C[i:i + n], horizon_s=cfg.horizon_s,
                                                    skip_s=cfg.skip_s)["speed_m_s"] for i in range(0, len(C), n)])
        J = v - _penalties(C, self.basis, self.R, cfg, self.scene.snake.gait.amplitude_rad,
                           state.gait.limits.limit_rad, self.evaluator.joint_B)
        return J, v

    def _cem(self, state: PlantState, mu: np.ndarray, rng: np.random.Generator):
        """One CEM restart from mean ``mu``: every scored candidate, objective, speed; the best-so-far history."""
        cfg, nb = self.config, self.basis.n_coef
        sigma = np.full((3, nb), cfg.restart_sigma)
        n_elite = max(2, int(round(cfg.elite_frac * cfg.population)))
        Cs, Js, Vs, history = [], [], [], []
        best = -np.inf
        for it in range(cfg.iterations):
            C = np.clip(mu + sigma * rng.standard_normal((cfg.population, 3, nb)), -cfg.coef_bound, cfg.coef_bound)
            if it == 0:
                C[0] = 0.0  # the nominal gait is always a candidate
                C[1] = mu
            C = bound_coefs(C, self.basis, self.bounds)
            J, v = self._objective(state, C)
            Cs.append(C), Js.append(J), Vs.append(v)
            best = max(best, float(J.max()))
            history.append(best)
            elite = C[np.argsort(-J)[:n_elite]]
            mu = 0.2 * mu + 0.8 * elite.mean(axis=0)
            sigma = np.maximum(0.3 * sigma + 0.7 * elite.std(axis=0), 0.05)
        return np.concatenate(Cs), np.concatenate(Js), np.concatenate(Vs), history

    def _pick(self, C: np.ndarray, J: np.ndarray) -> int:
        """Index of the smallest-norm candidate within ``near_opt_tol_m_s`` of the best (ties: higher J)."""
        near = np.flatnonzero(J >= J.max() - self.config.near_opt_tol_m_s)
        norms = np.linalg.norm(C[near].reshape(len(near), -1), axis=1)
        order = np.lexsort((-J[near], np.round(norms, 12)))
        return int(near[order[0]])

    def solve(self, state: PlantState, *, warm: np.ndarray | None = None, check: bool = True,
              proposals: np.ndarray | None = None) -> TeacherResult:
        """The label for ``state``: a function of the scene, the state and the config (seed included).

        Args:
            state: the plant state.
            warm: (3, n_coef) start of the first CEM restart.
            check: run `check_label`.
            proposals: (K, 3, n_coef) candidates from another stage (e.g. the OCP's field,
                `ProposedGridTeacher`), bounded like every candidate and scored in the same
                pool, so the near-optimal, smallest-norm rule chooses among them too.

        The result's ``extra["source"]`` says which stage the chosen candidate came from:
        "grid", "cem", "proposal", or one of them + "+shrink" / "+polish".
        """
        cfg, nb = self.config, self.basis.n_coef
        t0 = time.perf_counter()
        mu0 = np.zeros((3, nb)) if warm is None else np.asarray(warm, dtype=float).reshape(3, nb)
        pools, histories, sources = [], [], []
        start = np.zeros((3, nb))
        if cfg.grid_amp and cfg.grid_phase:  # deterministic stage: constant (ΔA, Δφ) pairs
            G = np.zeros((len(cfg.grid_amp) * len(cfg.grid_phase), 3, nb))
            ba, bp = self.bounds.amp_rad / self.basis.scale[0], self.bounds.phase_rad / self.basis.scale[1]
            ga, gp = np.meshgrid(np.asarray(cfg.grid_amp) * ba, np.asarray(cfg.grid_phase) * bp, indexing="ij")
            G[:, 0, 0], G[:, 1, 0] = ga.ravel(), gp.ravel()
            G = bound_coefs(G, self.basis, self.bounds)
            Jg, Vg = self._objective(state, G)
            pools.append((G, Jg, Vg))
            sources += ["grid"] * len(G)
            start = G[int(np.argmax(Jg))]
        if proposals is not None:
            P = np.asarray(proposals, dtype=float)
            if P.ndim != 3 or P.shape[1:] != (3, nb) or not np.all(np.isfinite(P)):
                raise ValueError(f"proposals must be finite (K, 3, {nb}) coefficients, got shape {P.shape}")
            P = bound_coefs(P, self.basis, self.bounds)
            Jp, Vp = self._objective(state, P)
            pools.append((P, Jp, Vp))
            sources += ["proposal"] * len(P)
        for r in range(cfg.n_restarts):
            # restart 0 starts from the warm start (if any), the others from the grid's best (or zero)
            C, J, V, hist = self._cem(state, mu0 if (r == 0 and warm is not None) else start,
                                      np.random.default_rng((cfg.seed, r)))
            pools.append((C, J, V))
            sources += ["cem"] * len(C)
            histories.append(hist)
        C, J, V = (np.concatenate(x) for x in zip(*pools))
        n_evals = len(J)
        if cfg.shrink_fractions:
            i = self._pick(C, J)
            Cs = bound_coefs(np.array([f * C[i] for f in cfg.shrink_fractions]), self.basis, self.bounds)
            Js, Vs = self._objective(state, Cs)
            C, J, V = np.concatenate([C, Cs]), np.concatenate([J, Js]), np.concatenate([V, Vs])
            sources += [sources[i].split("+")[0] + "+shrink"] * len(Cs)
            n_evals += len(Js)
        i = self._pick(C, J)
        j_best = float(J.max())
        for _ in range(cfg.polish_passes):
            c = C[i]
            tries = []
            for ch in range(3):
                for k in range(nb):
                    if c[ch, k] != 0.0:
                        for f in (0.0, 0.5):
                            t = c.copy()
                            t[ch, k] *= f
                            tries.append(t)
            if not tries:
                break
            T = np.array(tries)
            Jt, Vt = self._objective(state, T)
            n_evals += len(Jt)
            C, J, V = np.concatenate([C, T]), np.concatenate([J, Jt]), np.concatenate([V, Vt])
            sources += [sources[i].split("+")[0] + "+polish"] * len(T)
            if J.max() > j_best:  # a simplification raised the best: choose again over the whole pool
                j_best = float(J.max())
                if J[i] < j_best - cfg.near_opt_tol_m_s:
                    i = self._pick(C, J)
                    continue
            ok = np.flatnonzero(Jt >= j_best - cfg.near_opt_tol_m_s)
            if ok.size == 0:
                break
            nrm = np.linalg.norm(T[ok].reshape(len(ok), -1), axis=1)
            if nrm.min() >= np.linalg.norm(c) - 1e-12:
                break
            i = len(J) - len(Jt) + int(ok[np.argmin(nrm)])
        # converged: in every restart the last iteration improved the best objective by < 1 mm/s
        # (a grid-only solve is exhaustive over its grid: solved)
        status = ("solved" if all(len(h) < 2 or h[-1] - h[-2] < 1e-3 for h in histories) else "max_iter")
        res = TeacherResult(coefs=C[i].copy(), objective=float(J[i]), status=status, solve_time_s=0.0,
                            n_evals=n_evals, iterations=cfg.iterations if cfg.n_restarts else 0, speed_m_s=float(V[i]), teacher=self.name,
                            extra={"history": histories[0] if histories else [], "histories": histories, "best_objective": float(J.max()),
                                   "n_near_optimal": int(np.sum(J >= J.max() - cfg.near_opt_tol_m_s)),
                                   "source": sources[i]})
        if check:
            res.check = check_label(self.evaluator, state, res.coefs, cfg)
        res.solve_time_s = time.perf_counter() - t0
        return res
