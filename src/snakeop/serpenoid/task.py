"""The paper's low-rate task command and a gait-design helper that picks a nominal gait from it.

The task command says how fast to go and which body waves are permissible. In
campaigns controllers are NOT told the passage width; `choose_nominal_gait`'s
``passage_width_m`` is for gait design (sweeps, physical-limit studies) only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from snakeop.core.spec import SnakeSpec
from snakeop.serpenoid.gait import (
    BESSEL_J0_FIRST_ZERO,
    SerpenoidParams,
    axial_projection_factor,
    envelope_width,
)

__all__ = ["WaveFamily", "TaskCommand", "choose_nominal_gait", "DESIGN_HEADING_AMPLITUDE_RAD"]

#: Largest heading amplitude alpha (rad) the design search considers: below the
#: continuous serpenoid's width maximum (Struve H0 peaks at alpha ~ 1.99) and J0's
#: first zero (2.405), so the envelope grows and the no-slip speed falls with A.
DESIGN_HEADING_AMPLITUDE_RAD = 1.95
_MAX_A = math.pi / 2 + 0.2


def _range(name: str, r: tuple[float, float], lo: float, hi: float, *, lo_open: bool = False) -> tuple[float, float]:
    try:
        a, b = (float(x) for x in r)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a (lo, hi) pair, got {r!r}") from None
    ok_lo = (a > lo) if lo_open else (a >= lo)
    if not (math.isfinite(a) and math.isfinite(b) and ok_lo and a <= b <= hi):
        raise ValueError(f"{name}={r!r} must satisfy {lo} {'<' if lo_open else '<='} lo <= hi <= {hi}")
    return (a, b)


@dataclass(frozen=True)
class WaveFamily:
    """The permissible body waves of a task command.

    Attributes:
        amplitude_range_rad: (lo, hi) joint amplitude A (rad), within [0, pi/2 + 0.2].
        phase_lag_range_rad: (lo, hi) phase lag phi (rad), within [-pi, pi] and of one sign
            (negative = head first); 0 is excluded (no travelling wave).
        frequency_range_hz: (lo, hi) gait frequency (Hz), within (0, 5].
    """

    amplitude_range_rad: tuple[float, float] = (0.1, 1.0)
    phase_lag_range_rad: tuple[float, float] = (-1.2, -0.3)
    frequency_range_hz: tuple[float, float] = (0.1, 1.5)

    def __post_init__(self) -> None:
        amp = _range("amplitude_range_rad", self.amplitude_range_rad, 0.0, _MAX_A)
        object.__setattr__(self, "amplitude_range_rad", amp)
        ph = _range("phase_lag_range_rad", self.phase_lag_range_rad, -math.pi, math.pi)
        if ph[0] <= 0.0 <= ph[1]:
            raise ValueError(f"phase_lag_range_rad={self.phase_lag_range_rad!r} must not contain 0 "
                             "(one travel direction; negative = head first)")
        object.__setattr__(self, "phase_lag_range_rad", ph)
        object.__setattr__(self, "frequency_range_hz",
                           _range("frequency_range_hz", self.frequency_range_hz, 0.0, 5.0, lo_open=True))

    @classmethod
    def around_spec(cls, spec: SnakeSpec, *, rel: float = 0.5) -> "WaveFamily":
        """A family spanning the spec's default gait by +-rel (relative), clipped to valid ranges."""
        if not (math.isfinite(rel) and 0.0 <= rel < 1.0):
            raise ValueError(f"rel={rel!r} is outside its valid range [0, 1)")
        g = spec.gait
        a = (g.amplitude_rad * (1 - rel), min(spec.joint_limit_rad, g.amplitude_rad * (1 + rel)))
        p = sorted((g.phase_lag_rad * (1 - rel), max(-math.pi, min(math.pi, g.phase_lag_rad * (1 + rel)))))
        f = (g.frequency_hz * (1 - rel), min(5.0, g.frequency_hz * (1 + rel)))
        return cls(amplitude_range_rad=a, phase_lag_range_rad=(p[0], p[1]), frequency_range_hz=f)


@dataclass(frozen=True)
class TaskCommand:
    """The low-rate task command: desired forward speed and the permissible waves.

    Attributes:
        forward_speed_m_s: desired speed along the passage (m/s), in (0, 2].
        wave_family: permissible waves.
    """

    forward_speed_m_s: float = 0.05
    wave_family: WaveFamily = field(default_factory=WaveFamily)

    def __post_init__(self) -> None:
        v = self.forward_speed_m_s
        if not (isinstance(v, (int, float)) and math.isfinite(v) and 0.0 < v <= 2.0):
            raise ValueError(f"forward_speed_m_s={v!r} is outside its valid range (0, 2]")
        if not isinstance(self.wave_family, WaveFamily):
            raise ValueError(f"wave_family must be a WaveFamily, got {type(self.wave_family).__name__}")

    @classmethod
    def from_spec(cls, spec: SnakeSpec, forward_speed_m_s: float, *, rel: float = 0.5) -> "TaskCommand":
        """The desired speed (e.g. ``SceneInfo.forward_speed_m_s``) with `WaveFamily.around_spec`."""
        return cls(forward_speed_m_s=forward_speed_m_s, wave_family=WaveFamily.around_spec(spec, rel=rel))


