"""What the head senses as it approaches and enters a bend: pressure imbalance and current DC.

Pure analysis of `snakeop.control.loop.run_traversal` logs (recorded with
``log_sensors=True``): no simulation here. Per tick it gives

* the **head pressure imbalance** (N): mean load on the left strips minus mean load on
  the right strips of the first ``n_head_links`` instrumented links (``obs_pressure``,
  what the controller saw: calibration offset, noise and saturation included; the
  default is the steering baseline's `SteeringGains.n_head_links`);
* the **current DC** (A): the mean over the first ``n_joints`` joints of the joint
  currents (``obs_current``) averaged over the trailing gait period (`current_dc_a`);
* the **distance to the bend** (m): the head's centreline progress ``head_s`` minus the
  progress at which the passage's first arc begins (`first_bend`), negative before it.

Sign convention ("turn left is positive" for both signals). Raw signals carry the rig's
signs; each is multiplied by its *cue sign*, the sign with which it indicates a left turn:

* pressure: a head entering a left bend runs into the outer, right-hand wall and loads
  its right strips, so L − R < 0 cues a left turn: ``PRESSURE_CUE_SIGN = -1``;
* current: in the rig's joint convention a positive angle turns the body right; a left
  bend bends the head joints to q < 0 while a gait without offset commands q* ≈ 0, so the
  servo's torque k (q* − q) and with it the current are > 0: ``CURRENT_CUE_SIGN = +1``.

The *turn-signed* cue of a traversal is ``turn × cue sign × raw`` (turn = +1 for a left
arc, −1 for a right one), so that the two mirrored elbows pool: in either, a positive
value is a signal pointing into the bend, and for a left elbow it is "turn left"
literally. Both cue signs are physics claims, not definitions: the simulator test
(tests/test_bend_sensing.py) checks the pressure one against the noise-free touch
sensors and the MuJoCo contact points, and the current one against the logged servo
error q* − q.

Missing data: a NaN sample makes that tick's value NaN (a NaN current makes NaN the
period mean of every window holding it); NaN ticks are left out of the bins, and a bin
without a finite value has NaN mean and quartiles and ``n = 0``. An empty log, a log
without the sensor streams, or arrays of mismatched length are a `SpecError`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Mapping, Sequence

import numpy as np

from snakeop.control.nominal import shipped_nominal
from snakeop.control.steering import SteeringGains
from snakeop.core.errors import SpecError, check_int, check_positive
from snakeop.core.spec import SnakeSpec
from snakeop.dynamics.passage import Arc, PassageParams
from snakeop.dynamics.scene import Scene

__all__ = ["PRESSURE_CUE_SIGN", "CURRENT_CUE_SIGN", "DEFAULT_N_HEAD_LINKS", "DEFAULT_N_JOINTS",
           "DEFAULT_EDGES_M", "Bend", "first_bend", "head_pressure_imbalance_n", "period_ticks",
           "current_dc_a", "turn_signed_cues", "BinnedSignal", "bin_by_distance", "Onset",
           "onset_distance", "pool_cues"]

PRESSURE_CUE_SIGN = -1
CURRENT_CUE_SIGN = 1
DEFAULT_N_HEAD_LINKS = SteeringGains().n_head_links
#: joints 0–2 join the first four links: the part of the body the head's bend acts on first
DEFAULT_N_JOINTS = 3
#: 2 cm bins from 0.30 m before the arc to 0.40 m into it
DEFAULT_EDGES_M = np.round(np.linspace(-0.30, 0.40, 36), 12)


@dataclass(frozen=True)
class Bend:
    """Where a passage's first arc begins, in the head's progress coordinate.

    Attributes:
        start_m: head progress ``head_s`` (m) at which the arc's centreline begins.
        turn: +1 for a left arc, −1 for a right one (`Arc.angle_rad`'s sign).
        angle_rad: the arc's signed turn (rad).
        radius_m: its centreline radius (m).
    """

    start_m: float
    turn: int
    angle_rad: float
    radius_m: float


def first_bend(passage: PassageParams | Scene) -> Bend:
    """The first arc of a passage (or of a built scene's passage).

    The pieces of a `PassageParams` start at the head's start (``head_s = 0``, the
    entry straight holding the body lies behind it), so the arc begins at the summed
    length of the pieces before it: 0 for the paper's elbow fixture.

    Raises:
        SpecError: the passage has no arc.
    """
    p = passage.passage if isinstance(passage, Scene) else passage
    if not isinstance(p, PassageParams):
        raise SpecError(f"first_bend needs a PassageParams or a built Scene, got {type(passage).__name__}")
    s = 0.0
    for piece in p.pieces:
        if isinstance(piece, Arc):
            return Bend(start_m=s, turn=1 if piece.angle_rad > 0 else -1, angle_rad=piece.angle_rad,
                        radius_m=piece.radius_m)
        s += piece.length_m
    raise SpecError(f"passage {p.name!r} has no arc: there is no bend to measure the distance to")


def _column(log: Mapping[str, np.ndarray], key: str, ndim: int) -> np.ndarray:
    if key not in log:
        hint = " (record the traversal with LoopConfig(log_sensors=True))" if key.startswith("obs_") else ""
        raise SpecError(f"the traversal log has no {key!r}{hint}")
    a = np.asarray(log[key], dtype=float)
    if a.ndim != ndim or a.shape[0] == 0:
        raise SpecError(f"log[{key!r}] must be a non-empty array with {ndim} dimension(s), got shape {a.shape}")
    return a


def head_pressure_imbalance_n(pressure: np.ndarray, spec: SnakeSpec, *,
                              n_head_links: int = DEFAULT_N_HEAD_LINKS) -> np.ndarray:
    """Per tick: mean(left strips) − mean(right strips) of the first instrumented links (N).

    Args:
        pressure: (T, n_strips) strip loads (N) in `SnakeSpec.strip_names` order.
        spec: the robot (strip layout).
        n_head_links: instrumented links counted from the head, ≥ 1; more than the
            robot has counts them all (as the steering rule does).

    Raises:
        SpecError: the spec lacks left or right strips, or ``pressure`` has the wrong width.
    """
    check_int("n_head_links", n_head_links, 1, 10_000)
    sides = tuple(spec.sensors.pressure_strip_sides)
    if "left" not in sides or "right" not in sides:
        raise SpecError(f"the pressure imbalance needs left and right strips, the spec has {sides}")
    p = np.asarray(pressure, dtype=float)
    if p.ndim != 2 or p.shape[1] != len(spec.strip_names):
        raise SpecError(f"pressure must be (T, {len(spec.strip_names)}) for this spec, got shape {p.shape}")
    k = min(n_head_links, len(spec.instrumented_links))
    ns = len(sides)
    left = [j * ns + sides.index("left") for j in range(k)]
    right = [j * ns + sides.index("right") for j in range(k)]
    return p[:, left].mean(axis=1) - p[:, right].mean(axis=1)


def period_ticks(period_s: float, control_period_s: float) -> int:
    """The gait period in control ticks, rounded to a whole tick (≥ 1)."""
    check_positive("period_s", period_s)
    check_positive("control_period_s", control_period_s)
    return max(1, int(round(period_s / control_period_s)))


def current_dc_a(current: np.ndarray, window_ticks: int, *, n_joints: int = DEFAULT_N_JOINTS) -> np.ndarray:
    """Per tick: the trailing one-gait-period mean of the first joints' currents (A).

    Why this measure: along a straight the serpenoid's joint torques (and currents, which
    follow the torque through the motor constant) oscillate at the gait frequency about
    zero; a bend the body is held in needs a steady torque on top. A boxcar of exactly
    one period has a zero at every harmonic of the gait frequency, so it removes the
    wave's periodic part and keeps the steady part: a constant bend shows as a constant
    offset. The motor's no-load current (odd in the joint speed) averages out with the
    wave. Trailing (causal): tick n averages ticks n − w + 1 … n, what the robot could
    know at n; the estimate lags the head by half a period. The first w − 1 ticks are
    NaN (no full period yet). With the period rounded to whole ticks the residual of a
    unit oscillation is at most ~0.5/w (0.6 % at the shipped gait's 82 ticks).

    Args:
        current: (T, n_joints_total) joint currents (A).
        window_ticks: the gait period in ticks (`period_ticks`), ≥ 1.
        n_joints: how many joints from the head are averaged, ≥ 1 (at most all of them).
    """
    check_int("window_ticks", window_ticks, 1, 10_000_000)
    i = np.asarray(current, dtype=float)
    if i.ndim != 2 or i.shape[0] == 0:
        raise SpecError(f"current must be a non-empty (T, n_joints) array, got shape {i.shape}")
    check_int("n_joints", n_joints, 1, i.shape[1])
    x = i[:, :n_joints].mean(axis=1)
    out = np.full(x.shape, np.nan)
    w = window_ticks
    if x.size >= w:
        # cumulative sums would smear one NaN over every later window; a strided view keeps it local
        out[w - 1:] = np.lib.stride_tricks.sliding_window_view(x, w).mean(axis=1)
    return out


def turn_signed_cues(log: Mapping[str, np.ndarray], spec: SnakeSpec, bend: Bend, *,
                     n_head_links: int = DEFAULT_N_HEAD_LINKS, n_joints: int = DEFAULT_N_JOINTS,
                     period_s: float | None = None) -> dict[str, np.ndarray]:
    """Distance to the bend and both turn-signed cues, per tick of one traversal log.

    Args:
        log: a `run_traversal` log with ``head_s``, ``obs_pressure`` and ``obs_current``.
        spec: the robot the log was recorded on.
        bend: the passage's bend (`first_bend`).
        n_head_links, n_joints: see `head_pressure_imbalance_n` and `current_dc_a`.
        period_s: the gait period (s) of the current window; None: the shipped nominal's.

    Returns:
        ``distance_m`` (head_s − bend.start_m), ``pressure_imbalance_n`` and
        ``current_dc_a`` (raw, the rig's signs), ``pressure_cue_n`` and ``current_cue_a``
        (turn-signed: see the module), each (T,).

    Raises:
        SpecError: an empty log, a missing sensor stream, mismatched lengths.
    """
    head_s = _column(log, "head_s", 1)
    pressure = _column(log, "obs_pressure", 2)
    current = _column(log, "obs_current", 2)
    if not (len(pressure) == len(current) == len(head_s)):
        raise SpecError(f"log arrays differ in length: head_s {len(head_s)}, obs_pressure {len(pressure)}, "
                        f"obs_current {len(current)}")
    if bend.turn not in (1, -1):
        raise SpecError(f"bend.turn={bend.turn!r} must be +1 (left) or -1 (right)")
    period = shipped_nominal().period_s if period_s is None else period_s
    imb = head_pressure_imbalance_n(pressure, spec, n_head_links=n_head_links)
    dc = current_dc_a(current, period_ticks(period, spec.control_period_s), n_joints=n_joints)
    return {
        "distance_m": head_s - bend.start_m,
        "pressure_imbalance_n": imb,
        "current_dc_a": dc,
        "pressure_cue_n": bend.turn * PRESSURE_CUE_SIGN * imb,
        "current_cue_a": bend.turn * CURRENT_CUE_SIGN * dc,
    }


def pool_cues(traversals: Iterable[tuple[Mapping[str, np.ndarray], Bend]], spec: SnakeSpec,
              **kw) -> dict[str, np.ndarray]:
    """`turn_signed_cues` of several (log, bend) pairs, concatenated tick by tick."""
    parts = [turn_signed_cues(log, spec, bend, **kw) for log, bend in traversals]
    if not parts:
        raise SpecError("pool_cues needs at least one (log, bend) pair")
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


@dataclass(frozen=True)
class BinnedSignal:
    """A signal binned by distance to the bend: per bin mean, quartiles and tick count.

    Bin i holds edges_m[i] ≤ d < edges_m[i + 1]; ticks outside the edges are dropped.
    """

    edges_m: np.ndarray
    mean: np.ndarray
    q25: np.ndarray
    q75: np.ndarray
    n: np.ndarray

    @property
    def centres_m(self) -> np.ndarray:
        return 0.5 * (self.edges_m[:-1] + self.edges_m[1:])

    @property
    def iqr(self) -> np.ndarray:
        return self.q75 - self.q25

    def to_dict(self) -> dict[str, list]:
        f = lambda a: [None if not math.isfinite(v) else float(v) for v in a]  # noqa: E731 - JSON has no NaN
        return {"centres_m": f(self.centres_m), "mean": f(self.mean), "q25": f(self.q25), "q75": f(self.q75),
                "n": [int(v) for v in self.n]}


def _check_edges(edges_m: Sequence[float]) -> np.ndarray:
    e = np.asarray(edges_m, dtype=float)
    if e.ndim != 1 or e.size < 2 or not np.all(np.isfinite(e)) or np.any(np.diff(e) <= 0):
        raise SpecError(f"edges_m must be at least two finite, increasing distances, got {edges_m!r}")
    return e


def bin_by_distance(distance_m: np.ndarray, values: np.ndarray,
                    edges_m: Sequence[float] = DEFAULT_EDGES_M) -> BinnedSignal:
    """Mean, 25th and 75th percentile (linear interpolation) of ``values`` per distance bin.

    Ticks whose distance or value is not finite are left out.

    Raises:
        SpecError: bad edges, or arrays of different length.
    """
    e = _check_edges(edges_m)
    d = np.asarray(distance_m, dtype=float)
    v = np.asarray(values, dtype=float)
    if d.shape != v.shape or d.ndim != 1:
        raise SpecError(f"distance_m and values must be 1-D of one length, got {d.shape} and {v.shape}")
    ok = np.isfinite(d) & np.isfinite(v)
    idx = np.searchsorted(e, d[ok], side="right") - 1
    vv = v[ok]
    nb = e.size - 1
    mean, q25, q75 = (np.full(nb, np.nan) for _ in range(3))
    n = np.zeros(nb, dtype=int)
    for b in range(nb):
        x = vv[idx == b]
        n[b] = x.size
        if x.size:
            mean[b] = x.mean()
            q25[b], q75[b] = np.percentile(x, [25.0, 75.0])
    return BinnedSignal(edges_m=e, mean=mean, q25=q25, q75=q75, n=n)


@dataclass(frozen=True)
class Onset:
    """Where a turn-signed cue first rises above its straight-section spread.

    Attributes:
        baseline_median: median of the cue over ticks with d < ``baseline_below_m``.
        baseline_iqr: their interquartile range.
        threshold: ``baseline_median + k_iqr * baseline_iqr``.
        distance_m: centre of the first bin at or past ``baseline_below_m`` whose mean
            exceeds ``threshold`` (NaN: none does; negative: before the arc begins).
        n_baseline: ticks in the baseline.
    """

    baseline_median: float
    baseline_iqr: float
    threshold: float
    distance_m: float
    n_baseline: int

    def to_dict(self) -> dict[str, float | int | None]:
        g = lambda v: float(v) if math.isfinite(v) else None  # noqa: E731
        return {"baseline_median": g(self.baseline_median), "baseline_iqr": g(self.baseline_iqr),
                "threshold": g(self.threshold), "distance_m": g(self.distance_m), "n_baseline": self.n_baseline}


def onset_distance(distance_m: np.ndarray, values: np.ndarray, binned: BinnedSignal, *,
                   baseline_below_m: float = -0.2, k_iqr: float = 2.0) -> Onset:
    """The first distance at which the binned cue exceeds its straight-section spread.

    The baseline is every finite tick with d < ``baseline_below_m`` (the approach
    straight, far enough from the arc for the head not to touch it); the test is one-sided
    because the cue is turn-signed (positive points into the bend).

    Raises:
        SpecError: no baseline tick, or a negative ``k_iqr``.
    """
    if not (isinstance(k_iqr, (int, float)) and k_iqr >= 0):
        raise SpecError(f"k_iqr={k_iqr!r} must be a non-negative number")
    d = np.asarray(distance_m, dtype=float)
    v = np.asarray(values, dtype=float)
    base = v[np.isfinite(d) & np.isfinite(v) & (d < baseline_below_m)]
    if base.size == 0:
        raise SpecError(f"no finite tick before d = {baseline_below_m} m: no straight-section baseline")
    q25, med, q75 = np.percentile(base, [25.0, 50.0, 75.0])
    thr = med + k_iqr * (q75 - q25)
    after = (binned.edges_m[:-1] >= baseline_below_m - 1e-12) & np.isfinite(binned.mean) & (binned.mean > thr)
    hit = np.flatnonzero(after)
    onset = float(binned.centres_m[hit[0]]) if hit.size else math.nan
    return Onset(baseline_median=float(med), baseline_iqr=float(q75 - q25), threshold=float(thr),
                 distance_m=onset, n_baseline=int(base.size))
