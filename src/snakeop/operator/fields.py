"""Proprioceptive body-coordinate fields x(s, τ) from raw sensor streams.

The operator never sees raw sensor streams. Each control tick, `FieldBuilder.update`
turns one `Observation` into one column of channels over a body grid s ∈ [0, 1]
(head = 0, tail = 1) and appends it to a causal ring buffer of the last ``window``
ticks (0.25 s at 80 Hz by default). Pipeline per tick (paper, Sec. "Methodology"):

1. calibrate: subtract the encoder offset, the no-load current (as a dead band), the
   pressure-strip offsets and the accelerometers' static (gravity) reading, all
   measured by `Calibration.fit` in a straight fixture;
2. normalise: current ÷ the continuous-torque current, acceleration ÷ g,
   pressure ÷ the maximum safe skin load; curvature and curvature rate are made
   dimensionless by the joint limit and the speed limit;
3. filter: a causal second-order Butterworth low-pass on the accelerometers;
4. interpolate the node values (joints at ``spec.joint_s``, links and strips at
   ``spec.link_s``) to the grid with mask-weighted linear interpolation, so missing
   nodes (NaN/inf or garbage samples beyond `GARBAGE_LIMIT`, dead modules, missing
   strips) never leak values and every value channel carries a validity-mask channel
   in [0, 1]; a masked grid point has value 0.

Nothing here ever looks at a future sample: the field at tick t is a function of the
observations up to t only.
"""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from snakeop.core.config import known_kwargs
from snakeop.core.contract import Observation
from snakeop.core.errors import SpecError
from snakeop.core.spec import SnakeSpec
from snakeop.operator.kernels import field_column

__all__ = [
    "GRAVITY_M_S2",
    "WINDOW_S",
    "GARBAGE_LIMIT",
    "VALUE_CHANNELS",
    "CHANNELS",
    "N_CHANNELS",
    "PRESSURE_CHANNELS",
    "INERTIAL_CHANNELS",
    "MIRROR_ODD_CHANNELS",
    "mirror_window",
    "Calibration",
    "Biquad",
    "butterworth_lowpass",
    "interpolation_matrix",
    "body_grid",
    "normalisation_constants",
    "FieldBuilder",
]

GRAVITY_M_S2 = 9.80665  # (m/s^2) standard gravity, the unit of the acceleration channel
WINDOW_S = 0.25  # (s) default history of the field window: 20 ticks at 80 Hz
# A normalised sample beyond this magnitude (e.g. 600 A of motor current, 1000 g) is
# sensor garbage, not a measurement: it is treated as missing like NaN/inf, so it can
# neither overflow float32 nor ring through the accelerometer filter's state.
GARBAGE_LIMIT = 1e3  # (-) in normalised field units

#: Value channels, in order; each has a mask channel ``<name>_mask`` after all values.
VALUE_CHANNELS: tuple[str, ...] = (
    "curvature",           # κ · l / q_lim  = q / q_lim (dimensionless)
    "curvature_rate",      # κ̇ · l / qd_lim = qd / speed_limit (dimensionless)
    "current",             # dead-banded current ÷ continuous-torque current
    "accel",               # |low-passed accel − static reading| ÷ g
    "pressure",            # (left + right − offsets) ÷ max safe skin load
    "pressure_imbalance",  # (left − right) ÷ max safe skin load (0, masked, if one side only)
)
CHANNELS: tuple[str, ...] = VALUE_CHANNELS + tuple(f"{c}_mask" for c in VALUE_CHANNELS)
N_CHANNELS = len(CHANNELS)
_NV = len(VALUE_CHANNELS)
#: Channel indices (value and mask) dropped together by pressure / inertial sensor dropout.
PRESSURE_CHANNELS: tuple[int, ...] = (4, 5, 4 + _NV, 5 + _NV)
INERTIAL_CHANNELS: tuple[int, ...] = (3, 3 + _NV)
#: Value channels that change sign when the scene is mirrored left to right: joint angle,
#: joint rate, motor current (torque) and the left-right pressure imbalance. The dynamic
#: acceleration magnitude, the total strip load and every mask are unchanged.
MIRROR_ODD_CHANNELS: tuple[int, ...] = (0, 1, 2, 5)


