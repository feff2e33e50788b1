"""The serpenoid gait of Eq. 1 and closed-form gait-design helpers.

Eq. 1:  q_i(t) = A sin(omega t + i phi) + b_i,  i = 0 .. n_joints-1 indexed from the head.

With ``+ i phi`` a negative phase lag makes the wave travel head -> tail, so the snake
moves head first ("forward").

Kinematic conventions (those of `snakeop.dynamics.scene`): the head frame is the frame
of link 0, its origin at the head's front end, x pointing forward along the head link,
z up. Link k is drawn from its front joint backwards along its own -x axis, and joint
k-1 rotates link k about +z relative to link k-1, so the heading of link k in the head
frame is  theta_k = sum_{j<k} q_j  (theta_0 = 0).

Heading wave. Summing Eq. 1 (b = 0) gives

    theta_k(t) = A / (2 sin(phi/2)) * [cos(omega t - phi/2) - cos(omega t + (k - 1/2) phi)],

a rigid rotation common to all links plus a travelling heading wave of amplitude
``alpha = A / (2 |sin(phi/2)|)`` about the body's mean axis (`heading_amplitude`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from snakeop.core.config import known_kwargs
from snakeop.core.errors import check_range
from snakeop.core.spec import SnakeSpec

__all__ = [
    "SerpenoidParams",
    "joint_angles",
    "body_curve",
    "envelope_width",
    "mean_axis_angle",
    "waves_on_body",
    "heading_amplitude",
    "envelope_keeping_amplitude",
    "EnvelopeKeeper",
    "WidthFit",
    "axial_projection_factor",
    "no_slip_speed",
    "BESSEL_J0_FIRST_ZERO",
]

#: First zero of the Bessel function J0 (dimensionless): heading amplitudes beyond it
#: make the no-slip projection factor non-positive (the body curls back on itself).
BESSEL_J0_FIRST_ZERO = 2.404825557695773

_MAX_AMPLITUDE_RAD = math.pi / 2 + 0.2  # the spec's largest admissible joint limit
_MAX_OMEGA_RAD_S = 2.0 * math.pi * 5.0  # 5 Hz, the spec's largest gait frequency
_N_QUAD = 64  # periodic trapezoid nodes: exact to ~1e-16 for heading amplitudes < 3 rad


@dataclass(frozen=True)
class SerpenoidParams:
    """Parameters of Eq. 1 (frozen, validated).

    Attributes:
        amplitude_rad: A, joint amplitude (rad), in [0, pi/2 + 0.2].
        omega_rad_s: temporal frequency omega (rad/s), in (0, 10 pi].
        phase_lag_rad: phi, phase lag between adjacent joints (rad), in [-pi, pi];
            negative = wave travels head -> tail = forward.
        offsets_rad: b_i per joint (rad), a tuple (or None for all zeros); each
            |b_i| <= pi/2. Lists and arrays are converted to tuples.
    """

    amplitude_rad: float
    omega_rad_s: float
    phase_lag_rad: float
    offsets_rad: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        check_range("amplitude_rad", self.amplitude_rad, 0.0, _MAX_AMPLITUDE_RAD)
        check_range("omega_rad_s", self.omega_rad_s, 0.0, _MAX_OMEGA_RAD_S, lo_open=True)
        check_range("phase_lag_rad", self.phase_lag_rad, -math.pi, math.pi)
        if self.offsets_rad is not None:
            b = np.asarray(self.offsets_rad, dtype=float)
            if b.ndim != 1 or b.size == 0:
                raise ValueError(f"offsets_rad must be a non-empty 1-D sequence, got shape {b.shape}")
            if not np.all(np.isfinite(b)) or np.any(np.abs(b) > math.pi / 2):
                raise ValueError(f"offsets_rad must be finite with |b_i| <= pi/2, got {b.tolist()}")
            object.__setattr__(self, "offsets_rad", tuple(float(x) for x in b))

    @classmethod
    def from_spec(cls, spec: SnakeSpec) -> "SerpenoidParams":
        """The spec's open-space default gait (zero offsets)."""
        g = spec.gait
        return cls(amplitude_rad=g.amplitude_rad, omega_rad_s=g.omega_rad_s, phase_lag_rad=g.phase_lag_rad)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "SerpenoidParams":
        """Build from a mapping; unknown keys are errors."""
        return cls(**known_kwargs(cls, data))

    def to_dict(self) -> dict[str, Any]:
        return {"amplitude_rad": self.amplitude_rad, "omega_rad_s": self.omega_rad_s,
                "phase_lag_rad": self.phase_lag_rad,
                "offsets_rad": None if self.offsets_rad is None else list(self.offsets_rad)}

    @property
    def frequency_hz(self) -> float:
        return self.omega_rad_s / (2.0 * math.pi)

    @property
    def period_s(self) -> float:
        return 2.0 * math.pi / self.omega_rad_s

    def offsets(self, n_joints: int) -> np.ndarray:
        """b as an (n_joints,) array (zeros when ``offsets_rad`` is None)."""
        if self.offsets_rad is None:
            return np.zeros(n_joints)
        if len(self.offsets_rad) != n_joints:
            raise ValueError(f"offsets_rad has {len(self.offsets_rad)} entries but n_joints={n_joints}")
        return np.asarray(self.offsets_rad, dtype=float)


