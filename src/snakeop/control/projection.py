"""The OSQP command projection: the last numerical layer before the servos.

Each 12.5 ms control tick, a controller's desired joint command ``q_des`` is replaced
by the closest command (in the weighted norm ``W``) that the robot can safely execute::

    min_{x, s}  1/2 |x - q_des|_W^2 + rho/2 |s|^2
    s.t.  -q_lim <= x <= q_lim                                   angle limits
          |x - q_prev| <= r = speed_limit * control_period      rate limits
          |k (x - q) - c qd| <= tau_max                          servo torque
          |y_j(q) + J_j(q) (x - q) - s_j| <= h                   clearance (j = 0..n_links)

``y_j`` is the lateral offset of link end ``j`` (the head's front, the joints, the
tail's end) from the body's own mean axis, linearised about the measured shape ``q``
(see `lateral_offsets`); ``h = max((w_est - diameter) / 2 - margin, 0)`` is the
clearance half-width a centreline point may use inside an estimated passage of width
``w_est``. A straight link's ``|y|`` is largest at one of its ends, so bounding the
ends bounds the whole capsule. ``|s_j|`` is the clearance violation (the slack).

**Why a quadratic slack penalty.** An L1 penalty ``rho 1^T sigma, sigma >= 0`` is
exact but turns every tick whose clearance cannot be met into an LP-like, degenerate
problem: measured on this robot, OSQP then needed 1,000-4,000 ADMM iterations (most
ticks hit ``max_iter``). The quadratic penalty keeps the QP strongly convex; its
stiffness trades accuracy for speed: a satisfiable active clearance row is exceeded
by ``lambda / rho`` (about 0.1-0.5 mm at the default ``rho = 1e3 / m^2``; add
``clearance_margin_m`` to absorb it), and the median OSQP solve takes about 30-45
iterations in closed loop (75 on uncorrelated random ticks; 130 at ``rho = 1e4``).
The QP is always feasible.

**Priority of the boxes.** Angle, rate and torque bounds are all intervals per joint.
Angle and rate limits are hard: their intersection ``H`` is never empty because the
previous command is first clipped into the angle limits. The torque interval ``T`` is
intersected with ``H`` when that is non-empty; otherwise the joint is pinned to the
point of ``H`` nearest ``T`` (the least torque-violating hard-feasible command). The
result is one box ``B = [clip(T_lo, H), clip(T_hi, H)]``; the clearance rows are soft.

**Input repair.** Non-finite entries are replaced element-wise: ``q_prev`` by the last
returned command (else the measured ``q``, else 0), ``q`` and ``q_des`` by ``q_prev``,
``qd`` by 0, stiffness and damping by the spec's nominal gains; a NaN/inf/None
``w_est`` disables the clearance rows. Magnitudes are clipped to large physical
ranges (`_MAX_ANGLE_RAD` etc.) so nothing overflows; negative stiffness counts as 0
(no torque bound through the command). Wrong shapes are programming errors and raise
ValueError. The returned command is always finite and inside ``B``.

**Solver use.** OSQP is set up once with a fixed sparsity pattern (the clearance rows
are always present and relaxed to +-inf when there is no width estimate); each tick
updates only ``q``, ``l``, ``u`` and the clearance values of ``A``, warm-started. If
the box-clipped ``q_des`` already meets the (linearised) clearance rows it is the
exact optimum (it solves a relaxation and is feasible), so the solve is skipped
(``closed_form_shortcut``). Any OSQP outcome other than solved (or solved-inaccurate
within ``inaccurate_tol``) falls back to ``clip(q_des, B)``: counted in
``n_fallbacks``, recorded in ``events`` and logged at DEBUG. With
``solver="active_set"`` (the default) a tick that needs a solve goes first to an exact
piecewise method (each quadratic piece of the slack-eliminated problem minimised over
the box by a projected-Newton box QP; see `snakeop.control.kernels.project_tick`), and
to OSQP only if that does not settle; ``solver="osqp"`` sends it to OSQP directly.

**Compiled tick.** Everything a tick does on finite inputs (the caps, the boxes, the
clip, the lateral offsets and their Jacobian, the closed-form test and the piecewise
solve) is one compiled call, `snakeop.control.kernels.project_tick`; the numpy
functions `box_bounds` and `lateral_offsets` here are its documented reference (the
tests compare them), and OSQP is called from Python. Timings: docs/performance.md.

OSQP layout: ``z = [x (n), s (p)]``, ``p = n_links + 1`` link ends, ``m = n + p``
rows; rows ``[0, n)`` are the box ``B`` on ``x``, rows ``[n, n + p)`` are
``-h - y0 + J q <= J x - s <= h - y0 + J q``. OSQP's duals ``y`` follow its
convention: ``P z + q + A^T y = 0``, ``y_i > 0`` only at an active upper bound,
``y_i < 0`` only at an active lower bound.

OSQP prints "Polishing not needed" to stdout (even with verbose off) when polishing
finds no active constraint. Polishing is therefore switched on only for ticks whose
clipped command violates a clearance row, where some clearance row must be active at
the optimum (with the shortcut on, those are the only ticks OSQP sees).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import osqp
import scipy.sparse as sp

from snakeop.control.kernels import GAP_FLOOR, MIN_STIFFNESS_NM_PER_RAD as _MIN_STIFFNESS_NM_PER_RAD
from snakeop.control.kernels import TICK_CLOSED_FORM, TICK_NOT_FINITE, TICK_SOLVED, project_tick
from snakeop.core.config import known_kwargs
from snakeop.core.errors import check_int, check_range
from snakeop.core.spec import SnakeSpec

__all__ = [
    "ProjectionConfig",
    "ProjectionResult",
    "CommandProjector",
    "lateral_offsets",
    "box_bounds",
]

logger = logging.getLogger(__name__)

# Magnitude caps applied to finite inputs so that no product or quotient overflows.
# They are far outside anything physical, so they never change a real command.
_MAX_ANGLE_RAD = 1.0e3
_MAX_RATE_RAD_S = 1.0e6
_MAX_GAIN = 1.0e6  # N m/rad for stiffness, N m s/rad for damping
_MAX_WIDTH_M = 1.0e3
_OSQP_INF = 1.0e30  # OSQP treats |bound| >= 1e30 as infinite
_POLISH_MIN_EXCESS_M = 1.0e-4  # clearance excess of the clip above which OSQP polishes

_SOLVERS = ("osqp", "active_set")
_SOLVED = int(osqp.SolverStatus.OSQP_SOLVED)
_SOLVED_INACCURATE = int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
_STATUS_NAMES = {int(s): s.name.removeprefix("OSQP_").lower() for s in osqp.SolverStatus}


@dataclass(frozen=True)
class ProjectionConfig:
    """Settings of the command projection (validated; unknown keys are errors).

    Attributes:
        joint_weights: diagonal of W (n_joints positive weights, 1/rad^2), or None for
            the identity.
        torque_margin_frac: tau_max = peak_torque * (1 - margin), in [0, 0.9].
        rate_margin_frac: r = speed_limit * period * (1 - margin), in [0, 0.9].
        clearance_margin_m: extra lateral margin subtracted from h (m), in [0, 1].
        slack_penalty: rho (1/m^2), weight of the squared clearance violation, in (0, 1e9].
        closed_form_shortcut: skip OSQP when clip(q_des, B) meets the clearance rows
            (exact: that point is then the optimum).
        eps_abs, eps_rel: OSQP's ADMM tolerances; polishing then refines an active-set
            solution to ~1e-9 (if polishing fails the ADMM iterate, accurate to about
            eps, is used).
        max_iter: OSQP iteration cap.
        polish: OSQP solution polishing (an active-set refinement).
        check_termination: OSQP checks convergence every this many iterations.
        scaling: OSQP Ruiz scaling iterations (0 = off).
        rho_admm: OSQP's initial ADMM step size.
        adaptive_rho: OSQP adapts its step size.
        direct_bindings: call the compiled OSQP solver object behind ``osqp.OSQP``
            (its ``update_data_vec``/``update_data_mat``/``solve``) instead of the
            wrapper's ``update``/``solve``; falls back to the wrapper if absent.
        inaccurate_tol: accept "solved inaccurate" when both OSQP residuals are below it.
        max_events: how many fallback events `CommandProjector.events` keeps (the count
            `n_fallbacks` is always exact).
        solver: "active_set" (the default): the exact piecewise method on the
            slack-eliminated problem (compiled), with OSQP as its fallback when it
            does not settle within ``active_set_max_iter`` pieces; or "osqp" (ADMM to
            ``eps_abs``) alone (docs/performance.md has the timings).
        active_set_max_iter: pieces the active-set method visits before handing the tick to OSQP.
    """

    joint_weights: tuple[float, ...] | None = None
    torque_margin_frac: float = 0.0
    rate_margin_frac: float = 0.0
    clearance_margin_m: float = 0.0
    slack_penalty: float = 1.0e3
    closed_form_shortcut: bool = True
    eps_abs: float = 1.0e-5
    eps_rel: float = 1.0e-5
    max_iter: int = 400
    polish: bool = True
    check_termination: int = 5
    scaling: int = 10
    rho_admm: float = 1.0
    adaptive_rho: bool = True
    direct_bindings: bool = True
    inaccurate_tol: float = 1.0e-4
    max_events: int = 1000
    solver: str = "active_set"
    active_set_max_iter: int = 25

    def __post_init__(self) -> None:
        if self.joint_weights is not None:
            w = tuple(self.joint_weights)
            if not w:
                raise ValueError("joint_weights must be None or a non-empty tuple of positive numbers")
            for i, wi in enumerate(w):
                check_range(f"joint_weights[{i}]", wi, 0.0, 1.0e6, lo_open=True)
            object.__setattr__(self, "joint_weights", tuple(float(x) for x in w))
        check_range("torque_margin_frac", self.torque_margin_frac, 0.0, 0.9)
        check_range("rate_margin_frac", self.rate_margin_frac, 0.0, 0.9)
        check_range("clearance_margin_m", self.clearance_margin_m, 0.0, 1.0)
        check_range("slack_penalty", self.slack_penalty, 0.0, 1.0e9, lo_open=True)
        for nm in ("closed_form_shortcut", "polish", "adaptive_rho", "direct_bindings"):
            if not isinstance(getattr(self, nm), bool):
                raise ValueError(f"{nm} must be a bool, got {getattr(self, nm)!r}")
        check_range("eps_abs", self.eps_abs, 0.0, 1.0e-2, lo_open=True)
        check_range("eps_rel", self.eps_rel, 0.0, 1.0e-2)
        check_int("max_iter", self.max_iter, 1, 1_000_000)
        check_int("check_termination", self.check_termination, 1, 1000)
        check_int("scaling", self.scaling, 0, 100)
        check_range("rho_admm", self.rho_admm, 0.0, 1.0e6, lo_open=True)
        check_range("inaccurate_tol", self.inaccurate_tol, 0.0, 1.0)
        check_int("max_events", self.max_events, 0, 10_000_000)
        if self.solver not in _SOLVERS:
            raise ValueError(f"solver must be one of {_SOLVERS}, got {self.solver!r}")
        check_int("active_set_max_iter", self.active_set_max_iter, 1, 10_000)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ProjectionConfig":
        """Build from a mapping; unknown keys raise SpecError listing the valid ones."""
        kw = known_kwargs(cls, data)
        if isinstance(kw.get("joint_weights"), list):
            kw["joint_weights"] = tuple(kw["joint_weights"])
        return cls(**kw)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class ProjectionResult:
    """One tick's projected command and how it was obtained.

    Attributes:
        q_cmd: the command to send (n_joints,) rad; finite and inside [box_lo, box_hi].
        source: "closed_form" (clip was optimal), "osqp", "active_set" or "fallback".
        status: OSQP's status name ("solved", "max_iter_reached", ...), or
            "closed_form", or "error" when OSQP raised.
        iterations: OSQP iterations, or active-set steps (0 when no solver ran).
        slack: clearance violation |s| (n_links + 1,) m; zeros when none.
        half_width_m: clearance half-width h (m), or None when no constraint.
        lateral_m: linearised lateral offsets y0 + J (q_cmd - q) (n_links + 1,) m, or
            None when no clearance constraint.
        box_lo, box_hi: the combined box B (n_joints,) rad.
        hard_lo, hard_hi: angle-and-rate interval H (n_joints,) rad.
        torque_lo, torque_hi: torque interval T (n_joints,) rad (+-inf where not imposed).
        duals: OSQP duals y (m,) in the module's row layout, or None when OSQP's answer
            was not used.
        primal: OSQP's primal z = [x, s] (n + p,) before the final clip into B, or None.
        repaired: True when any input had non-finite entries that were replaced.
        angle_limit_rad: q_lim used for this tick (rad).
    """

    q_cmd: np.ndarray
    source: str
    status: str
    iterations: int
    slack: np.ndarray
    half_width_m: float | None
    lateral_m: np.ndarray | None
    box_lo: np.ndarray
    box_hi: np.ndarray
    hard_lo: np.ndarray
    hard_hi: np.ndarray
    torque_lo: np.ndarray
    torque_hi: np.ndarray
    duals: np.ndarray | None
    primal: np.ndarray | None
    repaired: bool
    angle_limit_rad: float

    def active_sets(self, *, tol: float = 1e-7) -> dict[str, np.ndarray]:
        """Which bounds bind at ``q_cmd`` (boolean masks).

        Returns:
            dict with "angle", "rate", "torque" (n_joints,) masks: the joint sits on a
            bound of that kind (a joint pinned by a torque/hard conflict counts as
            torque-limited too); "clearance" (n_links + 1,) mask: |y_j| >= h - tol.
        """
        x = self.q_cmd
        at_lo = x <= self.box_lo + tol
        at_hi = x >= self.box_hi - tol
        on_hard_lo = np.abs(self.box_lo - self.hard_lo) <= tol
        on_hard_hi = np.abs(self.box_hi - self.hard_hi) <= tol
        ang_lo = np.abs(self.hard_lo + self.angle_limit_rad) <= tol
        ang_hi = np.abs(self.hard_hi - self.angle_limit_rad) <= tol
        angle = (at_lo & on_hard_lo & ang_lo) | (at_hi & on_hard_hi & ang_hi)
        rate = (at_lo & on_hard_lo & ~ang_lo) | (at_hi & on_hard_hi & ~ang_hi)
        torque = (at_lo & ~on_hard_lo) | (at_hi & ~on_hard_hi) | (self.torque_lo > self.hard_hi) | (
            self.torque_hi < self.hard_lo
        )
        if self.lateral_m is None or self.half_width_m is None:  # no clearance rows
            clearance = np.zeros_like(self.slack, dtype=bool)
        else:
            clearance = np.abs(self.lateral_m) >= self.half_width_m - tol
        return {"angle": angle, "rate": rate, "torque": torque, "clearance": clearance}


def box_bounds(
    *,
    q: np.ndarray,
    qd: np.ndarray,
    q_prev: np.ndarray,
    stiffness: np.ndarray,
    damping: np.ndarray,
    angle_limit_rad: float,
    rate_step_rad: float,
    torque_max_nm: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The per-joint intervals H (angle and rate), T (torque) and the combined box B.

    Assumes finite inputs, ``|q_prev| <= angle_limit_rad`` and stiffness >= 0.

    Args:
        q, qd: measured angles (rad) and velocities (rad/s), (n,).
        q_prev: previous command (rad), (n,).
        stiffness, damping: servo gains k (N m/rad), c (N m s/rad), (n,).
        angle_limit_rad: q_lim. rate_step_rad: largest change per tick r (rad).
        torque_max_nm: tau_max.

    Returns:
        (B_lo, B_hi, H_lo, H_hi, T_lo, T_hi), each (n,) rad. T is +-inf where the
        stiffness is below ``_MIN_STIFFNESS_NM_PER_RAD``.
    """
    h_lo = np.maximum(q_prev - rate_step_rad, -angle_limit_rad)
    h_hi = np.minimum(q_prev + rate_step_rad, angle_limit_rad)
    inv_k = np.maximum(stiffness, _MIN_STIFFNESS_NM_PER_RAD)
    np.divide(1.0, inv_k, out=inv_k)
    centre = np.multiply(damping, qd)
    centre *= inv_k
    centre += q  # = q + c qd / k
    half = np.multiply(torque_max_nm, inv_k)
    t_lo = centre - half
    centre += half
    t_hi = centre
    # the usual tick has every joint stiff: skip the two selects (min > floor = all(k > floor))
    if not np.minimum.reduce(stiffness) > _MIN_STIFFNESS_NM_PER_RAD:
        ok = stiffness > _MIN_STIFFNESS_NM_PER_RAD
        t_lo = np.where(ok, t_lo, -np.inf)
        t_hi = np.where(ok, t_hi, np.inf)
    b_lo = np.minimum(np.maximum(t_lo, h_lo), h_hi)
    b_hi = np.minimum(np.maximum(t_hi, h_lo), h_hi)
    return b_lo, b_hi, h_lo, h_hi, t_lo, t_hi


