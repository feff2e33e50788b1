"""The corrected gait of Eq. 3 with phase continuity, smooth saturation and offset adaptation.

Eq. 3:  q*_i(t) = sat([A + dA_i] sin(omega t + i [phi + dphi_i]) + b_i).

The offsets are two terms, b_i = b_slow_i + b_travel_i: the slow imbalance rule
(`OffsetAdapter`, or the nominal b) and the travelling curvature offset of turning
(`snakeop.serpenoid.steering.TravellingOffset`). Each has its own rate limit; the
travelling term is also clipped per joint to the room the joint range leaves beside
the wave, |b_travel_i| <= max(0, knee L - a_i - |b_slow_i|), so a bend never pushes
the command into sat's knee on its own.

Written literally, changing dphi_i (or omega) at time t jumps the phase by i * ddphi
(or t * domega): a tail joint would snap. `CorrectedGait` therefore keeps the phase in
an accumulator,

    theta_i(t + dt) = Theta(t) + omega dt + psi_i(t + dt),
    psi_i(t + dt)   = psi_i(t) + clip(i (phi + dphi_i) - psi_i(t), +-max_phase_rate dt),

and rate-limits the amplitude a_i -> A + dA_i and the offset b_i the same way, so no
correction, frequency or nominal-parameter change ever makes q* jump.

Continuity bound (exact, stated for the tests): sat is 1-Lipschitz, and
a' sin th' - a sin th = (a' - a) sin th' + a (sin th' - sin th), so every step obeys

    |q*_i(t + dt) - q*_i(t)| <= (A_max omega + max_amp_rate + A_max max_phase_rate
                                 + max_offset_rate + max_travel_rate) dt,

with A_max = ``max_amplitude_rad`` the largest applied amplitude and omega the
frequency of that step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from snakeop.core.bounds import CorrectionBounds
from snakeop.core.errors import SpecError
from snakeop.core.spec import SnakeSpec
from snakeop.serpenoid.gait import SerpenoidParams
from snakeop.serpenoid.kernels import gait_step_kernel

__all__ = [
    "SaturationLimits",
    "sat",
    "sat_derivative",
    "sample_field",
    "FieldSampler",
    "CorrectedGait",
    "OffsetAdapterConfig",
    "OffsetAdapter",
    "joint_imbalance",
]

_TWO_PI = 2.0 * math.pi
_NO_SCALE = np.zeros(0)  # gait_step_kernel's "no amplitude scale"


# ---- smooth saturation -------------------------------------------------------------------
@dataclass(frozen=True)
class SaturationLimits:
    """Joint-command limit of sat(.) (rad) and the shape of its soft knee.

    Attributes:
        limit_rad: L, |sat(x)| < L for every x, in (0, pi/2 + 0.2].
        knee: fraction of L below which sat is the identity, in [0, 1).
    """

    limit_rad: float
    knee: float = 0.8

    def __post_init__(self) -> None:
        if not (math.isfinite(self.limit_rad) and 0.0 < self.limit_rad <= math.pi / 2 + 0.2):
            raise ValueError(f"limit_rad={self.limit_rad!r} is outside its valid range (0, {math.pi / 2 + 0.2:.4f}]")
        if not (math.isfinite(self.knee) and 0.0 <= self.knee < 1.0):
            raise ValueError(f"knee={self.knee!r} is outside its valid range [0, 1)")

    @classmethod
    def from_spec(cls, spec: SnakeSpec, *, torque_margin: float = 0.9, stiffness_nm_per_rad: float | None = None,
                  clearance_limit_rad: float | None = None, knee: float = 0.8) -> "SaturationLimits":
        """Limits from actuator torque and link clearance: L = min(torque angle, clearance angle).

        Torque angle: the deflection a servo of stiffness k can hold within the peak-torque
        margin, ``torque_margin * peak_torque / k``; k defaults to the softest stiffness the
        impedance channel may set (the low end of ``stiffness_range_nm_per_rad``), the
        setting at which a blocked joint needs the largest commanded angle for a given
        torque. Clearance angle: ``spec.joint_limit_rad``, or a tighter
        ``clearance_limit_rad``.

        Args:
            spec: the robot.
            torque_margin: fraction of peak torque a blocked joint may demand, in (0, 1].
            stiffness_nm_per_rad: servo stiffness for the torque angle (N m/rad), > 0.
            clearance_limit_rad: optional tighter clearance angle, in (0, joint_limit_rad].
            knee: see the class.
        """
        if not (math.isfinite(torque_margin) and 0.0 < torque_margin <= 1.0):
            raise ValueError(f"torque_margin={torque_margin!r} is outside its valid range (0, 1]")
        k = spec.actuator.stiffness_range_nm_per_rad[0] if stiffness_nm_per_rad is None else stiffness_nm_per_rad
        if not (math.isfinite(k) and k > 0.0):
            raise ValueError(f"stiffness_nm_per_rad={k!r} must be a positive finite number")
        clear = spec.joint_limit_rad
        if clearance_limit_rad is not None:
            if not (math.isfinite(clearance_limit_rad) and 0.0 < clearance_limit_rad <= spec.joint_limit_rad):
                raise ValueError(f"clearance_limit_rad={clearance_limit_rad!r} is outside its valid range "
                                 f"(0, joint_limit_rad={spec.joint_limit_rad}]")
            clear = clearance_limit_rad
        torque_angle = torque_margin * spec.actuator.peak_torque_nm / k
        return cls(limit_rad=min(clear, torque_angle, math.pi / 2 + 0.2), knee=knee)


def sat(x: np.ndarray | float, limits: SaturationLimits) -> np.ndarray:
    """Smooth, C2, 1-Lipschitz saturation, the identity for |x| <= knee * L.

    Beyond the knee x0 = knee L:  sat(x) = sign(x) (x0 + (L - x0) tanh((|x| - x0) / (L - x0))).
    The result is strictly inside (-L, L): where tanh rounds to 1 it is clipped to the
    float just below L. NaN maps to 0 (no command), +-inf to +-(just below L).

    Args:
        x: raw command (rad), any shape.
        limits: L and the knee.

    Returns:
        Saturated command (rad), same shape as x (float array).
    """
    xa = np.asarray(x, dtype=float)
    L = limits.limit_rad
    x0 = limits.knee * L
    w = L - x0
    ax = np.abs(xa)
    over = np.maximum(ax - x0, 0.0)
    mag = np.where(ax > x0, x0 + w * np.tanh(over / w), ax)
    mag = np.minimum(mag, np.nextafter(L, 0.0))
    out = np.copysign(mag, xa)
    return np.where(np.isnan(xa), 0.0, out)


def sat_derivative(x: np.ndarray | float, limits: SaturationLimits) -> np.ndarray:
    """d sat / dx (dimensionless, in (0, 1]); 0 for NaN and +-inf."""
    xa = np.asarray(x, dtype=float)
    L = limits.limit_rad
    x0 = limits.knee * L
    w = L - x0
    over = np.maximum(np.abs(xa) - x0, 0.0)
    d = 1.0 / np.cosh(np.minimum(over / w, 350.0)) ** 2
    return np.where(np.isfinite(xa), d, 0.0)


# ---- field sampling ----------------------------------------------------------------------
def _interp_weights(s_grid: np.ndarray, joint_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if s_grid.ndim != 1 or s_grid.size < 2:
        raise ValueError(f"s_grid must be 1-D with at least 2 points, got shape {s_grid.shape}")
    if not np.all(np.isfinite(s_grid)) or np.any(np.diff(s_grid) <= 0):
        raise ValueError("s_grid must be finite and strictly increasing")
    js = np.clip(joint_s, s_grid[0], s_grid[-1])
    idx = np.clip(np.searchsorted(s_grid, js, side="right") - 1, 0, s_grid.size - 2)
    w = (js - s_grid[idx]) / (s_grid[idx + 1] - s_grid[idx])
    return idx, w


def sample_field(field_values: np.ndarray, s_grid: np.ndarray, joint_s: np.ndarray) -> np.ndarray:
    """Sample a correction field u(s) at the joints by linear interpolation.

    Args:
        field_values: (C, S) field channels on the grid (C = 3: dA rad, dphi rad, dk in
            [-1, 1]; any C works). NaN entries count as 0 (no correction).
        s_grid: (S,) strictly increasing body coordinates in [0, 1] (head = 0).
        joint_s: (n_joints,) joint coordinates (e.g. ``spec.joint_s``); points outside
            the grid take the nearest end value.

    Returns:
        (C, n_joints) values at the joints.
    """
    u = np.asarray(field_values, dtype=float)
    sg = np.asarray(s_grid, dtype=float)
    js = np.asarray(joint_s, dtype=float)
    if u.ndim != 2 or u.shape[1] != sg.size:
        raise ValueError(f"field_values must be (C, S) with S = len(s_grid) = {sg.size}, got {u.shape}")
    idx, w = _interp_weights(sg, js)
    u = np.where(np.isfinite(u), u, 0.0)
    return u[:, idx] * (1.0 - w) + u[:, idx + 1] * w


class FieldSampler:
    """`sample_field` with the interpolation weights precomputed for a fixed grid (hot path).

    Args:
        s_grid: (S,) strictly increasing body coordinates.
        joint_s: (n_joints,) joint coordinates.
    """

    def __init__(self, s_grid: np.ndarray, joint_s: np.ndarray) -> None:
        self.s_grid = np.asarray(s_grid, dtype=float).copy()
        self._idx, w = _interp_weights(self.s_grid, np.asarray(joint_s, dtype=float))
        self._w1 = w
        self._w0 = 1.0 - w

    def __call__(self, field_values: np.ndarray) -> np.ndarray:
        """(C, S) -> (C, n_joints); NaN entries count as 0."""
        u = np.asarray(field_values, dtype=float)
        if u.ndim != 2 or u.shape[1] != self.s_grid.size:
            raise ValueError(f"field_values must be (C, {self.s_grid.size}), got {u.shape}")
        u = np.nan_to_num(u, nan=0.0, posinf=0.0, neginf=0.0)
        return u[:, self._idx] * self._w0 + u[:, self._idx + 1] * self._w1


# ---- the corrected gait ------------------------------------------------------------------
def _clean(x: np.ndarray | None, n: int, name: str) -> np.ndarray:
    if x is None:
        return np.zeros(n)
    a = np.asarray(x, dtype=float)
    if a.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {a.shape}")
    return np.where(np.isfinite(a), a, 0.0)


class CorrectedGait:
    """Eq. 3 with a phase accumulator, rate-limited corrections and smooth saturation.

    Args:
        spec: the robot (n_joints, joint limit, actuator).
        params: nominal gait (A, omega, phi, b); ``set_params`` swaps it without a jump.
        max_amp_rate: rate limit of the applied amplitude a_i (rad/s), > 0.
        max_phase_rate: rate limit of each joint's phase offset psi_i (rad/s), > 0.
        max_offset_rate: rate limit of the applied (slow) offsets b_i (rad/s), > 0.
        max_travel_rate: rate limit of the applied travelling offsets (rad/s), > 0;
            None = ``bounds.head_offset_rate_rad_s``.
        max_delta_amp: |dA_i| is clipped to this (rad), >= 0.
        max_delta_phase: |dphi_i| is clipped to this (rad), >= 0.
        max_amplitude_rad: A_max, the applied amplitude is clipped into [0, A_max];
            None = the saturation limit.
        limits: saturation limits; None = ``SaturationLimits.from_spec(spec)``.
    """

    def __init__(self, spec: SnakeSpec, params: SerpenoidParams, *, bounds: CorrectionBounds | None = None,
                 max_amp_rate: float | None = None, max_phase_rate: float | None = None,
                 max_offset_rate: float = 0.05, max_travel_rate: float | None = None, max_delta_amp: float | None = None,
                 max_delta_phase: float | None = None, max_amplitude_rad: float | None = None,
                 limits: SaturationLimits | None = None) -> None:
        # The correction limits come from the one bounds object; an explicit keyword
        # overrides one field of it (used by studies of the gait alone).
        b = CorrectionBounds() if bounds is None else bounds
        max_amp_rate = b.amp_rate_rad_s if max_amp_rate is None else max_amp_rate
        max_phase_rate = b.phase_rate_rad_s if max_phase_rate is None else max_phase_rate
        max_delta_amp = b.amp_rad if max_delta_amp is None else max_delta_amp
        max_delta_phase = b.phase_rad if max_delta_phase is None else max_delta_phase
        max_travel_rate = b.head_offset_rate_rad_s if max_travel_rate is None else max_travel_rate
        for nm, v in (("max_amp_rate", max_amp_rate), ("max_phase_rate", max_phase_rate),
                      ("max_offset_rate", max_offset_rate), ("max_travel_rate", max_travel_rate)):
            if not (math.isfinite(v) and v > 0.0):
                raise SpecError(f"{nm}={v!r} must be a positive finite number (rad/s)")
        for nm, v in (("max_delta_amp", max_delta_amp), ("max_delta_phase", max_delta_phase)):
            if not (math.isfinite(v) and v >= 0.0):
                raise SpecError(f"{nm}={v!r} must be a non-negative finite number (rad)")
        self.spec = spec
        self.n = spec.n_joints
        self.limits = SaturationLimits.from_spec(spec) if limits is None else limits
        a_max = self.limits.limit_rad if max_amplitude_rad is None else max_amplitude_rad
        if not (math.isfinite(a_max) and 0.0 <= a_max <= math.pi / 2 + 0.2):
            raise ValueError(f"max_amplitude_rad={a_max!r} is outside its valid range [0, {math.pi / 2 + 0.2:.4f}]")
        self.max_amp_rate = float(max_amp_rate)
        self.max_phase_rate = float(max_phase_rate)
        self.max_offset_rate = float(max_offset_rate)
        self.max_travel_rate = float(max_travel_rate)
        self.max_delta_amp = float(max_delta_amp)
        self.max_delta_phase = float(max_delta_phase)
        self.max_amplitude_rad = float(a_max)
        self._i = np.arange(self.n, dtype=float)
        self._x = np.empty(self.n)
        self._zeros = np.zeros(self.n)
        self.set_params(params)
        self.reset()

    def set_params(self, params: SerpenoidParams) -> None:
        """Swap the nominal gait; applied amplitude, phase and offsets follow at their rate limits."""
        self.params = params
        self._b_nominal = params.offsets(self.n)

    def reset(self, *, phase0_rad: float = 0.0, start_amplitude_rad: float | None = None) -> None:
        """Start at the nominal gait: Theta = phase0, psi_i = i phi, a_i = A, b_i = b (nominal).

        Args:
            phase0_rad: initial base phase Theta (rad).
            start_amplitude_rad: initial applied amplitude (rad), e.g. 0 to ramp the wave
                in at ``max_amp_rate`` from a straight body; None = the nominal A.
        """
        p = self.params
        a0 = p.amplitude_rad if start_amplitude_rad is None else float(start_amplitude_rad)
        if not (math.isfinite(a0) and a0 >= 0.0):
            raise ValueError(f"start_amplitude_rad={start_amplitude_rad!r} must be a non-negative finite number")
        self.t = 0.0
        self.base_phase = float(phase0_rad) % _TWO_PI
        self.psi = self._i * p.phase_lag_rad
        self.amp = np.full(self.n, min(a0, self.max_amplitude_rad))
        self.offsets = self._b_nominal.copy()
        self.travel = np.zeros(self.n)
        self.q_star = self._output()
        self.qd_ff = np.zeros(self.n)

    def _checked(self, x: np.ndarray | None, name: str) -> np.ndarray:
        """A per-joint input as float64 (n,) for the kernel (zeros for None); wrong shapes raise."""
        if x is None:
            return self._zeros
        a = np.asarray(x, dtype=float)
        if a.shape != (self.n,):
            raise ValueError(f"{name} must have shape ({self.n},), got {a.shape}")
        return a

    @property
    def unsaturated(self) -> np.ndarray:
        """The last command before `sat` (rad), (n_joints,): where it exceeds the knee, sat is active."""
        return self._x

    @property
    def saturating(self) -> np.ndarray:
        """(n_joints,) bool: joints whose last command was in `sat`'s knee (beyond identity)."""
        return np.abs(self._x) > self.limits.knee * self.limits.limit_rad

    @property
    def theta(self) -> np.ndarray:
        """Per-joint phase Theta + psi_i (rad), (n_joints,)."""
        return self.base_phase + self.psi

    def continuity_bound(self, dt: float, omega_rad_s: float | None = None) -> float:
        """Largest possible |q*_i(t + dt) - q*_i(t)| of one step (rad); see module docstring."""
        w = self.params.omega_rad_s if omega_rad_s is None else omega_rad_s
        return (self.max_amplitude_rad * (w + self.max_phase_rate) + self.max_amp_rate + self.max_offset_rate
                + self.max_travel_rate) * dt

    _STATE_FIELDS = ("t", "base_phase", "psi", "amp", "offsets", "travel", "q_star", "qd_ff", "_x")

    def get_state(self) -> dict:
        """Everything that determines the future commands (copies): for rewinding and analysis."""
        st = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k in self._STATE_FIELDS
              for v in (getattr(self, k),)}
        st["params"] = self.params
        return st

    def set_state(self, state: dict) -> None:
        """Restore a `get_state` snapshot (bit-identical continuation)."""
        if state["params"] is not self.params:
            self.set_params(state["params"])
        for k in self._STATE_FIELDS:
            v = state[k]
            setattr(self, k, v.copy() if isinstance(v, np.ndarray) else v)

    def set_wave(self, *, amp: np.ndarray | None = None, psi: np.ndarray | None = None,
                 base_phase: float | None = None) -> np.ndarray:
        """Set the applied amplitude, per-joint phases and/or base phase directly and return q*.

        For analysis that places the gait at a chosen point of its orbit (the stability
        analysis' period map); normal stepping moves these only at their rate limits.
        """
        if amp is not None:
            self.amp = np.array(amp, dtype=float, copy=True).reshape(self.n)
        if psi is not None:
            self.psi = np.array(psi, dtype=float, copy=True).reshape(self.n)
        if base_phase is not None:
            self.base_phase = float(base_phase) % _TWO_PI
        self.q_star = self._output()
        return self.q_star.copy()

    def _output(self) -> np.ndarray:
        np.sin(self.base_phase + self.psi, out=self._x)
        self._x *= self.amp
        self._x += self.offsets
        self._x += self.travel
        return sat(self._x, self.limits)

    def step(self, dt: float, delta_amp: np.ndarray | None = None, delta_phase: np.ndarray | None = None, *,
             offsets: np.ndarray | None = None, omega_rad_s: float | None = None,
             amp_scale: np.ndarray | float | None = None,
             travel_offsets: np.ndarray | None = None) -> np.ndarray:
        """Advance the gait by dt and return the joint command q* (rad), (n_joints,).

        Args:
            dt: time step (s), > 0 (normally ``spec.control_period_s``).
            delta_amp: dA_i (rad), (n_joints,), clipped to +-max_delta_amp; None/NaN = 0.
            delta_phase: dphi_i (rad), (n_joints,), clipped to +-max_delta_phase; None/NaN = 0.
            offsets: target offsets b_i (rad), e.g. from `OffsetAdapter`; None = nominal.
            omega_rad_s: frequency for this step (rad/s), None = nominal; integrated, so
                changing it never jumps the phase.
            amp_scale: multiplies the amplitude target (e.g. `SafetySupervisor`'s
                ``amp_scale``), in [0, 1]; None = 1.
            travel_offsets: the travelling curvature offsets (rad), (n_joints,), e.g.
                from `TravellingOffset`, added to b_i: clipped to the joint's room
                beside the wave and rate-limited at ``max_travel_rate``; None/NaN = 0.

        Returns:
            q* (rad), strictly within +-limits.limit_rad. ``self.qd_ff`` holds the
            matching feed-forward rate d q*/dt (rad/s) at constant parameters.
        """
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt={dt!r} must be a positive finite number (s)")
        p = self.params
        w = p.omega_rad_s if omega_rad_s is None or not math.isfinite(omega_rad_s) else max(0.0, omega_rad_s)
        # np.clip's ufunc called directly, in place on fresh arrays: the same arithmetic,
        # without the Python dispatch (docs/performance.md)
        n = self.n
        da = self._checked(delta_amp, "delta_amp")
        dp = self._checked(delta_phase, "delta_phase")
        trav = self._checked(travel_offsets, "travel_offsets")
        if amp_scale is None:
            sc = _NO_SCALE
        else:
            sc = np.asarray(amp_scale, dtype=float).reshape(-1)
            if sc.size not in (1, n):
                raise ValueError(f"amp_scale must be a number or have shape ({n},), got {np.shape(amp_scale)}")
        if offsets is None:
            b_target = self._b_nominal
        else:
            b_target = np.clip(_clean(offsets, n, "offsets"), -self.limits.limit_rad, self.limits.limit_rad)
        self.base_phase = (self.base_phase + w * dt) % _TWO_PI
        self.t += dt
        lim = self.limits
        q, qd = np.empty(n), np.empty(n)
        gait_step_kernel(da, dp, sc, b_target, trav, self.amp, self.psi, self.offsets, self.travel, self._i,
                         p.amplitude_rad, p.phase_lag_rad, self.max_delta_amp, self.max_delta_phase,
                         self.max_amplitude_rad, self.max_amp_rate * dt, self.max_phase_rate * dt,
                         self.max_offset_rate * dt, self.max_travel_rate * dt, lim.knee, lim.limit_rad,
                         self.base_phase, w, self._x, q, qd)
        self.q_star = q
        self.qd_ff = qd
        return self.q_star.copy()