def joint_angles(params: SerpenoidParams, t: float | np.ndarray, n_joints: int) -> np.ndarray:
    """Eq. 1 at time(s) t.

    Args:
        params: the gait.
        t: controller time (s), a scalar or an array of shape (T,).
        n_joints: number of joints (head = joint 0).

    Returns:
        Joint angles (rad): shape (n_joints,) for scalar t, (T, n_joints) for t of shape (T,).
    """
    if not isinstance(n_joints, (int, np.integer)) or n_joints < 1:
        raise ValueError(f"n_joints must be a positive integer, got {n_joints!r}")
    i = np.arange(n_joints)
    b = params.offsets(n_joints)
    tt = np.asarray(t, dtype=float)
    phase = params.omega_rad_s * tt[..., None] + i * params.phase_lag_rad
    return params.amplitude_rad * np.sin(phase) + b


def _curve_from_angles(q: np.ndarray, link_length_m: float) -> np.ndarray:
    """Forward kinematics: joint angles (..., n_joints) -> points (..., n_joints + 2, 2)."""
    heading = np.concatenate([np.zeros(q.shape[:-1] + (1,)), np.cumsum(q, axis=-1)], axis=-1)
    step = -link_length_m * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    pts = np.concatenate([np.zeros(q.shape[:-1] + (1, 2)), np.cumsum(step, axis=-2)], axis=-2)
    return pts


def body_curve(params: SerpenoidParams, t: float | np.ndarray, spec: SnakeSpec) -> np.ndarray:
    """Backbone polyline of the commanded gait in the head frame (see module docstring).

    Args:
        params: the gait.
        t: time (s), scalar or (T,).
        spec: the robot (n_links, link_length_m).

    Returns:
        Points (m): (n_links + 1, 2) for scalar t, (T, n_links + 1, 2) otherwise; row 0
        is the head's front end, row k (1..n_joints) joint k-1, the last row the tail end.
    """
    q = joint_angles(params, t, spec.n_joints)
    return _curve_from_angles(q, spec.link_length_m)


def mean_axis_angle(params: SerpenoidParams, t: float | np.ndarray, n_joints: int) -> np.ndarray:
    """Heading of the body's mean axis in the head frame (rad), scalar t -> (), (T,) -> (T,).

    The mean axis is the axis about which the link headings oscillate: the common
    rotation A cos(omega t - phi/2) / (2 sin(phi/2)) of the heading-wave decomposition
    (module docstring), plus the mean over links of the static heading sum_{j<k} b_j the
    offsets add. For phi = 0 (no travelling wave) the head-to-tail chord is used instead.
    """
    tt = np.asarray(t, dtype=float)
    b = params.offsets(n_joints)
    static = float(np.mean(np.concatenate([[0.0], np.cumsum(b)])))
    s = math.sin(0.5 * params.phase_lag_rad)
    if abs(s) < 1e-9:
        pts = _curve_from_angles(joint_angles(params, tt, n_joints), 1.0)
        d = pts[..., 0, :] - pts[..., -1, :]
        return np.arctan2(d[..., 1], d[..., 0])
    wave = params.amplitude_rad * np.cos(params.omega_rad_s * tt - 0.5 * params.phase_lag_rad) / (2.0 * s)
    return wave + static