def mirror_window(x: np.ndarray) -> np.ndarray:
    """The field of the mirror image of the same state: a copy with `MIRROR_ODD_CHANNELS` negated.

    The robot is left-right symmetric, so a scene mirrored about the body's vertical plane
    (every joint angle, rate and torque negated, the left and right strips swapped) is
    another physically valid scene, and its field is this one's with the odd channels
    negated. That is exact for a symmetric calibration (no encoder offset, equal strip
    preloads left and right, no lateral static acceleration); a real calibration's
    asymmetries are what the mirror image does not carry. The corrections ΔA, Δφ, Δk of
    the mirror state are the same; its bend b(s) is negated.

    Args:
        x: one field window (C, S, T) or a batch (..., C, S, T), channels as `CHANNELS`.
    """
    x = np.asarray(x)
    if x.ndim < 3 or x.shape[-3] != N_CHANNELS:
        raise ValueError(f"mirror_window needs (..., {N_CHANNELS}, S, T) fields, got shape {x.shape}")
    out = x.copy()
    out[..., MIRROR_ODD_CHANNELS, :, :] *= -1
    return out


def body_grid(n_s: int) -> np.ndarray:
    """The body grid: ``n_s`` equispaced points s_j = j / (n_s − 1), head (0) to tail (1)."""
    if not isinstance(n_s, int) or isinstance(n_s, bool) or n_s < 4:
        raise ValueError(f"n_s={n_s!r} must be an integer >= 4")
    return np.linspace(0.0, 1.0, n_s)


def interpolation_matrix(nodes_s: Sequence[float], grid_s: Sequence[float]) -> np.ndarray:
    """Linear-interpolation weights from nodes to grid points (constant beyond the end nodes).

    Args:
        nodes_s: increasing node coordinates (n,).
        grid_s: grid coordinates (S,).

    Returns:
        W (S, n) with rows summing to 1, so that ``W @ v`` interpolates node values v.
    """
    xs = np.asarray(nodes_s, dtype=float)
    gs = np.asarray(grid_s, dtype=float)
    if xs.ndim != 1 or xs.size < 1 or np.any(np.diff(xs) <= 0):
        raise ValueError("nodes_s must be a non-empty strictly increasing 1-D sequence")
    w = np.zeros((gs.size, xs.size))
    for j, g in enumerate(gs):
        if g <= xs[0]:
            w[j, 0] = 1.0
        elif g >= xs[-1]:
            w[j, -1] = 1.0
        else:
            k = int(np.searchsorted(xs, g, side="right")) - 1
            a = (g - xs[k]) / (xs[k + 1] - xs[k])
            w[j, k] = 1.0 - a
            w[j, k + 1] = a
    return w


def normalisation_constants(spec: SnakeSpec) -> dict[str, float]:
    """The scales that turn calibrated sensor units into field values (units in the keys)."""
    a = spec.actuator
    return {
        "curvature_scale_m": spec.link_length_m / spec.joint_limit_rad,  # κ [1/m] → dimensionless
        "curvature_rate_scale_m_s": spec.link_length_m / a.speed_limit_rad_s,
        "current_scale_a": a.continuous_torque_nm / a.torque_per_amp_nm,
        "accel_scale_m_s2": GRAVITY_M_S2,
        "pressure_scale_n": spec.sensors.max_safe_skin_load_n,
    }


