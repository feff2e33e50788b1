"""Incremental gain of the bounded residual path and the operator's Lipschitz constant.

See `snakeop.analysis.stability` for the method; `incremental_gain_bound` (analytic),
`empirical_incremental_gain` (through `CorrectedGait` + `CommandProjector`) and
`operator_lipschitz_estimate` (power iteration on a torch operator's Jacobian).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from snakeop.control.projection import CommandProjector
from snakeop.core.bounds import CorrectionBounds
from snakeop.core.spec import SnakeSpec
from snakeop.serpenoid import CorrectedGait, ImpedanceMap, SerpenoidParams
from snakeop.serpenoid.corrected import FieldSampler
from snakeop.serpenoid.corrected import SaturationLimits

__all__ = ["IncrementalGainBound", "incremental_gain_bound", "EmpiricalGain", "empirical_incremental_gain",
           "LipschitzEstimate", "operator_lipschitz_estimate"]


# ---------------------------------------------------------------------------------------
# incremental gain of the bounded residual
# ---------------------------------------------------------------------------------------
def _default_grid(s_grid: np.ndarray | None) -> np.ndarray:
    g = np.linspace(0.0, 1.0, 32) if s_grid is None else np.asarray(s_grid, dtype=float)
    if g.ndim != 1 or g.size < 2:
        raise ValueError(f"s_grid must be 1-D with at least 2 points, got shape {g.shape}")
    return g


def _sampling_matrix(s_grid: np.ndarray, joint_s: np.ndarray) -> np.ndarray:
    """(n_joints, S) matrix of `FieldSampler` (linear interpolation, rows sum to 1)."""
    fs = FieldSampler(s_grid, joint_s)
    return fs(np.eye(s_grid.size)).T


def _applied_amplitude_max(spec: SnakeSpec, bounds: Any) -> tuple[float, Any]:

    limits = SaturationLimits.from_spec(spec)
    # CorrectedGait clips a_target = A + clip(dA, +-max_delta_amp) into [0, max_amplitude_rad]
    # (= the saturation limit in the gait pipeline); amp_scale <= 1 only lowers it.
    return min(limits.limit_rad, spec.gait.amplitude_rad + bounds.amp_rad), limits


@dataclass(frozen=True)
class IncrementalGainBound:
    """Analytic per-tick Lipschitz bound of (ΔA(s), Δφ(s)) -> projected joint command.

    Attributes:
        gain: G (rad of command per rad of field, Euclidean norms): for two correction
            fields u, u' applied for one tick from the same controller and plant state,
            ||q_cmd(u) - q_cmd(u')||_2 <= G ||u - u'||_2, u = (ΔA on the grid, Δφ on the grid).
        per_joint: (n_joints,) c_i = max(1, A_max i): joint i's gain from its sampled
            (ΔA_i, Δφ_i) (amplitude path |sin| <= 1, phase path a_i i |cos| <= A_max i).
        a_max_rad: A_max, the largest applied amplitude.
        sampling_norm: ||S||_2 of the (n_joints, S) sampling matrix.
        product_bound: the cruder product ||S||_2 * max_i c_i >= gain.
        factors: Lipschitz constant of each stage (the bounded field itself, sampling,
            gait amplitude / phase path, sat, projection).
        large_signal_bound_rad: ||Δq_cmd||_2 over one tick can never exceed this, whatever
            Δu: the rate limits cap |Δa_i| <= 2 r_a dt and |Δψ_i| <= 2 r_φ dt.
    """

    gain: float
    per_joint: np.ndarray
    a_max_rad: float
    sampling_norm: float
    product_bound: float
    factors: dict[str, float]
    large_signal_bound_rad: float


def incremental_gain_bound(spec: SnakeSpec | None = None, *, s_grid: np.ndarray | None = None,
                           bounds: Any = None) -> IncrementalGainBound:
    """Analytic incremental-gain bound of the correction path, per control tick.

    The path (as in `GaitPipeline.step`): field u(s) -> joint samples S u (linear
    interpolation, rows of S are convex weights) -> `CorrectedGait` (clip of ΔA, Δφ:
    slope <= 1; a_target = A + ΔA_i clipped into [0, A_max]; rate limiters
    a_i += clip(a_target - a_i, ±r_a dt), ψ_i += clip(i (φ + Δφ_i) - ψ_i, ±r_φ dt): slope
    <= 1 in the target at a fixed state; x_i = a_i sin(Θ + ψ_i) + b_i: ∂x_i/∂a_i = sin,
    ∂x_i/∂Δφ_i = a_i i cos) -> sat (slope <= 1, `sat_derivative`) -> projection (Euclidean
    projection onto a convex set, with W = I: nonexpansive). Per joint the Jacobian row
    (sin θ_i, a_i i cos θ_i) has norm <= c_i = max(1, A_max i), hence
    ||Δq|| <= ||diag(c) S||_2 ||Δu||. The bounded field u = bound * tanh(z) is the input
    here; the operator's own Lipschitz constant (tanh included) multiplies G (see
    `operator_lipschitz_estimate`). Δk does not enter Eq. 3 (it only moves the torque
    box of the projection) and is not part of u here.

    Args:
        spec: the robot (None = defaults).
        s_grid: (S,) body grid of the field (None = 32 equispaced points, the operator's).
        bounds: `CorrectionBounds` (None = the `CorrectionBounds` defaults).

    Returns:
        `IncrementalGainBound`.
    """

    sp = spec or SnakeSpec()
    b = CorrectionBounds() if bounds is None else bounds
    g = _default_grid(s_grid)
    S = _sampling_matrix(g, np.asarray(sp.joint_s))
    a_max, _ = _applied_amplitude_max(sp, b)
    i = np.arange(sp.n_joints, dtype=float)
    c = np.maximum(1.0, a_max * i)
    gain = float(np.linalg.norm(c[:, None] * S, 2))
    s_norm = float(np.linalg.norm(S, 2))
    dt = sp.control_period_s
    large = float(np.sqrt(np.sum((2 * b.amp_rate_rad_s * dt + a_max * 2 * b.phase_rate_rad_s * dt) ** 2
                                 * np.ones(sp.n_joints))))
    factors = {"bounded_field": 1.0, "sampling": s_norm, "gait_amplitude_path": 1.0,
               "gait_phase_path": float(a_max * i.max()), "sat": 1.0, "projection": 1.0}
    return IncrementalGainBound(gain=gain, per_joint=c, a_max_rad=a_max, sampling_norm=s_norm,
                                product_bound=s_norm * float(c.max()), factors=factors,
                                large_signal_bound_rad=large)


@dataclass(frozen=True)
class EmpiricalGain:
    """Measured incremental gain through the real CorrectedGait + CommandProjector.

    Attributes:
        max_ratio: largest ||Δq_cmd||_2 / ||Δu||_2 over all sampled pairs.
        max_local_gain: largest local Jacobian norm σ_1 (central differences).
        ratios: (n_pairs,) every measured ratio.
        bound: the analytic `IncrementalGainBound.gain` for the same settings.
        n_pairs: number of pairs.
    """

    max_ratio: float
    max_local_gain: float
    ratios: np.ndarray
    bound: float
    n_pairs: int


def empirical_incremental_gain(spec: SnakeSpec | None = None, *, s_grid: np.ndarray | None = None,
                               bounds: Any = None, n_states: int = 12, n_random: int = 8, n_warm_ticks: int = 40,
                               delta: float = 1e-6, adversarial: bool = True, seed: int = 0) -> EmpiricalGain:
    """Largest measured ratio of command to correction differences, one tick at a time.

    For each of ``n_states`` states: a random smooth base correction field u0(s) (ΔA,
    Δφ, within the correction bounds) is applied, the `CorrectedGait` is started in the
    steady state of u0 (a_i and ψ_i at their targets) at a random base phase, and the
    base sequence (u0 drifting slowly, within the rate limits) runs ``n_warm_ticks``
    ticks through the gait and a box-only `CommandProjector` (plant tracking the
    command: q = previous command, qd = the gait's feed-forward rate). There the two
    sequences fork: one more tick with u0 + δ v and with u0, for ``n_random`` random unit
    directions v and the top right-singular vector of the local Jacobian (by central
    differences), and ratio = ||Δq_cmd|| / ||δ v||. With ``adversarial`` an extra state
    per call puts every joint at its largest phase gain (a_i = A_max, cos θ_i = ±1),
    where the bound is nearly attained.

    Args:
        spec: the robot. s_grid: (S,) field grid (None = 32 points). bounds: `CorrectionBounds`.
        n_states: random states, >= 1. n_random: random directions per state, >= 0.
        n_warm_ticks: ticks of the base sequence before the fork, >= 0.
        delta: size of the correction difference (rad), in (0, 1e-2]: small enough that
            the rate limiters stay in their linear range.
        adversarial: add the adversarial state.
        seed: random seed.

    Returns:
        `EmpiricalGain`.
    """

    if not (isinstance(n_states, int) and n_states >= 1):
        raise ValueError(f"n_states={n_states!r} must be an integer >= 1")
    if not (isinstance(n_random, int) and n_random >= 0):
        raise ValueError(f"n_random={n_random!r} must be an integer >= 0")
    if not (isinstance(n_warm_ticks, int) and n_warm_ticks >= 0):
        raise ValueError(f"n_warm_ticks={n_warm_ticks!r} must be an integer >= 0")
    if not (math.isfinite(delta) and 0.0 < delta <= 1e-2):
        raise ValueError(f"delta={delta!r} is outside its valid range (0, 0.01]")
    sp = spec or SnakeSpec()
    b = CorrectionBounds() if bounds is None else bounds
    grid = _default_grid(s_grid)
    S = _sampling_matrix(grid, np.asarray(sp.joint_s))
    ns, nj = grid.size, sp.n_joints
    dt = sp.control_period_s
    rng = np.random.default_rng(seed)
    params = SerpenoidParams.from_spec(sp)
    a_max, limits = _applied_amplitude_max(sp, b)
    imp = ImpedanceMap(sp)
    k, c = imp.gains(np.zeros(nj), None)
    i = np.arange(nj, dtype=float)
    bound = incremental_gain_bound(sp, s_grid=grid, bounds=b).gain
    Spinv = np.linalg.pinv(S)

    def new_gait() -> CorrectedGait:
        return CorrectedGait(sp, params, bounds=b, limits=limits)

    def smooth_field(scale: float) -> np.ndarray:
        knots = rng.uniform(-1.0, 1.0, 5)
        return scale * np.interp(grid, np.linspace(0, 1, 5), knots)

    def tick(gait: CorrectedGait, proj: CommandProjector, u: np.ndarray, q_prev: np.ndarray,
             qd: np.ndarray) -> np.ndarray:
        da, dp = S @ u[:ns], S @ u[ns:]
        q_star = gait.step(dt, da, dp)
        return proj.project(q_des=q_star, q=q_prev, qd=qd, q_prev=q_prev, stiffness=k, damping=c,
                            w_est=None).q_cmd

    states = []
    for _ in range(n_states):
        states.append(("random", np.concatenate([smooth_field(0.8 * b.amp_rad), smooth_field(0.8 * b.phase_rad)]),
                       float(rng.uniform(0, 2 * math.pi))))
    if adversarial:
        # every joint at a_i = A_max and theta_i = 0 (mod 2 pi): psi_i = i (phi + dphi_i) = -Theta + 2 pi m_i
        theta0 = 0.0
        dphi = np.zeros(nj)
        for j in range(1, nj):
            cands = (2 * math.pi * np.arange(-10, 11) - theta0) / j - params.phase_lag_rad
            cands = cands[np.abs(cands) <= 0.95 * b.phase_rad]
            dphi[j] = cands[np.argmin(np.abs(cands))] if cands.size else 0.0
        da = np.full(nj, a_max - params.amplitude_rad - 1e-3)
        states.append(("adversarial", np.concatenate([Spinv @ da, Spinv @ dphi]), theta0))

    ratios, local = [], []
    for kind, u0, theta0 in states:
        gait = new_gait()
        gait.reset(phase0_rad=theta0)
        da0 = np.clip(S @ u0[:ns], -b.amp_rad, b.amp_rad)
        dp0 = np.clip(S @ u0[ns:], -b.phase_rad, b.phase_rad)
        gait.set_wave(amp=np.clip(params.amplitude_rad + da0, 0.0, gait.max_amplitude_rad),
                      psi=i * (params.phase_lag_rad + dp0))
        proj = CommandProjector(sp)
        q_prev = gait.q_star.copy()
        qd = np.zeros(nj)
        u = u0.copy()
        n_warm = 0 if kind == "adversarial" else n_warm_ticks
        drift = np.concatenate([smooth_field(0.05 * b.amp_rate_rad_s * dt),
                                smooth_field(0.05 * b.phase_rate_rad_s * dt / max(nj - 1, 1))])
        for _ in range(n_warm):
            u = u + drift
            q_new = tick(gait, proj, u, q_prev, qd)
            qd = (q_new - q_prev) / dt
            q_prev = q_new
        if kind == "adversarial":
            # step back one tick of base phase so the forked tick lands on theta = 0
            gait.set_wave(base_phase=gait.base_phase - params.omega_rad_s * dt)

        def f(uu: np.ndarray) -> np.ndarray:
            saved = gait.get_state()
            out = tick(gait, CommandProjector(sp), uu, q_prev, qd)
            gait.set_state(saved)
            return out

        q0 = f(u)
        J = np.column_stack([(f(u + delta * e) - f(u - delta * e)) / (2 * delta) for e in np.eye(2 * ns)])
        _, sv, vt = np.linalg.svd(J)
        local.append(float(sv[0]))
        dirs = [vt[0]] + [v / np.linalg.norm(v) for v in rng.normal(size=(n_random, 2 * ns))]
        for v in dirs:
            ratios.append(float(np.linalg.norm(f(u + delta * v) - q0) / delta))
    r = np.asarray(ratios)
    return EmpiricalGain(max_ratio=float(r.max()), max_local_gain=float(max(local)), ratios=r, bound=bound,
                         n_pairs=int(r.size))


# ---------------------------------------------------------------------------------------
# the operator's own Lipschitz constant
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LipschitzEstimate:
    """Power-iteration estimate of a module's local Lipschitz constant.

    Attributes:
        max_gain: largest σ_1 of the input-output Jacobian over the samples (a lower bound
            of the global Lipschitz constant, in output units per input unit, Euclidean).
        per_sample: (B,) σ_1 at each sample.
        n_iter: power iterations run.
    """

    max_gain: float
    per_sample: np.ndarray
    n_iter: int


def operator_lipschitz_estimate(model: Any, x_samples: Any, *, n_iter: int = 30, seed: int = 0,
                                tol: float = 1e-6) -> LipschitzEstimate:
    """Largest singular value of ∂model(x)/∂x at each sample, by power iteration on JᵀJ.

    Works for any torch module mapping (B, C, S, T) -> (B, 3, S) (any shapes, in fact):
    each sample is processed alone (batch 1), with Jacobian-vector products (forward
    mode, ``torch.func.jvp``) and vector-Jacobian products (``torch.func.vjp``); the
    module is put in eval mode for the estimate and restored afterwards.

    Args:
        model: a torch.nn.Module (or any callable on tensors).
        x_samples: (B, ...) tensor or array of inputs.
        n_iter: maximum power iterations, >= 1.
        seed: seeds the start vectors.
        tol: stop when σ changes by less than this relative amount.

    Returns:
        `LipschitzEstimate`.
    """
    import torch
    from torch.func import jvp, vjp

    if not (isinstance(n_iter, int) and n_iter >= 1):
        raise ValueError(f"n_iter={n_iter!r} must be an integer >= 1")
    x = torch.as_tensor(np.asarray(x_samples) if not isinstance(x_samples, torch.Tensor) else x_samples)
    if x.ndim < 1 or x.shape[0] < 1:
        raise ValueError(f"x_samples must be (B, ...) with B >= 1, got shape {tuple(x.shape)}")
    x = x.to(torch.get_default_dtype()) if not x.is_floating_point() else x
    was_training = getattr(model, "training", False)
    if hasattr(model, "eval"):
        model.eval()
    gen = torch.Generator().manual_seed(seed)
    sig = []
    try:
        for b in range(x.shape[0]):
            xb = x[b:b + 1].detach()

            def f(z: torch.Tensor) -> torch.Tensor:
                return model(z)

            v = torch.randn(xb.shape, generator=gen, dtype=xb.dtype)
            v = v / v.norm()
            s_prev = 0.0
            s = 0.0
            _, pullback = vjp(f, xb)
            for _ in range(n_iter):
                _, jv = jvp(f, (xb,), (v,))
                s = float(jv.detach().norm())
                if s == 0.0:
                    break
                (w,) = pullback(jv)
                v = w / w.norm()
                if abs(s - s_prev) <= tol * max(s, 1e-30):
                    break
                s_prev = s
            sig.append(s)
    finally:
        if was_training and hasattr(model, "train"):
            model.train()
    ps = np.asarray(sig, dtype=float)
    return LipschitzEstimate(max_gain=float(ps.max()), per_sample=ps, n_iter=n_iter)
