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
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np

from snakeop.dynamics.scene import Scene
from snakeop.mpc_baselines.field_basis import FieldBasis, FieldEvaluator, PlantState

__all__ = ["TeacherConfig", "TeacherResult", "LabelCheck", "ShootingTeacher", "check_label", "roughness_matrix"]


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

    def __post_init__(self) -> None:
        if not 0 < self.horizon_s <= 20:
            raise ValueError(f"horizon_s={self.horizon_s} is outside its valid range (0, 20]")
        if not 0 <= self.skip_s < self.horizon_s:
            raise ValueError(f"skip_s={self.skip_s} must be in [0, horizon_s)")
        if self.population < 4 or self.iterations < 1:
            raise ValueError("population must be >= 4 and iterations >= 1")


@dataclass
class LabelCheck:
    """The MuJoCo check of one label (progress in m over the check horizon)."""

    accepted: bool
    progress_label: float
    progress_nominal: float
    progress_best_const: float
    best_const_coef: float
    horizon_s: float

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

    @property
    def converged(self) -> bool:
        return self.status == "solved"

    def to_dict(self) -> dict:
        d = asdict(self)
        d["coefs"] = self.coefs.tolist()
        return d


def roughness_matrix(basis: FieldBasis, n_quad: int = 64) -> np.ndarray:
    """R (n_coef, n_coef) with ∫_0^1 (d/ds Σ c_k P_k(2s-1))² ds = cᵀ R c (Gauss-Legendre)."""
    x, w = np.polynomial.legendre.leggauss(n_quad)
    s = 0.5 * (x + 1)
    D = np.stack([2.0 * np.polynomial.legendre.Legendre.basis(k).deriv()(2 * s - 1) for k in range(basis.n_coef)], -1)
    return (D * (0.5 * w)[:, None]).T @ D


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
    best_const = float(max(p[2 + j], p[1]))
    return LabelCheck(accepted=bool(p[0] > p[1] and p[0] > p[2 + j]), progress_label=float(p[0]),
                      progress_nominal=float(p[1]), progress_best_const=float(p[2 + j]),
                      best_const_coef=float(grid[j]), horizon_s=H)


class ShootingTeacher:
    """CEM over the field basis, scored in MuJoCo (privileged)."""

    name = "shooting"

    def __init__(self, scene: Scene, *, config: TeacherConfig = TeacherConfig(), basis: FieldBasis | None = None,
                 nthread: int = 1) -> None:
        self.scene = scene
        self.config = config
        self.basis = basis or FieldBasis(n_coef=config.n_coef)
        self.evaluator = FieldEvaluator(scene, basis=self.basis, max_batch=max(config.population,
                                                                                 2 + len(config.const_amp_grid)),
                                        nthread=nthread)
        self.R = roughness_matrix(self.basis)
        self.rng = np.random.default_rng(config.seed)
        self._warm: np.ndarray | None = None

    def solve(self, state: PlantState, *, warm: np.ndarray | None = None, check: bool = True) -> TeacherResult:
        cfg, nb = self.config, self.basis.n_coef
        t0 = time.perf_counter()
        sp = self.scene.snake
        lim = state.gait.limits.limit_rad
        mu = np.zeros((3, nb)) if warm is None else np.asarray(warm, dtype=float).reshape(3, nb)
        if warm is None and self._warm is not None:
            mu = self._warm.copy()
        sigma = np.full((3, nb), 0.6)
        n_elite = max(2, int(round(cfg.elite_frac * cfg.population)))
        best_c, best_j, best_v = np.zeros((3, nb)), -np.inf, 0.0
        n_evals = 0
        history = []
        for it in range(cfg.iterations):
            C = np.clip(mu + sigma * self.rng.standard_normal((cfg.population, 3, nb)), -cfg.coef_bound, cfg.coef_bound)
            if it == 0:
                C[0] = 0.0  # the nominal gait is always a candidate
                C[1] = mu
            r = self.evaluator.evaluate(state, C, horizon_s=cfg.horizon_s, skip_s=cfg.skip_s)
            n_evals += cfg.population
            J = r["speed_m_s"] - _penalties(C, self.basis, self.R, cfg, sp.gait.amplitude_rad, lim,
                                            self.evaluator.joint_B)
            order = np.argsort(-J)
            if J[order[0]] > best_j:
                best_j, best_c, best_v = float(J[order[0]]), C[order[0]].copy(), float(r["speed_m_s"][order[0]])
            history.append(best_j)
            elite = C[order[:n_elite]]
            mu = 0.2 * mu + 0.8 * elite.mean(axis=0)
            sigma = np.maximum(0.3 * sigma + 0.7 * elite.std(axis=0), 0.05)
        # converged: the last iteration improved the best objective by < 1 mm/s
        status = "solved" if len(history) < 2 or history[-1] - history[-2] < 1e-3 else "max_iter"
        res = TeacherResult(coefs=best_c, objective=best_j, status=status, solve_time_s=0.0, n_evals=n_evals,
                            iterations=cfg.iterations, speed_m_s=best_v, teacher=self.name,
                            extra={"history": history})
        self._warm = best_c
        if check:
            res.check = check_label(self.evaluator, state, best_c, cfg)
        res.solve_time_s = time.perf_counter() - t0
        return res