# ---------------------------------------------------------------------------------
# Calibration
# ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Calibration:
    """Sensor-channel calibration from a low-amplitude routine in a straight fixture.

    It only normalises sensor channels (it never describes the test environment).

    Attributes:
        no_load_current_a: (n_joints,) A, mean |i| at low load, removed as a dead band.
        encoder_offset_rad: (n_joints,) rad, mean (q − q_commanded), subtracted from q.
        pressure_offset_n: (n_strips,) N, mean strip reading while not touching (preload).
        accel_static_m_s2: (n_links, 3) m/s², mean accelerometer reading (gravity + bias),
            subtracted before taking the dynamic acceleration magnitude.
        spec_hash: `SnakeSpec.hash()` of the robot it was measured on.
    """

    no_load_current_a: tuple[float, ...]
    encoder_offset_rad: tuple[float, ...]
    pressure_offset_n: tuple[float, ...]
    accel_static_m_s2: tuple[tuple[float, float, float], ...]
    spec_hash: str = ""

    def __post_init__(self) -> None:
        for name in ("no_load_current_a", "encoder_offset_rad", "pressure_offset_n"):
            arr = np.asarray(getattr(self, name), dtype=float)
            if arr.ndim != 1 or not np.all(np.isfinite(arr)):
                raise ValueError(f"calibration.{name} must be a finite 1-D sequence")
            object.__setattr__(self, name, tuple(float(v) for v in arr))
        if min(self.no_load_current_a, default=0.0) < 0:
            raise ValueError("calibration.no_load_current_a must be >= 0")
        acc = np.asarray(self.accel_static_m_s2, dtype=float)
        if acc.ndim != 2 or acc.shape[1] != 3 or not np.all(np.isfinite(acc)):
            raise ValueError("calibration.accel_static_m_s2 must be a finite (n_links, 3) array")
        object.__setattr__(self, "accel_static_m_s2", tuple(tuple(float(v) for v in r) for r in acc))

    def check(self, spec: SnakeSpec) -> None:
        """Raise ValueError if the shapes do not fit ``spec``."""
        want = {
            "no_load_current_a": spec.n_joints,
            "encoder_offset_rad": spec.n_joints,
            "pressure_offset_n": len(spec.strip_names),
            "accel_static_m_s2": spec.n_links,
        }
        for name, n in want.items():
            if len(getattr(self, name)) != n:
                raise ValueError(f"calibration.{name} has {len(getattr(self, name))} entries, the spec needs {n}")

    @classmethod
    def default(cls, spec: SnakeSpec) -> "Calibration":
        """Nominal calibration from the spec (no-load current, strip preload, level links)."""
        return cls(
            no_load_current_a=(spec.actuator.no_load_current_a,) * spec.n_joints,
            encoder_offset_rad=(0.0,) * spec.n_joints,
            pressure_offset_n=(spec.sensors.pressure_offset_n,) * len(spec.strip_names),
            accel_static_m_s2=((0.0, 0.0, GRAVITY_M_S2),) * spec.n_links,
            spec_hash=spec.hash(),
        )

    @classmethod
    def fit(
        cls,
        spec: SnakeSpec,
        observations: Sequence[Observation],
        *,
        commanded_q: np.ndarray | None = None,
        contact_margin_n: float = 1.0,
    ) -> "Calibration":
        """Fit the calibration from a low-amplitude routine in a straight fixture.

        Non-finite samples and samples of dead modules are ignored. A channel without
        any finite sample keeps its nominal (`default`) value.

        Args:
            spec: the robot.
            observations: the routine's observations (at least one).
            commanded_q: (n_ticks, n_joints) rad commanded angles, aligned with
                ``observations``; without it the encoder offset is 0.
            contact_margin_n: N; strip samples more than this above the strip's median
                are treated as touches and left out of the offset.

        Returns:
            The fitted calibration.
        """
        if len(observations) < 1:
            raise ValueError("observations must contain at least one Observation")
        if not (contact_margin_n > 0):
            raise ValueError(f"contact_margin_n={contact_margin_n!r} must be > 0")
        for o in observations:
            _check_obs_shapes(spec, o)
        nom = cls.default(spec)
        q = np.stack([np.asarray(o.q, float) for o in observations])
        cur = np.stack([np.asarray(o.current, float) for o in observations])
        prs = np.stack([np.asarray(o.pressure, float) for o in observations])
        acc = np.stack([np.asarray(o.accel, float) for o in observations])
        ok = np.stack([np.asarray(o.module_ok, bool) for o in observations])
        joint_ok = ok[:, 1:]
        strip_ok = ok[:, np.asarray(spec.strip_links, dtype=int)]

        def masked_mean(x: np.ndarray, valid: np.ndarray, fallback: np.ndarray) -> np.ndarray:
            valid = valid & np.isfinite(x)
            n = valid.sum(axis=0)
            s = np.where(valid, x, 0.0).sum(axis=0)
            return np.where(n > 0, s / np.maximum(n, 1), fallback)

        i0 = masked_mean(np.abs(cur), joint_ok, np.asarray(nom.no_load_current_a))
        if commanded_q is not None:
            qc = np.asarray(commanded_q, float)
            if qc.shape != q.shape:
                raise ValueError(f"commanded_q has shape {qc.shape}, expected {q.shape}")
            drift = masked_mean(q - qc, joint_ok, np.zeros(spec.n_joints))
        else:
            drift = np.zeros(spec.n_joints)
        pv = np.where(strip_ok & np.isfinite(prs), prs, np.nan)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a strip without any valid sample
            med = np.nanmedian(pv, axis=0)
        untouched = np.isfinite(pv) & (pv <= med + contact_margin_n)
        p0 = masked_mean(prs, untouched, np.asarray(nom.pressure_offset_n))
        a0 = masked_mean(acc, ok[:, :, None] & np.ones_like(acc, bool), np.asarray(nom.accel_static_m_s2))
        return cls(
            no_load_current_a=tuple(i0),
            encoder_offset_rad=tuple(drift),
            pressure_offset_n=tuple(p0),
            accel_static_m_s2=tuple(map(tuple, a0)),
            spec_hash=spec.hash(),
        )

    def to_dict(self) -> dict:
        return {
            "no_load_current_a": list(self.no_load_current_a),
            "encoder_offset_rad": list(self.encoder_offset_rad),
            "pressure_offset_n": list(self.pressure_offset_n),
            "accel_static_m_s2": [list(r) for r in self.accel_static_m_s2],
            "spec_hash": self.spec_hash,
        }

    @classmethod
    def from_dict(cls, data: dict) -> "Calibration":
        kw = known_kwargs(cls, data)
        missing = sorted({"no_load_current_a", "encoder_offset_rad", "pressure_offset_n", "accel_static_m_s2"} - set(kw))
        if missing:
            raise SpecError(f"calibration is missing key(s): {', '.join(missing)}")
        return cls(**kw)

    def save(self, path: str | Path) -> Path:
        """Write the calibration as JSON."""
        path = Path(path)
        path.write_text(json.dumps(self.to_dict(), indent=2))
        return path

    @classmethod
    def load(cls, path: str | Path) -> "Calibration":
        """Read a calibration written by `save`."""
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"cannot read calibration file {path}: {exc}") from exc
        return cls.from_dict(data)