# ---- slow offset adaptation --------------------------------------------------------------
@dataclass(frozen=True)
class OffsetAdapterConfig:
    """Hysteresis and rate settings of the offset b_i adaptation (dimensionless unless named).

    Attributes:
        enter_threshold: |filtered imbalance| above which persistence starts counting, (0, 1].
        exit_threshold: |filtered imbalance| below which adaptation stops, [0, enter).
        min_duration_cycles: gait cycles the imbalance must persist (same sign) before b moves, > 0.
        filter_cycles: time constant of the imbalance low-pass, in gait cycles, > 0.
        gain_rad_per_s: db/dt per unit filtered imbalance (rad/s), > 0.
        max_rate_rad_s: |db/dt| limit (rad/s), > 0.
        max_offset_rad: |b_i| bound (rad), > 0.
        leak_cycles: when not engaged b relaxes to 0 with this time constant (gait cycles);
            None = b holds its value.
        sign: +1: more load on the left strip (positive imbalance) raises b_i (a positive
            joint angle swings the tailward link to the right, away from the left wall);
            -1 flips the convention.
    """

    enter_threshold: float = 0.3
    exit_threshold: float = 0.15
    min_duration_cycles: float = 2.0
    filter_cycles: float = 0.5
    gain_rad_per_s: float = 0.05
    max_rate_rad_s: float = 0.02
    max_offset_rad: float = 0.15
    leak_cycles: float | None = None
    sign: int = 1

    def __post_init__(self) -> None:
        def pos(nm: str) -> None:
            v = getattr(self, nm)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{nm}={v!r} must be a positive finite number")
        if not (0.0 < self.enter_threshold <= 1.0):
            raise ValueError(f"enter_threshold={self.enter_threshold!r} is outside its valid range (0, 1]")
        if not (0.0 <= self.exit_threshold < self.enter_threshold):
            raise ValueError(f"exit_threshold={self.exit_threshold!r} is outside its valid range "
                             f"[0, enter_threshold={self.enter_threshold})")
        for nm in ("min_duration_cycles", "filter_cycles", "gain_rad_per_s", "max_rate_rad_s", "max_offset_rad"):
            pos(nm)
        if self.leak_cycles is not None:
            pos("leak_cycles")
        if self.sign not in (1, -1):
            raise ValueError(f"sign={self.sign!r} must be +1 or -1")


