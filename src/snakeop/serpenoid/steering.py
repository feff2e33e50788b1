"""Turning: a curvature offset set at the head that travels down the body ("follow the leader").

A symmetric serpenoid wave moves the body along a straight mean axis; to follow a curved
passage the offsets b_i of Eq. 3 must bend the mean axis where the passage bends, and
keep each bend where it is in space while the body slides through it. The head decides
the bend, b_0(t); joint i sits i link lengths behind joint 0 along the body, so it reaches
the place where the head turned once the body has advanced i l, and from then on it
carries the same bend:

    b_i(t) = b_0(t')   with   s(t') = s(t) - i l,     s(t) = integral of v dt,

i.e. for a constant forward speed v a pure delay tau_i = i l / v. `TravellingOffset` is
this delay line, indexed by the travelled arclength s (not by time), so a speed change
moves every joint's delay with it. A sample-and-hold lookup gives a step in b_0 to joint
i at the first tick with s(t) >= s(t_step) + i l: within one control tick of i l / v.

Curvature of a bend. A constant offset b on every joint (with the wave at amplitude A,
lag phi) turns each link's mean heading by b relative to its front neighbour. The
time-averaged body is then a polygon of step l J0(alpha) (each link's mean projection on
the mean axis, `axial_projection_factor`, alpha = `heading_amplitude`) turning by b per
step, so the mean axis is a circle of radius

    R = l J0(alpha) / (2 sin(b / 2))  ~=  l J0(alpha) / b          (`bend_radius_m`).

For a straight body (A = 0, J0 = 1) this is the circumradius l / (2 sin(b/2)) ~= l / b of
the polygon the joints lie on; the wave shortens each link's projection and tightens the
circle by J0(alpha) (0.83 for the spec's default wave). A body that slides along its own
mean axis (no net lateral slip) puts its head on that circle.

Forward speed estimate (`gait_speed_m_s`): proprioceptive, from the wave being applied:
the no-slip speed of the gait (`no_slip_speed`: l omega / |phi| J0(alpha)) times a slip
factor, the measured ÷ no-slip speed of the gait on open ground (`OPEN_GROUND_SLIP_FACTOR`).
It needs no vision and reacts to the supervisor's amplitude cuts and to phase corrections;
it does not see a stall (a pinned body), so in a jam the bend keeps travelling.
"""

from __future__ import annotations

import math

import numpy as np

from snakeop.core.errors import SpecError, check_nonnegative, check_positive
from snakeop.core.spec import SnakeSpec
from snakeop.serpenoid.gait import axial_projection_factor
from snakeop.serpenoid.kernels import gait_speed_kernel

__all__ = ["OPEN_GROUND_SLIP_FACTOR", "TravellingOffset", "bend_radius_m", "gait_speed_m_s", "offset_for_radius"]

#: Measured forward speed ÷ no-slip speed of the spec's default gait on open ground
#: (the rig's default floor, friction 0.45; head displacement over whole gait cycles
#: after 6 s). Measuring needs the rig, a higher layer:
#: ``tests/test_steering.py::test_open_ground_speed_matches_the_slip_factor`` measures
#: it and checks this constant against the rig.
OPEN_GROUND_SLIP_FACTOR = 0.74

#: The slip factor the steering baseline's bend travels with, and every steering policy's by
#: default (`snakeop.control.pipeline.GaitPipeline` picks it for a policy that ``steers``):
#: tuned with the gain (`snakeop.control.steering.tune_steering` around the shipped tuned
#: nominal, three refining grids: gains {0.3, 0.6, 0.9} × slip {0.2, 0.07, 0.03}, {1.2, 1.8} ×
#: {0.05, 0.1}, {1.8, 2.7} × {0.1, 0.15}; 16 distinct pairs, 51 traversals of ≤ 40 s on the 3
#: training elbows; best: gain 2.7, slip 0.1, 2 of 3 elbows passed, mean progress 0.98 m against
#: 0.29 m for the fixed gait). In these passages the body advances at 1–2 cm/s, ~0.05–0.1 of the
#: wave's no-slip speed, far below the open-ground 0.74: with 0.74 the bend runs down the body
#: ahead of the body's own progress.
STEERING_SLIP_FACTOR = 0.1