def _bisect_last_true(pred, lo: float, hi: float, tol: float) -> float:
    """Largest x in [lo, hi] with pred(x) true, given pred(lo) true and monotone (true then false)."""
    if pred(hi):
        return hi
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if pred(mid):
            lo = mid
        else:
            hi = mid
    return lo


def choose_nominal_gait(task: TaskCommand, spec: SnakeSpec, *, passage_width_m: float | None = None,
                        n_phase: int = 33, tol_rad: float = 1e-4) -> SerpenoidParams:
    """The largest-amplitude serpenoid of the task's family that fits and meets the speed.

    For each phase lag on an ``n_phase``-point grid over the family's range, the
    amplitude is the largest one in the family's range (and with heading amplitude at
    most `DESIGN_HEADING_AMPLITUDE_RAD`) whose `envelope_width` fits the passage (if a
    width is given) and whose no-slip speed reaches the desired speed at a frequency
    in the family's range. omega then solves  no_slip_speed = desired speed
    (omega = v |phi| / (l J0(alpha))), raised to the family's lowest frequency if
    below it (the no-slip speed then exceeds the desired one). Ties in amplitude go to
    the lowest frequency (least actuator effort).

    Args:
        task: desired speed and wave family.
        spec: the robot.
        passage_width_m: passage width (m) the envelope must fit, None = unconstrained.
            A design input only: campaign controllers are never told it.
        n_phase: phase-lag grid size (>= 2).
        tol_rad: amplitude bisection tolerance (rad), > 0.

    Returns:
        The chosen gait (zero offsets).

    Raises:
        ValueError: no member of the family fits the width and reaches the speed.
    """
    if passage_width_m is not None and not (math.isfinite(passage_width_m) and passage_width_m > 0):
        raise ValueError(f"passage_width_m={passage_width_m!r} must be a positive finite number (m)")
    if not isinstance(n_phase, int) or n_phase < 2:
        raise ValueError(f"n_phase must be an integer >= 2, got {n_phase!r}")
    if not (math.isfinite(tol_rad) and tol_rad > 0):
        raise ValueError(f"tol_rad={tol_rad!r} must be a positive finite number")
    fam = task.wave_family
    a_lo, a_hi = fam.amplitude_range_rad
    w_lo, w_hi = (2.0 * math.pi * f for f in fam.frequency_range_hz)
    v, ell = task.forward_speed_m_s, spec.link_length_m
    best: tuple[float, float, float] | None = None  # (A, -omega, phi)
    reasons: set[str] = set()
    for phi in np.linspace(*fam.phase_lag_range_rad, n_phase):
        phi = float(phi)
        s2 = 2.0 * abs(math.sin(0.5 * phi))
        cap = min(a_hi, DESIGN_HEADING_AMPLITUDE_RAD * s2)
        if cap < a_lo:
            reasons.add("amplitude range exceeds the design heading amplitude")
            continue
        # The speed is reachable iff J0(alpha) >= v |phi| / (l omega_max); J0 falls on [0, 2.405].
        j_req = v * abs(phi) / (ell * w_hi)
        if axial_projection_factor(a_lo / s2) < j_req:
            reasons.add("desired speed unreachable within the frequency range")
            continue
        cap = _bisect_last_true(lambda a: axial_projection_factor(a / s2) >= j_req, a_lo, cap, tol_rad)

        def env(a: float) -> float:
            return envelope_width(SerpenoidParams(a, w_hi, phi), spec)

        if passage_width_m is not None:
            if env(a_lo) > passage_width_m:
                reasons.add("envelope of the smallest amplitude exceeds the passage width")
                continue
            cap = _bisect_last_true(lambda a: env(a) <= passage_width_m, a_lo, cap, tol_rad)
        alpha = min(cap / s2, BESSEL_J0_FIRST_ZERO)
        omega = min(w_hi, max(w_lo, v * abs(phi) / (ell * axial_projection_factor(alpha))))
        cand = (cap, -omega, phi)
        if best is None or cand[0] > best[0] + tol_rad or (abs(cand[0] - best[0]) <= tol_rad and cand[1] > best[1]):
            best = cand
    if best is None:
        raise ValueError("no gait of the wave family fits: " + "; ".join(sorted(reasons)))
    return SerpenoidParams(amplitude_rad=best[0], omega_rad_s=-best[1], phase_lag_rad=best[2])