class OffsetAdapter:
    """Slow b_i update from a persistent contact imbalance (Eq. 3's offset rule).

    Per joint: the imbalance m_i (e.g. (p_left - p_right) / (p_left + p_right), in
    [-1, 1]) is low-passed; once |m| exceeds ``enter_threshold`` with one sign for
    ``min_duration_cycles`` gait cycles the joint engages and b_i integrates
    sign * gain * m (rate-limited, bounded); it disengages when |m| falls below
    ``exit_threshold`` or the sign flips. Short contacts never move b.

    Args:
        n_joints: number of joints.
        config: settings.
    """

    def __init__(self, n_joints: int, config: OffsetAdapterConfig = OffsetAdapterConfig()) -> None:
        if not isinstance(n_joints, int) or n_joints < 1:
            raise ValueError(f"n_joints must be a positive integer, got {n_joints!r}")
        self.n = n_joints
        self.config = config
        self.reset()

    def reset(self) -> None:
        self.offsets = np.zeros(self.n)
        self.filtered = np.zeros(self.n)
        self.persist_s = np.zeros(self.n)
        self.engaged = np.zeros(self.n, dtype=bool)
        self._sign = np.zeros(self.n)
        self._engaged_sign = np.zeros(self.n)

    def step(self, dt: float, imbalance: np.ndarray, *, period_s: float) -> np.ndarray:
        """Update with one tick's imbalance and return the offsets b (rad), (n_joints,).

        Args:
            dt: time step (s), > 0.
            imbalance: (n_joints,) contact imbalance per joint in [-1, 1] (clipped);
                NaN = no evidence (counts as 0).
            period_s: current gait period (s), > 0: durations are counted in cycles.
        """
        c = self.config
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt={dt!r} must be a positive finite number (s)")
        if not (math.isfinite(period_s) and period_s > 0.0):
            raise ValueError(f"period_s={period_s!r} must be a positive finite number (s)")
        m = np.clip(_clean(imbalance, self.n, "imbalance"), -1.0, 1.0)
        self.filtered += min(1.0, dt / (c.filter_cycles * period_s)) * (m - self.filtered)
        f = self.filtered
        sgn = np.sign(f)
        above = np.abs(f) > c.enter_threshold
        same = above & (sgn == self._sign)
        self.persist_s = np.where(same, self.persist_s + dt, np.where(above, dt, 0.0))
        self._sign = np.where(above, sgn, 0.0)
        newly = ~self.engaged & (self.persist_s >= c.min_duration_cycles * period_s)
        self._engaged_sign = np.where(newly, sgn, self._engaged_sign)
        self.engaged |= newly
        self.engaged &= (np.abs(f) >= c.exit_threshold) & (sgn == self._engaged_sign)
        self._engaged_sign = np.where(self.engaged, self._engaged_sign, 0.0)
        rate = np.clip(c.sign * c.gain_rad_per_s * f, -c.max_rate_rad_s, c.max_rate_rad_s)
        if c.leak_cycles is not None:
            leak = -self.offsets / (c.leak_cycles * period_s)
            rate = np.where(self.engaged, rate, np.clip(leak, -c.max_rate_rad_s, c.max_rate_rad_s))
        else:
            rate = np.where(self.engaged, rate, 0.0)
        self.offsets = np.clip(self.offsets + rate * dt, -c.max_offset_rad, c.max_offset_rad)
        return self.offsets.copy()