def lateral_offsets(
    q: np.ndarray,
    link_length_m: float,
    *,
    gap_floor: float = GAP_FLOOR,
    _mask: tuple[np.ndarray, ...] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Lateral offsets of the link ends from the body's mean axis, and their Jacobian.

    Planar forward kinematics, head frame: the head's front end is at the origin and
    link 0 points along -x (as in the MuJoCo scene, where each link hangs at
    (-l, 0, 0) from the previous one and joint i turns link i+1 about z by q_i).
    The mean axis passes through the centroid of the ``n + 2`` link ends along their
    principal (largest-variance) direction, oriented tail -> head; the lateral axis is
    that direction turned +90 degrees. Both the centroid and the axis move with the
    shape, so ``y`` is invariant to rigid motions of the body.

    Args:
        q: joint angles (n,) rad, head first.
        link_length_m: joint-to-joint length l (m).
        gap_floor: the axis rotation divides by the eigenvalue gap lambda1 - lambda2;
            it is floored at ``gap_floor * (lambda1 + lambda2)`` so that a nearly
            isotropic (coiled) shape, whose axis is ill-defined, gets a bounded
            Jacobian instead of an exploding one. Exact whenever the gap is larger.

    Returns:
        y: (n + 2,) lateral offsets (m), head end first.
        J: (n + 2, n) dy/dq (m/rad).
    """
    q = np.asarray(q, dtype=float)
    n = q.shape[0]
    npts = n + 2
    inv_n = 1.0 / npts
    mask, mask_c, colsum, lq, lp = _mask if _mask is not None else _kinematics_tables(n)
    # Positions as complex numbers x + i y: p_j = -l sum_{k<j} exp(i theta_k), with
    # theta_k = sum_{i<k} q_i the heading of link k.
    p = (lp @ np.exp(1j * (lq @ q))) * (-link_length_m)
    d = p - p.sum() * inv_n
    # sum_j d_j^2 = (Sxx - Syy) + 2i Sxy: its half-angle is the principal axis, and its
    # modulus is N (lambda1 - lambda2).
    z2 = d @ d
    alpha = 0.5 * math.atan2(z2.imag, z2.real)
    rot = complex(math.cos(alpha), -math.sin(alpha))
    if ((p[0] - p[-1]) * rot).real < 0.0:  # orient the axis tail -> head
        rot = -rot
    w = d * rot
    u = w.real  # along the axis
    v = w.imag  # lateral
    gap = max(abs(z2) * inv_n, gap_floor * np.vdot(d, d).real * inv_n, 1e-300)
    # Joint i sits at link end i + 1 and turns every end j >= i + 2 about it:
    # d(u_j, v_j)/dq_i = (-(v_j - v_{i+1}), u_j - u_{i+1}) * mask[j, i].
    # Axis rotation: d alpha = d S_uv / (lambda1 - lambda2) with
    # N dS_uv = sum_j (du_j v_j + u_j dv_j) = Re[(w^2)^T mask - w_{i+1} (w^T mask)];
    # the centroid terms cancel.
    wj = w[1 : n + 1]
    uj = u[1 : n + 1]
    sw = w @ mask_c
    dalpha = ((w * w) @ mask_c - wj * sw).real * (inv_n / gap)
    dv_mean = (sw.real - uj * colsum) * inv_n  # lateral motion of the centroid
    jac = np.subtract.outer(u, uj)
    jac *= mask
    jac -= dv_mean
    jac -= np.multiply.outer(u, dalpha)  # np.outer's result without its wrapper
    return v.copy(), jac


def _kinematics_tables(n: int) -> tuple[np.ndarray, ...]:
    """Constant tables of the chain with n joints.

    Returns:
        mask (n + 2, n): 1 where link end j is downstream of joint i (j >= i + 2);
        the same as complex; its column sums (n,); lq (n + 1, n): heading of link k is
        lq @ q; lp (n + 2, n + 1): link end j sums the directions of links k < j.
    """
    j = np.arange(n + 2)[:, None]
    i = np.arange(n)[None, :]
    mask = (j >= i + 2).astype(float)
    lq = np.tril(np.ones((n + 1, n)), -1)
    # complex, so the per-tick product with complex directions needs no cast (same values)
    lp = np.tril(np.ones((n + 2, n + 1)), -1).astype(complex)
    return mask, mask.astype(complex), mask.sum(axis=0), lq, lp


class CommandProjector:
    """Projects desired joint commands onto the robot's safe set, once per tick.

    Args:
        spec: the robot (joint limit, actuator peak torque and speed limit, link length,
            diameter, control rate).
        config: solver and margin settings.

    Attributes:
        n_fallbacks: ticks whose OSQP answer was rejected (clip fallback used).
        n_ticks, n_solves, n_repaired: ticks projected, OSQP solves run, ticks with
            repaired (non-finite) inputs.
        n_active_set: ticks solved by the active-set method (``solver="active_set"``).
        events: dicts describing fallbacks and input repairs (at most
            ``config.max_events``).
    """

    def __init__(self, spec: SnakeSpec, *, config: ProjectionConfig = ProjectionConfig()) -> None:
        if not isinstance(spec, SnakeSpec):
            raise ValueError(f"spec must be a SnakeSpec, got {type(spec).__name__}")
        if not isinstance(config, ProjectionConfig):
            raise ValueError(f"config must be a ProjectionConfig, got {type(config).__name__}")
        n = spec.n_joints
        if config.joint_weights is not None and len(config.joint_weights) != n:
            raise ValueError(
                f"config.joint_weights has {len(config.joint_weights)} entries; the robot has {n} joints"
            )
        self.spec = spec
        self.config = config
        self.n = n
        self.p = n + 2
        self.angle_limit_rad = float(spec.joint_limit_rad)
        self.rate_step_rad = spec.actuator.speed_limit_rad_s * spec.control_period_s * (1 - config.rate_margin_frac)
        self.torque_max_nm = spec.actuator.peak_torque_nm * (1 - config.torque_margin_frac)
        self._link = float(spec.link_length_m)
        self._mask = _kinematics_tables(n)
        self._w = np.ones(n) if config.joint_weights is None else np.asarray(config.joint_weights, float)
        self._k_nom = float(spec.actuator.stiffness_nm_per_rad)
        self._c_nom = float(spec.actuator.damping_nms_per_rad)
        # Input buffer (rows: q_prev, q, q_des, qd, stiffness, damping) and the magnitude
        # caps applied to each row after repair.
        self._in = np.empty((6, n))
        caps_lo = (-self.angle_limit_rad, -_MAX_ANGLE_RAD, -_MAX_ANGLE_RAD, -_MAX_RATE_RAD_S, 0.0, -_MAX_GAIN)
        caps_hi = (self.angle_limit_rad, _MAX_ANGLE_RAD, _MAX_ANGLE_RAD, _MAX_RATE_RAD_S, _MAX_GAIN, _MAX_GAIN)
        self._in_lo = np.repeat(np.asarray(caps_lo)[:, None], n, axis=1)
        self._in_hi = np.repeat(np.asarray(caps_hi)[:, None], n, axis=1)
        self._y0 = np.zeros(self.p)  # the compiled tick's lateral offsets and Jacobian (scratch)
        self._jac = np.zeros((self.p, n))
        self._setup_solver()
        self.reset()

    # ---- setup ------------------------------------------------------------------
    def _setup_solver(self) -> None:
        n, p, cfg = self.n, self.p, self.config
        m = n + p
        nz = n + p
        # Pattern of A (fixed for the solver's life): identity box rows on x, then the
        # clearance rows [J, -I]. Running ids as data reveal each entry's CSC position.
        rows = list(range(n))
        cols = list(range(n))
        for j in range(p):
            rows += [n + j] * (n + 1)
            cols += list(range(n)) + [n + j]
        ids = np.arange(1, len(rows) + 1, dtype=float)
        a = sp.csc_matrix((ids, (rows, cols)), shape=(m, nz))
        a.sort_indices()
        order = a.data.astype(int) - 1  # CSC position k holds entry number order[k]
        self._ax = np.empty(a.nnz)
        jpos, jsrc = [], []
        for k, e in enumerate(order):
            if e < n:
                self._ax[k] = 1.0
            else:
                j, i = divmod(e - n, n + 1)
                if i == n:
                    self._ax[k] = -1.0
                else:
                    jpos.append(k)
                    jsrc.append(j * n + i)
        self._ax_j = np.asarray(jpos, dtype=np.intp)  # CSC positions of J entries ...
        self._ax_jsrc = np.asarray(jsrc, dtype=np.intp)  # ... and their index in J.ravel()
        _, jac = lateral_offsets(np.zeros(n), self._link, _mask=self._mask)
        self._ax[self._ax_j] = jac.ravel()[self._ax_jsrc]
        a.data[:] = self._ax
        pdiag = np.concatenate([self._w, np.full(p, cfg.slack_penalty)])
        pm = sp.csc_matrix((pdiag, (np.arange(nz), np.arange(nz))), shape=(nz, nz))
        self._qvec = np.zeros(nz)
        self._l = np.full(m, -_OSQP_INF)
        self._u = np.full(m, _OSQP_INF)
        self._l[:n] = -self.angle_limit_rad
        self._u[:n] = self.angle_limit_rad
        self.m = m
        self._solver = osqp.OSQP()
        self._solver.setup(
            pm, self._qvec, a, self._l, self._u,
            verbose=False, eps_abs=cfg.eps_abs, eps_rel=cfg.eps_rel, max_iter=cfg.max_iter,
            polishing=False, check_termination=cfg.check_termination, scaling=cfg.scaling,
            rho=cfg.rho_admm, adaptive_rho=cfg.adaptive_rho, warm_starting=True,
        )  # fmt: skip
        self._zero_y = np.zeros(m)
        self._polish_on = False
        # The compiled solver behind osqp's Python wrapper: calling it directly skips
        # the wrapper's per-call bookkeeping (~20-40 us). Same solver, same data.
        raw = getattr(self._solver, "_solver", None)
        needed = ("update_data_vec", "update_data_mat", "solve", "info", "solution")
        self._direct = raw if cfg.direct_bindings and all(hasattr(raw, a) for a in needed) else None

    def reset(self) -> None:
        """Forget the last command, the warm start and the counters (new episode)."""
        self._last_cmd: np.ndarray | None = None
        self._clearance_on = False
        self._set_polish(False)
        self.n_ticks = 0
        self.n_solves = 0
        self.n_fallbacks = 0
        self.n_repaired = 0
        self.n_active_set = 0
        self.events: list[dict[str, Any]] = []
        self._solver.warm_start(x=np.zeros(self.n + self.p), y=self._zero_y)

    def get_state(self) -> dict[str, Any]:
        """What decides the next projections: last command, mode flags, counters and OSQP's warm start."""
        sol = self._solver.solution if self.n_solves else None
        x = None if sol is None or sol.x is None else np.array(sol.x, dtype=float)
        y = None if sol is None or sol.y is None else np.array(sol.y, dtype=float)
        return {"last_cmd": None if self._last_cmd is None else self._last_cmd.copy(),
                "clearance_on": self._clearance_on, "polish_on": self._polish_on, "n_ticks": self.n_ticks,
                "n_solves": self.n_solves, "n_fallbacks": self.n_fallbacks, "n_repaired": self.n_repaired,
                "events": list(self.events), "warm_x": x, "warm_y": y}

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore a `get_state` snapshot (the OSQP iterate is restored as a warm start)."""
        lc = state["last_cmd"]
        self._last_cmd = None if lc is None else lc.copy()
        self._clearance_on = state["clearance_on"]
        self._set_polish(state["polish_on"])
        self.n_ticks, self.n_solves = state["n_ticks"], state["n_solves"]
        self.n_fallbacks, self.n_repaired = state["n_fallbacks"], state["n_repaired"]
        self.events = list(state["events"])
        x, y = state["warm_x"], state["warm_y"]
        if x is not None and y is not None and np.isfinite(x).all() and np.isfinite(y).all():
            self._solver.warm_start(x=x, y=y)
        else:
            self._solver.warm_start(x=np.zeros(self.n + self.p), y=self._zero_y)

    # ---- the hot path -------------------------------------------------------------
    def project(
        self,
        *,
        q_des: np.ndarray,
        q: np.ndarray,
        qd: np.ndarray,
        q_prev: np.ndarray,
        stiffness: np.ndarray,
        damping: np.ndarray,
        w_est: float | None = None,
    ) -> ProjectionResult:
        """Project one tick's desired command.

        Args:
            q_des: desired next joint command (n_joints,) rad.
            q: measured joint angles (n_joints,) rad.
            qd: measured joint velocities (n_joints,) rad/s.
            q_prev: the previous command (n_joints,) rad (the rate limit is about it).
            stiffness: servo stiffness k (n_joints,) N m/rad (>= 0).
            damping: servo damping c (n_joints,) N m s/rad.
            w_est: estimated passage width (m), or None for no clearance constraint.

        Returns:
            ProjectionResult; ``q_cmd`` is always finite and inside the box B.

        Raises:
            ValueError: an array does not have shape (n_joints,).
        """
        self.n_ticks += 1
        n = self.n
        buf = self._in
        for row, (name, val) in enumerate(
            (("q_prev", q_prev), ("q", q), ("q_des", q_des), ("qd", qd), ("stiffness", stiffness), ("damping", damping))
        ):
            shape = val.shape if isinstance(val, np.ndarray) else np.shape(val)
            if shape != (n,):
                raise ValueError(f"{name} must have shape ({n},), got {shape}")
            buf[row] = val
        repaired = False
        h = math.nan
        if w_est is not None:
            try:
                wf = float(w_est)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"w_est must be a number (m) or None, got {w_est!r}") from exc
            if math.isfinite(wf):
                wf = min(wf, _MAX_WIDTH_M)
                h = max(0.5 * (wf - self.spec.diameter_m) - self.config.clearance_margin_m, 0.0)
            else:
                repaired = True
        cfg = self.config
        x = np.empty(n)
        boxes = np.empty((6, n))
        y0, jac = self._y0, self._jac  # this tick's scratch (read by OSQP below, never returned)
        lat, s_rows, duals = np.zeros(self.p), np.empty(self.p), np.empty(n + self.p)
        args = (self._in_lo, self._in_hi, self._w, h, self.angle_limit_rad, self.rate_step_rad, self.torque_max_nm,
                self._link, cfg.slack_penalty, cfg.closed_form_shortcut, cfg.solver == "active_set",
                cfg.active_set_max_iter, x, boxes, y0, jac, lat, s_rows, duals)
        code, iters, excess = project_tick(buf, *args)
        if code == TICK_NOT_FINITE:
            repaired = True
            buf[:] = self._repair(buf)
            code, iters, excess = project_tick(buf, *args)
        if repaired:
            self.n_repaired += 1
            self._event({"kind": "input_repaired", "tick": self.n_ticks})
            logger.debug("projection tick %d: non-finite inputs repaired", self.n_ticks)
        b_lo, b_hi, h_lo, h_hi, t_lo, t_hi = boxes
        hh = None if h != h else h  # NaN: no clearance rows
        lat_out = None if hh is None else lat
        if code == TICK_CLOSED_FORM:
            return self._finish(x, "closed_form", "closed_form", 0, s_rows, hh, lat_out, b_lo, b_hi,
                                h_lo, h_hi, t_lo, t_hi, None, repaired)  # fmt: skip
        if code == TICK_SOLVED:
            self.n_active_set += 1
            z = np.concatenate((x, s_rows))
            np.abs(s_rows, out=s_rows)
            return self._finish(x, "active_set", "solved", iters, s_rows, hh, lat_out, b_lo, b_hi,
                                h_lo, h_hi, t_lo, t_hi, duals, repaired, primal=z)  # fmt: skip
        # OSQP (the configured solver, or the piecewise solve did not settle). Polishing
        # needs an active constraint (OSQP prints to stdout when it finds none): only
        # polish when the clip clearly violates a clearance row, so that the optimum
        # has a clearance multiplier OSQP can detect. Otherwise ADMM's eps accuracy stands.
        qm, qdes = buf[1], buf[2]
        x_clip = np.minimum(np.maximum(qdes, b_lo), b_hi)
        y0_, jac_ = (None, None) if hh is None else (y0, jac)
        self._set_polish(cfg.polish and excess > _POLISH_MIN_EXCESS_M)
        return self._solve(qdes, qm, x_clip, hh, y0_, jac_, b_lo, b_hi, h_lo, h_hi, t_lo, t_hi, repaired)

    def _repair(self, buf: np.ndarray) -> tuple[np.ndarray, ...]:
        """Replace non-finite inputs as documented (rows of buf: q_prev, q, q_des, qd, k, c)."""
        raw_qp, raw_q, raw_qdes, raw_qd, raw_k, raw_c = (buf[r].copy() for r in range(6))
        if self._last_cmd is not None:
            alt = self._last_cmd
        else:
            alt = np.where(np.isfinite(raw_q), raw_q, 0.0)
        qp = np.where(np.isfinite(raw_qp), raw_qp, alt)
        qp = np.minimum(np.maximum(qp, -self.angle_limit_rad), self.angle_limit_rad)
        qm = np.where(np.isfinite(raw_q), raw_q, qp)
        qdes = np.where(np.isfinite(raw_qdes), raw_qdes, qp)
        qdm = np.where(np.isfinite(raw_qd), raw_qd, 0.0)
        k = np.where(np.isfinite(raw_k), raw_k, self._k_nom)
        c = np.where(np.isfinite(raw_c), raw_c, self._c_nom)
        clean = np.minimum(np.maximum(np.stack((qp, qm, qdes, qdm, k, c)), self._in_lo), self._in_hi)
        return tuple(clean)

    def _solve(self, qdes, qm, x_clip, h, y0, jac, b_lo, b_hi, h_lo, h_hi, t_lo, t_hi, repaired):
        n, p = self.n, self.p
        lvec, uvec = self._l, self._u
        lvec[:n] = b_lo
        uvec[:n] = b_hi
        self._qvec[:n] = -self._w * qdes
        kw: dict[str, Any] = {}
        if h is not None:
            base = jac @ qm - y0
            uvec[n:] = base + h
            lvec[n:] = base - h
            self._ax[self._ax_j] = jac.ravel()[self._ax_jsrc]
            kw["Ax"] = self._ax
            self._clearance_on = True
        elif self._clearance_on:
            uvec[n:] = _OSQP_INF
            lvec[n:] = -_OSQP_INF
            self._clearance_on = False
        self.n_solves += 1
        try:
            if self._direct is not None:
                d = self._direct
                d.update_data_vec(q=self._qvec, l=lvec, u=uvec)
                if kw:
                    d.update_data_mat(P_x=None, P_i=None, A_x=self._ax, A_i=None)
                d.solve()
                info = d.info
                z, ydual = d.solution.x, d.solution.y
            else:
                self._solver.update(q=self._qvec, l=lvec, u=uvec, **kw)
                res = self._solver.solve(raise_error=False)
                info = res.info
                z, ydual = res.x, res.y
            status = int(info.status_val)
            iters = int(info.iter)
            ok = status == _SOLVED or (
                status == _SOLVED_INACCURATE
                and info.prim_res <= self.config.inaccurate_tol
                and info.dual_res <= self.config.inaccurate_tol
            )
            ok = ok and bool(np.isfinite(z).all())
            status_name = _STATUS_NAMES.get(status, str(status))
        except Exception as exc:  # noqa: BLE001 - any solver failure must still give a command
            ok, status_name, iters, z, ydual = False, "error", 0, None, None
            logger.debug("projection tick %d: OSQP raised %r", self.n_ticks, exc)
        if ok:
            x = np.minimum(np.maximum(z[:n], b_lo), b_hi)
            slack = np.abs(z[n:])
            lat = None if h is None else y0 + jac @ (x - qm)
            return self._finish(x, "osqp", status_name, iters, slack, h, lat, b_lo, b_hi,
                                h_lo, h_hi, t_lo, t_hi, ydual, repaired, primal=z)  # fmt: skip
        self.n_fallbacks += 1
        self._event({"kind": "fallback", "tick": self.n_ticks, "status": status_name, "iterations": iters,
                     "clearance": h is not None})  # fmt: skip
        logger.debug("projection tick %d: OSQP status %s after %d iterations; clipped fallback",
                     self.n_ticks, status_name, iters)  # fmt: skip
        if z is None or not np.isfinite(z).all():
            # Never warm-start from a non-finite iterate (a finite one is kept: it is
            # usually close, and the next tick's problem is similar).
            try:
                ws = np.zeros(n + p)
                ws[:n] = x_clip
                self._solver.warm_start(x=ws, y=self._zero_y)
            except Exception:  # noqa: BLE001
                pass
        lat = None if h is None else y0 + jac @ (x_clip - qm)
        return self._finish(x_clip, "fallback", status_name, iters, None, h, lat, b_lo, b_hi,
                            h_lo, h_hi, t_lo, t_hi, None, repaired)  # fmt: skip

    def _finish(self, x, source, status, iters, slack, h, lat, b_lo, b_hi, h_lo, h_hi, t_lo, t_hi, duals, repaired,
                primal=None):  # fmt: skip
        if slack is None:
            slack = np.zeros(self.p) if lat is None else np.maximum(np.abs(lat) - h, 0.0)
        self._last_cmd = x.copy()  # the caller may modify the returned array
        res = ProjectionResult(
            q_cmd=x, source=source, status=status, iterations=iters, slack=slack, half_width_m=h,
            lateral_m=lat, box_lo=b_lo, box_hi=b_hi, hard_lo=h_lo, hard_hi=h_hi, torque_lo=t_lo,
            torque_hi=t_hi, duals=duals, primal=primal, repaired=repaired, angle_limit_rad=self.angle_limit_rad,
        )  # fmt: skip
        return res

    def _set_polish(self, on: bool) -> None:
        if on != self._polish_on:
            self._solver.update_settings(polishing=on)
            self._polish_on = on

    def _event(self, ev: dict[str, Any]) -> None:
        if len(self.events) < self.config.max_events:
            self.events.append(ev)