_TWO_PI = 2.0 * math.pi


def bend_radius_m(offset_rad: float, link_length_m: float, heading_amplitude_rad: float = 0.0) -> float:
    """Radius of the mean axis of a body with a constant offset b per joint (m), see the module.

    R = l J0(alpha) / (2 sin(|b| / 2)); inf for b = 0.
    """
    check_positive("link_length_m", link_length_m)
    b = abs(float(offset_rad))
    if b == 0.0:
        return math.inf
    return float(link_length_m * axial_projection_factor(heading_amplitude_rad) / (2.0 * math.sin(0.5 * b)))


def offset_for_radius(radius_m: float, link_length_m: float, heading_amplitude_rad: float = 0.0) -> float:
    """The per-joint offset b (rad, >= 0) whose mean axis has radius ``radius_m``: `bend_radius_m` inverted."""
    check_positive("radius_m", radius_m)
    x = link_length_m * axial_projection_factor(heading_amplitude_rad) / (2.0 * radius_m)
    if x > 1.0:
        raise SpecError(f"radius_m={radius_m} is tighter than one link can turn (min {link_length_m / 2:.4g} m)")
    return float(2.0 * math.asin(x))


def gait_speed_m_s(amp_rad: np.ndarray, psi_rad: np.ndarray, omega_rad_s: float, link_length_m: float,
                   slip_factor: float = OPEN_GROUND_SLIP_FACTOR) -> float:
    """Proprioceptive forward-speed estimate of the applied wave (m/s, >= 0).

    slip_factor × `no_slip_speed` of the wave the gait applies now: the mean applied
    amplitude, the mean lag between adjacent joints' applied phases (wrapped to
    (-pi, pi]) and the frequency. A wave travelling tail -> head (lag > 0), a standing
    wave (lag 0) or a curled-up gait (J0(alpha) <= 0) gives 0: the bend does not travel.

    Args:
        amp_rad: (n_joints,) applied amplitudes a_i.
        psi_rad: (n_joints,) applied phase offsets psi_i.
        omega_rad_s: frequency of this tick (rad/s).
        link_length_m: l (m).
        slip_factor: measured ÷ no-slip speed, >= 0.
    """
    psi = np.asarray(psi_rad, dtype=float).reshape(-1)
    amp = np.asarray(amp_rad, dtype=float).reshape(-1)
    if amp.size == 0 or psi.size < 2 or not math.isfinite(omega_rad_s) or omega_rad_s <= 0.0:
        return 0.0
    return float(gait_speed_kernel(amp, psi, float(omega_rad_s), float(link_length_m), float(slip_factor)))