def joint_imbalance(pressure_n: np.ndarray, spec: SnakeSpec, *, min_total_n: float = 1.0) -> np.ndarray:
    """Per-joint left-right contact imbalance from the pressure strips, for `OffsetAdapter`.

    At each instrumented link, m = (p_left - p_right) / (p_left + p_right), or 0 when the
    pair carries less than ``min_total_n`` (no contact); the link values are then
    interpolated linearly in s to the joints (``spec.joint_s`` from ``spec.link_s``).

    Args:
        pressure_n: (n_strips,) calibrated strip loads (N), ordered as ``spec.strip_names``;
            NaN strips count as 0, negative loads as 0.
        spec: the robot; needs both "left" and "right" strips.
        min_total_n: contact threshold of a strip pair (N), >= 0.

    Returns:
        (n_joints,) imbalance in [-1, 1]; positive = more load on the left.
    """
    sides = tuple(spec.sensors.pressure_strip_sides)
    if "left" not in sides or "right" not in sides:
        raise ValueError(f"joint_imbalance needs left and right strips, spec has {sides}")
    p = np.asarray(pressure_n, dtype=float)
    n_links = len(spec.instrumented_links)
    if p.shape != (n_links * len(sides),):
        raise ValueError(f"pressure_n must have shape ({n_links * len(sides)},), got {p.shape}")
    p = np.maximum(np.where(np.isfinite(p), p, 0.0), 0.0).reshape(n_links, len(sides))
    left, right = p[:, sides.index("left")], p[:, sides.index("right")]
    tot = left + right
    m = np.where(tot >= max(min_total_n, 1e-12), (left - right) / np.maximum(tot, 1e-12), 0.0)
    ls = np.asarray(spec.link_s)[list(spec.instrumented_links)]
    return np.interp(np.asarray(spec.joint_s), ls, m)