def _widths(pts: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Spread of points (..., P, 2) perpendicular to the axis headings (...) -> (...)."""
    perp = pts[..., 1] * np.cos(axis)[..., None] - pts[..., 0] * np.sin(axis)[..., None]
    return perp.max(axis=-1) - perp.min(axis=-1)


def envelope_width(params: SerpenoidParams, spec: SnakeSpec, *, n_samples: int = 96) -> float:
    """Lateral extent of the moving body: what must fit inside a passage (m).

    A gait-design quantity (from the commanded parameters, maximum over a period); the
    MPC's one-pose measurement from joint angles is `snakeop.mpc_baselines.mpc.principal_axis_width`.

    The width at time t is the spread of the joint and end points perpendicular to
    the body's mean axis (`mean_axis_angle`, the axis of the passage the gait would
    travel along); a capsule body adds its diameter (the polyline's extremes are at its
    vertices, so this is exact for the union of capsules). The envelope is the maximum
    over one gait period, sampled at ``n_samples`` instants and refined by a parabola
    through the best sample and its neighbours.

    For a long body and small |phi| it approaches the continuous serpenoid's
    pi l H0(alpha) / |phi| + d (H0 the Struve function, alpha = `heading_amplitude`),
    which grows with A up to alpha ~ 1.99 rad and shrinks beyond (the body curls).

    Args:
        params: the gait (offsets included).
        spec: the robot.
        n_samples: time samples over one period (>= 8).

    Returns:
        Envelope width (m) >= spec.diameter_m.
    """
    if not isinstance(n_samples, int) or n_samples < 8:
        raise ValueError(f"n_samples must be an integer >= 8, got {n_samples!r}")
    nj = spec.n_joints

    def width(t: np.ndarray) -> np.ndarray:
        return _widths(body_curve(params, t, spec), mean_axis_angle(params, t, nj))

    tau = np.arange(n_samples) * (params.period_s / n_samples)
    w = width(tau)
    k = int(np.argmax(w))
    wm, w0, wp = w[k - 1], w[k], w[(k + 1) % n_samples]
    den = wm - 2.0 * w0 + wp
    best = float(w0)
    if den < 0.0:
        x = 0.5 * (wm - wp) / den  # parabola vertex, within half a sample of a local max
        tk = (k + float(np.clip(x, -1.0, 1.0))) * params.period_s / n_samples
        best = max(best, float(width(np.array([tk]))[0]))
    return best + spec.diameter_m


def waves_on_body(params: SerpenoidParams, n_joints: int) -> float:
    """Number of body waves, n |phi| / 2 pi (dimensionless)."""
    if not isinstance(n_joints, (int, np.integer)) or n_joints < 1:
        raise ValueError(f"n_joints must be a positive integer, got {n_joints!r}")
    return n_joints * abs(params.phase_lag_rad) / (2.0 * math.pi)


def heading_amplitude(params: SerpenoidParams) -> float:
    """Amplitude of the travelling link-heading wave, A / (2 |sin(phi/2)|) (rad).

    Raises:
        ValueError: phase_lag_rad = 0 (a standing wave has no travelling heading wave).
    """
    s = abs(math.sin(0.5 * params.phase_lag_rad))
    if s < 1e-12:
        raise ValueError("phase_lag_rad must be non-zero for a travelling wave (valid: 0 < |phi| <= pi)")
    return params.amplitude_rad / (2.0 * s)


def envelope_keeping_amplitude(amplitude_rad: float | np.ndarray, phase_lag_rad: float | np.ndarray,
                               reference_phase_lag_rad: float | np.ndarray) -> float | np.ndarray:
    """The joint amplitude at ``phase_lag_rad`` whose wave is as wide as ``amplitude_rad``'s at the reference lag.

    Summing the heading wave once more gives the lateral displacement of the joints: for
    a small heading amplitude (sin theta ~ theta) it is a travelling wave of amplitude

        l * alpha / (2 |sin(phi/2)|) = l A / (4 sin^2(phi/2)),

    so the body's lateral swing about its mean axis, what must fit inside a passage
    beside the diameter (`envelope_width`), stays the same when A scales with
    sin^2(phi/2):  A(phi) = A_ref sin^2(phi/2) / sin^2(phi_ref/2). A longer wave (|phi|
    smaller) at the same amplitude is wider; at the same width it has a smaller amplitude.
    The relation is exact in the small-amplitude limit; for the tuned nominal (A 0.28 rad,
    phi -1.51 rad) `envelope_width` stays within 1.5 % of the nominal's swing over
    |phi - phi_ref| <= 0.5 rad (tests/test_serpenoid.py), where A alone at the new lag
    changes it by a factor 0.66 to 2.0.

    Args:
        amplitude_rad: the amplitude at the reference lag (rad), scalar or array.
        phase_lag_rad: the new phase lag(s) (rad), broadcast with ``amplitude_rad``.
        reference_phase_lag_rad: the reference lag(s) phi_ref (rad), non-zero; swapping
            the two lags inverts the map.

    Raises:
        ValueError: a reference lag with |sin(phi_ref/2)| < 1e-3 (a standing wave has no
            lateral travelling wave to keep).
    """
    out = EnvelopeKeeper(reference_phase_lag_rad)(amplitude_rad, phase_lag_rad)
    return float(out) if out.ndim == 0 else out


def phase_from_lag(lag_rad: np.ndarray) -> np.ndarray:
    """Eq. 3's per-joint phase corrections Δφ_i from a local phase-lag field δφ_i (last axis: joints 0..n-1).

    Eq. 3 gives joint i the phase offset ψ_i = i (φ + Δφ_i): the whole correction is
    multiplied by the joint's index, so noise in Δφ_i grows along the body and two
    neighbours with independent errors disagree by ~ i × the error. The local lag field
    states the lag between joint i−1 and joint i instead, ψ_i − ψ_{i−1} = φ + δφ_i, so
    ψ_i = i φ + Σ_{j=1..i} δφ_j and

        Δφ_i = (1/i) Σ_{j=1..i} δφ_j   (i ≥ 1),   Δφ_0 = δφ_0

    (joint 0's offset is 0 whatever its correction; δφ_0 keeps the map invertible). A
    constant field is the same in both (δφ ≡ c gives Δφ ≡ c, Eq. 3's i·c); the
    neighbours' lag error is δφ_i's own, whatever i; and a Δφ_i is a mean of δφ values,
    so bounding δφ bounds Δφ by the same bound.
    """
    lag = np.asarray(lag_rad, dtype=float)
    n = lag.shape[-1]
    out = np.empty_like(lag)
    out[..., 0] = lag[..., 0]
    if n > 1:
        out[..., 1:] = np.cumsum(lag[..., 1:], axis=-1) / np.arange(1, n)
    return out


def lag_from_phase(phase_rad: np.ndarray) -> np.ndarray:
    """The local phase-lag field δφ of Eq. 3's phase corrections Δφ (last axis: joints): the
    inverse of `phase_from_lag`, δφ_0 = Δφ_0, δφ_i = i Δφ_i − (i−1) Δφ_{i−1}."""
    ph = np.asarray(phase_rad, dtype=float)
    i = np.arange(ph.shape[-1], dtype=float)
    acc = i * ph  # the accumulated correction i Δφ_i
    out = np.empty_like(ph)
    out[..., 0] = ph[..., 0]
    out[..., 1:] = np.diff(acc, axis=-1)
    return out


class EnvelopeKeeper:
    """`envelope_keeping_amplitude` with its reference lag fixed: checked and its sin²(φ_ref/2)
    computed once (the operator's policy converts its amplitude output with one every tick).

    Raises:
        ValueError: a reference lag with |sin(phi_ref/2)| < 1e-3, as `envelope_keeping_amplitude`.
    """

    def __init__(self, reference_phase_lag_rad: float | np.ndarray) -> None:
        s_ref = np.sin(0.5 * np.asarray(reference_phase_lag_rad, dtype=float))
        if not np.all(np.abs(s_ref) >= 1e-3):  # False for NaN too
            raise ValueError(f"reference_phase_lag_rad={reference_phase_lag_rad!r} must be a finite, non-zero "
                             f"phase lag (|sin(phi/2)| >= 1e-3)")
        self._inv_s2_ref = 1.0 / (s_ref * s_ref)

    def __call__(self, amplitude_rad: float | np.ndarray, phase_lag_rad: float | np.ndarray) -> np.ndarray:
        """The joint amplitude(s) at ``phase_lag_rad`` as wide as ``amplitude_rad`` at the reference lag."""
        s = np.sin(0.5 * np.asarray(phase_lag_rad, dtype=float))
        return np.asarray(amplitude_rad, dtype=float) * (s * s) * self._inv_s2_ref


class WidthFit:
    """The largest joint amplitude whose wave fits a passage: the gait-level clearance bound.

    The wave's lateral swing about its mean axis is proportional to A / sin²(φ/2) for a
    small heading amplitude (`envelope_keeping_amplitude`), and `envelope_width` adds the
    diameter d. Calibrated exactly at the nominal gait (A0, φ0, its envelope E0 by the
    chain's forward kinematics), the amplitude whose envelope at lag φ is w is

        A_fit(w, φ) = A0 · max(w − d, 0) / (E0 − d) · sin²(φ/2) / sin²(φ0/2),

    exact at the nominal (A_fit(E0, φ0) = A0) and within `envelope_keeping_amplitude`'s
    accuracy around it (tests/test_serpenoid.py checks it against `envelope_width`).

    Args:
        nominal: the nominal gait the corrections are around (a travelling wave, with
            |sin(φ0/2)| >= 1e-3 and A0 > 0).
        spec: the robot (link length and diameter through `envelope_width`).

    Raises:
        ValueError: a standing or zero-amplitude nominal (no swing to scale).
    """

    def __init__(self, nominal: SerpenoidParams, spec: SnakeSpec) -> None:
        if not nominal.amplitude_rad > 0.0:
            raise ValueError(f"WidthFit needs a nominal with a positive amplitude, got {nominal.amplitude_rad!r}")
        self._keep = EnvelopeKeeper(nominal.phase_lag_rad)
        self.amplitude_rad = float(nominal.amplitude_rad)
        self.phase_lag_rad = float(nominal.phase_lag_rad)
        self.diameter_m = float(spec.diameter_m)
        self.nominal_envelope_m = float(envelope_width(nominal, spec))
        self._per_swing = self.amplitude_rad / (self.nominal_envelope_m - self.diameter_m)

    def amplitude(self, width_m: float, phase_lag_rad: float | np.ndarray) -> np.ndarray:
        """A_fit (rad) for a passage ``width_m`` wide at lag(s) ``phase_lag_rad``; 0 when w <= d."""
        a_nom_lag = self._per_swing * max(float(width_m) - self.diameter_m, 0.0)
        return self._keep(a_nom_lag, phase_lag_rad)


def axial_projection_factor(heading_amplitude_rad: float | np.ndarray) -> float | np.ndarray:
    """Time-average of cos(heading relative to the mean axis): J0(alpha) (dimensionless).

    A link whose heading about the mean axis is alpha cos(omega t + c) projects, on time
    average, ``J0(alpha) * link_length`` onto the axis. Evaluated by the periodic
    trapezoid rule (exact to rounding for alpha < 3 rad), no scipy needed.
    """
    a = np.asarray(heading_amplitude_rad, dtype=float)
    x = (np.arange(_N_QUAD) + 0.5) * (2.0 * math.pi / _N_QUAD)
    out = np.cos(a[..., None] * np.sin(x)).mean(axis=-1)
    return float(out) if out.ndim == 0 else out


def no_slip_speed(params: SerpenoidParams, spec: SnakeSpec) -> float:
    """Forward speed if the body slid only along its own curve, like a train on a track (m/s).

    The shape advances by one link along the body every |phi| / omega seconds, so
    without lateral slip the body slides along its path at l omega / |phi|. Per wave the
    path of arc length 2 pi l / |phi| projects onto the mean axis by the time-averaged
    factor J0(alpha) (`axial_projection_factor`, alpha = `heading_amplitude`), so

        v = (l omega / |phi|) * J0(A / (2 |sin(phi/2)|)).

    Offsets b_i are ignored (they bend the track, not the wave speed along it).

    Args:
        params: the gait (phase_lag_rad != 0).
        spec: the robot (link_length_m).

    Returns:
        Speed (m/s), signed: positive = head first (phi < 0), negative = tail first.
        Non-positive magnitudes mean alpha is past J0's first zero: the gait curls up.
    """
    alpha = heading_amplitude(params)
    phi = params.phase_lag_rad
    v = spec.link_length_m * params.omega_rad_s / abs(phi) * axial_projection_factor(alpha)
    return float(-math.copysign(v, phi))