class TravellingOffset:
    """The follow-the-leader delay line: b_0 at the head, b_i = b_0 from i l of travel ago.

    The head value is clipped to ±``max_offset_rad`` and rate-limited to
    ``max_rate_rad_s``; its history is stored against the travelled arclength s. A tick
    whose head value equals the last sample's stores nothing (the hold is exact); a new
    value is appended if the body advanced at least ``resolution_m`` since the last
    sample, else it overwrites that sample's value (moving the change back by less than
    ``resolution_m`` of travel). History older than the body's length is dropped, so
    memory is bounded (at most (n-1) l / resolution_m + 4 samples) whatever the speed.

    Args:
        n_joints: n; joint i is i l behind joint 0.
        link_length_m: l (m), > 0.
        max_offset_rad: |b_0| bound (rad), >= 0.
        max_rate_rad_s: |db_0/dt| bound (rad/s), > 0.
        resolution_m: arclength resolution of the history (m), > 0; default l / 128
            (0.6 mm for the spec: 0.05 s of travel at 1.25 cm/s).
    """

    def __init__(self, n_joints: int, link_length_m: float, *, max_offset_rad: float, max_rate_rad_s: float,
                 resolution_m: float | None = None) -> None:
        if not isinstance(n_joints, (int, np.integer)) or n_joints < 1:
            raise SpecError(f"n_joints must be a positive integer, got {n_joints!r}")
        self.n = int(n_joints)
        self.link_length_m = check_positive("link_length_m", link_length_m)
        self.max_offset_rad = check_nonnegative("max_offset_rad", max_offset_rad)
        self.max_rate_rad_s = check_positive("max_rate_rad_s", max_rate_rad_s)
        self.resolution_m = check_positive("resolution_m", link_length_m / 128.0 if resolution_m is None
                                           else resolution_m)
        self._span_m = (self.n - 1) * self.link_length_m
        self._cap = int(math.ceil(self._span_m / self.resolution_m)) + 4
        self._back = np.arange(self.n) * self.link_length_m
        self.reset()

    def reset(self, head_offset_rad: float = 0.0) -> None:
        """Start with the whole body at one bend (0: straight), nothing travelled."""
        b = float(np.clip(head_offset_rad, -self.max_offset_rad, self.max_offset_rad))
        self.s_m = 0.0
        self.head_rad = b
        self._s = np.empty(self._cap)
        self._b = np.empty(self._cap)
        self._s[0], self._b[0] = -math.inf, b  # what the body carried before the start
        self._s[1], self._b[1] = 0.0, b
        self._len = 2
        self.offsets = np.full(self.n, b)

    def step(self, dt: float, head_offset_rad: float | None, speed_m_s: float) -> np.ndarray:
        """Advance by dt at ``speed_m_s`` with the head's target b_0; return b_i (rad), (n_joints,).

        Args:
            dt: time step (s), > 0.
            head_offset_rad: the policy's b_0 target (rad); None or NaN = 0.
            speed_m_s: forward speed (m/s); negative or NaN counts as 0 (the body does
                not back the bend up its length).
        """
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt={dt!r} must be a positive finite number (s)")
        tgt = 0.0 if head_offset_rad is None else float(head_offset_rad)
        if not math.isfinite(tgt):
            tgt = 0.0
        tgt = min(max(tgt, -self.max_offset_rad), self.max_offset_rad)
        step = self.max_rate_rad_s * dt
        self.head_rad += min(max(tgt - self.head_rad, -step), step)
        v = float(speed_m_s)
        if math.isfinite(v) and v > 0.0:
            self.s_m += v * dt
        n = self._len
        if self.head_rad != self._b[n - 1]:  # an unchanged value needs no sample (hold)
            if self.s_m - self._s[n - 1] >= self.resolution_m:
                if n == self._cap:  # cannot happen after pruning; kept as a guard
                    self._drop(1)
                    n = self._len
                self._s[n], self._b[n] = self.s_m, self.head_rad
                self._len = n + 1
            else:  # moves this change back by less than resolution_m of travel
                self._b[n - 1] = self.head_rad
        # drop samples shadowed for every joint: keep the last one at or before s - span
        k = int(np.searchsorted(self._s[:self._len], self.s_m - self._span_m, side="right")) - 1
        if k > 0:
            self._drop(k)
        idx = np.searchsorted(self._s[:self._len], self.s_m - self._back, side="right") - 1
        self.offsets = self._b[np.maximum(idx, 0)]
        return self.offsets.copy()

    def _drop(self, k: int) -> None:
        n = self._len
        self._s[:n - k] = self._s[k:n]
        self._b[:n - k] = self._b[k:n]
        self._len = n - k

    def get_state(self) -> dict:
        """Everything that determines the future offsets (copies)."""
        n = self._len
        return {"s_m": self.s_m, "head_rad": self.head_rad, "s_hist": self._s[:n].copy(),
                "b_hist": self._b[:n].copy(), "offsets": self.offsets.copy()}

    def set_state(self, state: dict) -> None:
        """Restore a `get_state` snapshot."""
        n = len(state["s_hist"])
        if n > self._cap or len(state["offsets"]) != self.n:
            raise SpecError(f"travelling-offset state does not fit this body (history {n} > {self._cap} "
                            f"or {len(state['offsets'])} joints != {self.n})")
        self.s_m = float(state["s_m"])
        self.head_rad = float(state["head_rad"])
        self._s[:n] = state["s_hist"]
        self._b[:n] = state["b_hist"]
        self._len = n
        self.offsets = np.array(state["offsets"], dtype=float)

    @classmethod
    def from_spec(cls, spec: SnakeSpec, *, max_offset_rad: float, max_rate_rad_s: float) -> "TravellingOffset":
        return cls(spec.n_joints, spec.link_length_m, max_offset_rad=max_offset_rad, max_rate_rad_s=max_rate_rad_s)