def _check_obs_shapes(spec: SnakeSpec, obs: Observation) -> None:
    want = {
        "q": (spec.n_joints,),
        "qd": (spec.n_joints,),
        "current": (spec.n_joints,),
        "accel": (spec.n_links, 3),
        "pressure": (len(spec.strip_names),),
        "module_ok": (spec.n_links,),
    }
    for name, shape in want.items():
        got = np.shape(getattr(obs, name))
        if got != shape:
            raise ValueError(f"observation.{name} has shape {got}, expected {shape}")


# ---------------------------------------------------------------------------------
# Filter
# ---------------------------------------------------------------------------------
def butterworth_lowpass(cutoff_hz: float, sample_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Second-order Butterworth low-pass by the bilinear transform with pre-warping.

    Returns:
        (b, a): numerator (3,) and denominator (3,) with a[0] = 1, unit DC gain.
    """
    if not (0 < cutoff_hz < 0.5 * sample_hz):
        raise ValueError(f"cutoff_hz={cutoff_hz!r} must lie in (0, {0.5 * sample_hz}) (below Nyquist)")
    k = math.tan(math.pi * cutoff_hz / sample_hz)
    q = 1.0 / math.sqrt(2.0)
    norm = 1.0 / (1.0 + k / q + k * k)
    b0 = k * k * norm
    b = np.array([b0, 2.0 * b0, b0])
    a = np.array([1.0, 2.0 * (k * k - 1.0) * norm, (1.0 - k / q + k * k) * norm])
    return b, a


class Biquad:
    """Causal biquad (direct form II transposed) over an array of independent channels.

    A channel starts at steady state on its first finite sample (no start-up
    transient); a non-finite sample leaves that channel's state untouched and returns
    its last output, flagged invalid.
    """

    def __init__(self, b: np.ndarray, a: np.ndarray, shape: tuple[int, ...]) -> None:
        self.b = np.asarray(b, float)
        self.a = np.asarray(a, float)
        self.z1 = np.zeros(shape)
        self.z2 = np.zeros(shape)
        self.y = np.zeros(shape)
        self.started = np.zeros(shape, bool)
        self._tmp = np.zeros(shape)

    def reset(self) -> None:
        self.z1[...] = 0.0
        self.z2[...] = 0.0
        self.y[...] = 0.0
        self.started[...] = False

    def step(self, x: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """Filter one sample per channel; returns the (shared, preallocated) output."""
        b0, b1, b2 = self.b
        _, a1, a2 = self.a
        xs = np.where(valid, x, 0.0)
        init = valid & ~self.started
        if init.any():
            self.z2[init] = (b2 - a2) * xs[init]
            self.z1[init] = (b1 - a1 + b2 - a2) * xs[init]
            self.started |= init
        y = np.multiply(b0, xs, out=self._tmp)
        y += self.z1
        z1n = b1 * xs - a1 * y + self.z2
        z2n = b2 * xs - a2 * y
        np.copyto(self.z1, z1n, where=valid)
        np.copyto(self.z2, z2n, where=valid)
        np.copyto(self.y, y, where=valid)
        return self.y


# ---------------------------------------------------------------------------------
# Field builder
# ---------------------------------------------------------------------------------
class FieldBuilder:
    """Streams Observations into the causal field window x(s, τ), (C, S, T) float32.

    Args:
        spec: the robot.
        calibration: sensor calibration (`Calibration.default(spec)` if None).
        n_s: number of body-grid points S (>= 4).
        window: number of ticks T kept (default: `WINDOW_S` at the spec's control rate,
            20 ticks at 80 Hz).
        accel_cutoff_hz: Butterworth cutoff of the accelerometer low-pass (Hz).

    Joint i sits at ``spec.joint_s[i]`` and is hosted by module (link) i + 1, whose
    front joint it is; link k's accelerometer and strips sit at ``spec.link_s[k]``.
    """

    def __init__(
        self,
        spec: SnakeSpec,
        calibration: Calibration | None = None,
        *,
        n_s: int = 32,
        window: int | None = None,
        accel_cutoff_hz: float = 15.0,
    ) -> None:
        if window is None:
            window = max(1, int(round(WINDOW_S * spec.control_hz)))
        if not isinstance(window, int) or isinstance(window, bool) or not 1 <= window <= 10_000:
            raise ValueError(f"window={window!r} must be an integer in [1, 10000]")
        self.spec = spec
        self.calibration = calibration if calibration is not None else Calibration.default(spec)
        self.calibration.check(spec)
        self.grid_s = body_grid(n_s)
        self.n_s = n_s
        self.window = window
        self.norm = normalisation_constants(spec)
        cal = self.calibration
        self._i0 = np.asarray(cal.no_load_current_a, float)
        self._q0 = np.asarray(cal.encoder_offset_rad, float)
        self._p0 = np.asarray(cal.pressure_offset_n, float)
        self._a0 = np.ascontiguousarray(cal.accel_static_m_s2, float)
        self._b, self._a = butterworth_lowpass(accel_cutoff_hz, spec.control_hz)
        self._lp = Biquad(self._b, self._a, (spec.n_links, 3))

        sides = spec.sensors.pressure_strip_sides
        inst = np.asarray(spec.instrumented_links)
        self._n_sides = len(sides)
        self._left = sides.index("left") if "left" in sides else -1
        self._right = sides.index("right") if "right" in sides else -1
        self._strip_link = inst.astype(np.int64)
        self._w_joint = interpolation_matrix(spec.joint_s, self.grid_s)
        self._w_link = interpolation_matrix(spec.link_s, self.grid_s)
        self._w_strip = interpolation_matrix(np.asarray(spec.link_s)[inst], self.grid_s)

        # Ring buffer of length 2T: every column is written twice (at p and p + T), so the
        # last T columns are always one contiguous slice and `update` never copies the window.
        # cached facts and preallocated node buffers for the per-tick path
        self._shape_links = (spec.n_links,)
        self._shape_joints = (spec.n_joints,)
        self._shape_accel = (spec.n_links, 3)
        self._shape_strips = (len(spec.strip_names),)
        # field_column's scales: 1/q_lim, 1/qd_lim, 1/I_cont, 1/g, 1/P_max, then P_max and g
        self._scales = np.array([1.0 / spec.joint_limit_rad, 1.0 / spec.actuator.speed_limit_rad_s,
                                 1.0 / self.norm["current_scale_a"], 1.0 / self.norm["accel_scale_m_s2"],
                                 1.0 / self.norm["pressure_scale_n"],
                                 self.norm["pressure_scale_n"], GRAVITY_M_S2])
        self._jv = np.zeros((spec.n_joints, 3))
        self._jm = np.zeros((spec.n_joints, 3), bool)
        self._lv = np.zeros((spec.n_links, 1))
        self._lm = np.zeros((spec.n_links, 1), bool)
        self._sv = np.zeros((len(inst), 2))
        self._sm = np.zeros((len(inst), 2), bool)
        self._buf = np.zeros((N_CHANNELS, n_s, 2 * window), np.float32)
        self._pos = 0
        self._col = np.zeros((N_CHANNELS, n_s), np.float64)
        self.n_updates = 0

    @property
    def shape(self) -> tuple[int, int, int]:
        """(C, S, T) of the window."""
        return (N_CHANNELS, self.n_s, self.window)

    def reset(self) -> None:
        """Forget the history (all samples missing) and the filter state."""
        self._buf[...] = 0.0
        self._pos = 0
        self._lp.reset()
        self.n_updates = 0

    @property
    def latest(self) -> np.ndarray:
        """The newest column (C, S) float32 (a view, valid until the next update)."""
        return self._buf[:, :, self._pos + self.window - 1] if self.n_updates else self._buf[:, :, self.window - 1]

    def window_view(self) -> np.ndarray:
        """The current window (C, S, T) float32, oldest first (a view, valid until the next update)."""
        p = self._pos
        return self._buf[:, :, p:p + self.window]

    def update(self, obs: Observation) -> np.ndarray:
        """Append one observation and return the window.

        Args:
            obs: one tick's raw sensor streams (shapes as in `Observation`).

        Returns:
            (C, S, T) float32 window, oldest sample first, newest at index T − 1; a view
            into a preallocated buffer that the next `update` overwrites (copy to keep it).
        """
        ok = np.asarray(obs.module_ok, bool)
        q = np.asarray(obs.q, float)
        qd = np.asarray(obs.qd, float)
        cur = np.asarray(obs.current, float)
        acc = np.asarray(obs.accel, float)
        prs = np.asarray(obs.pressure, float)
        if ok.shape != self._shape_links:
            raise ValueError(f"observation.module_ok has shape {ok.shape}, expected {self._shape_links}")
        if q.shape != self._shape_joints or qd.shape != q.shape or cur.shape != q.shape:
            raise ValueError(f"observation q/qd/current must have shape {self._shape_joints}")
        if acc.shape != self._shape_accel:
            raise ValueError(f"observation.accel has shape {acc.shape}, expected {self._shape_accel}")
        if prs.shape != self._shape_strips:
            raise ValueError(f"observation.pressure has shape {prs.shape}, expected {self._shape_strips}")
        lp = self._lp
        field_column(q, qd, cur, acc, prs, ok, self._q0, self._i0, self._p0, self._a0, self._scales, lp.b, lp.a,
                     lp.z1, lp.z2, lp.y, lp.started, self._strip_link, self._n_sides, self._left, self._right,
                     self._w_joint, self._w_link, self._w_strip, GARBAGE_LIMIT, _NV, self._jv, self._jm, self._lv,
                     self._lm, self._sv, self._sm, self._col)
        pos = self._pos
        self._buf[:, :, pos] = self._col
        self._buf[:, :, pos + self.window] = self._col
        self._pos = (pos + 1) % self.window
        self.n_updates += 1
        return self._buf[:, :, self._pos:self._pos + self.window]
