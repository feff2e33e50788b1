"""Traversal metrics: every metric of the paper's evaluation, defined once.

The reference input is a **traversal log** written by the closed loop at the control
rate (80 Hz), T samples, as ``dict[str, np.ndarray]``:

=================  ===========  ==========================================================
key                shape        meaning (SI units)
=================  ===========  ==========================================================
``t``              (T,)         time, s (strictly increasing; t[0] is the run's start)
``head_s``         (T,)         head progress along the passage centreline from its start, m
``head_lat``       (T,)         head lateral offset from the centreline (left +), m
``head_xy``        (T, 2)       head position in the world, m
``q``              (T, nj)      true joint angles, rad (joints indexed from the head)
``q_cmd``          (T, nj)      commanded joint angles, rad
``tau``            (T, nj)      joint torque, N m
``qd``             (T, nj)      joint velocity, rad/s
``current``        (T, nj)      true motor current, A
``elec_power``     (T,)         electrical input power Σ i²R(T) + Σ max(τ·qd, 0), W
``slip_speed``     (T, n_links) transverse floor slip speed of each link, m/s (ground truth)
``long_slip``      (T, n_links) signed longitudinal velocity of each link centre along its
                                own axis, positive towards the head, m/s (ground truth,
                                `snakeop.dynamics.rig.Rig.long_slip_velocity`)
``wall_force``     (T, n_links) normal wall-contact force per link, N
``floor_force``    (T, n_links) normal floor-contact force per link, N (logged, not used:
                                see the slip event)
``pressure``       (T, n_strips) true strip loads, N, ordered as ``SnakeSpec.strip_names``
``amp_corr``       (T, nj)      applied amplitude correction (zeros for the fixed gait)
``phase_corr``     (T, nj)      applied phase correction, rad
``stiff_corr``     (T, nj)      applied stiffness correction
``head_offset``    (T,)         the travelling bend's head offset b_0 the gait applied, rad
                                (0 for a controller that does not steer)
``sat_active``     (T, nj)      bool, smooth saturation active
``proj_active``    (T,)         bool, the OSQP projection changed the command
``current_limit``  (T,)         bool, supervisor current-limit trigger active
``step_time``      (T,)         wall time of the control step, s
``time_<name>``    (T,)         optional: wall time of one step component (e.g.
                                ``time_fields``, ``time_inference``, ``time_projection``), s
=================  ===========  ==========================================================

(optional: ``supervisor_active`` (T,) bool, the supervisor scaled amplitude or
stiffness at that tick; its mean is the row's ``supervisor_fraction``), and a ``meta``
dict of scalars: ``total_mass_kg``, ``g`` (m/s²), ``exit_s`` (m, the
centreline distance the head must travel), ``time_limit_s``, ``jam_window_s``,
``jam_eps_m``, ``fixture``, ``clearance``, ``friction``, ``disturbances`` (list of
dicts ``{"kind", "t" or "start_s", ...}``), ``abort`` (None or ``"current_limit"``),
``n_links``, ``link_length_m``; optionally ``strip_names`` (else the spec's).

Only ``t`` and ``head_s`` are required; a metric whose inputs are absent is NaN.

Definitions (t0 = t[0]; all times relative to it):

* **Exit time** t_exit: first time head_s reaches ``exit_s`` (linear interpolation
  between samples).
* **Verdict** (success, jam, abort, timeout): `snakeop.control.referee.judge`, the
  closed loop's own referee replayed on the log, so the loop's outcome and these
  metrics never disagree. Jam: the best centreline distance reached so far grows by
  less than ``jam_eps_m`` over ``jam_window_s`` (oscillating in place, or backing up,
  is no progress). Failure modes: ``jam``; ``current_limit_abort`` (and other aborts)
  if ``meta["abort"]`` is set; ``low_traction`` if the run reached its time limit
  still moving but short of the exit (a log ending within 1.5 control periods of the
  limit reached it); else ``timeout``: the log ended early with no event (the run was
  cut off by its harness).
* **Evaluation horizon** t_eval: t_exit (success), the jam time (jam), the log end
  (abort, timeout), t0 + time limit (low traction). Every integral and count below is
  over [t0, t_eval].
* **Distance** = head_s(t_eval) (= exit_s on success). **Completion time** =
  t_exit − t0 (NaN on failure). **Speed** = distance ÷ (t_eval − t0) (so a failure's
  speed is distance ÷ elapsed).
* **Normalised transport cost** = ∫ elec_power dt ÷ (m g · distance) (dimensionless);
  NaN when distance < ``min_distance_m``.
* **Slip event** (a loss of traction): a maximal run of consecutive samples in which
  one link slides backward, ``long_slip`` < −``back_slip_speed_m_s``, while its
  propulsive contact is loaded, ``wall_force`` > ``back_slip_load_n``, lasting at least
  ``back_slip_min_duration_s`` (a run of n samples lasts n·dt). Counted over all links;
  **slip events per metre** (``slip_events_per_m``) = count ÷ distance (NaN when
  distance < ``min_distance_m``). **Slip fraction** = share of link-samples in that
  state; ``slip_free`` = 1 − slip fraction.

  The propulsive contact is the wall: in a passage the body wave pushes on the walls
  and their normal reaction is what drives it forward; a link that slides backward
  while pushing on a wall is losing its purchase. The floor's per-link normal force is
  logged but not used: the rig's body is planar (the head carries the only vertical
  freedom, the joints are yaw hinges), so how the weight is shared between links is
  statically indeterminate and its per-link value is the contact solver's arbitrary
  split (at the 80 Hz samples the summed floor load ranges from 0 to 2–3 m g).
  Consequently a link in free space (no wall contact) never counts: in open space the
  measure reads zero, and backing up shows in the speed instead.

  Thresholds, from the rig (the fixed nominal gait on the straight passage, measured
  as stated in ``docs/design.md``): in a progressing run (κ 1.8, 2 cm/s) 99% of the
  loaded link-samples move forward or back by less than 1 mm/s, and the 0.7% that
  slide back faster than 2 mm/s do so for a tick or two; in a run that backs up
  (κ 1.2, −0.4 cm/s) loaded links creep backward at a median of 1.7 mm/s, 45% of them
  faster than 2 mm/s. Hence 2 mm/s (a tenth of the progressing speed); 0.5 N is a
  sixth of a link's weight and below the 10th percentile of wall loads in contact
  (0.7–2.2 N), so it separates a push from a graze; 0.125 s (10 control ticks, 1/16 of
  the 2 s gait period) keeps the instant a contact changes sides from counting. After
  the first 2 s, the backing-up run has 19 events in 10 s, the progressing one none.
* **Transverse slip events** (``transverse_slip_events``, ``_per_m``, ``_fraction``):
  the former count, kept for comparison: runs of ``slip_speed`` above
  ``slip_speed_threshold_m_s`` lasting ``slip_min_duration_s``. Lateral undulation slips
  transversely every half cycle by construction, so this is not a failure measure.
* **Current-limit triggers**: rising edges of ``current_limit`` (a run that starts
  active counts one); ``current_limit_any`` = 1.0 if there was any.
* **Wave coherence** ∈ [1/nj, 1]: with Z the analytic signal (Hilbert transform along
  time) of the per-joint de-meaned q, the fraction of its energy captured by the
  best single travelling wave: σ₁² ÷ Σσₖ² of the complex SVD of Z (T × nj). A pure
  travelling (or standing) wave of fixed body shape gives 1; independent joints give
  about 1/nj. The first and last ``edge_trim_frac`` of the window are dropped (Hilbert
  edge effects).
* **Contact balance** ∈ [0, 1]: with L(t), R(t) the summed left and right strip loads
  over the body, the mean over samples with L + R > ``contact_threshold_n`` of
  1 − |L − R| ÷ (L + R). **Pressure imbalance** = 1 − contact balance. NaN without
  contact.
* **Phase smoothness** ∈ [0, 1]: θᵢ(t) the unwrapped phase of joint i's analytic
  signal, ω̂ the median over joints of its mean rate, h the stride of
  ``phase_stride_frac`` of the measured gait period; smoothness =
  1 − clip(RMS_{i,t}(θᵢ(t+h) − 2θᵢ(t) + θᵢ(t−h)) ÷ (ω̂ h), 0, 1): 1 for a wave whose
  phase advances uniformly, 0 when the phase advance per stride fluctuates by as much
  as the advance itself. NaN without oscillation.
* **Disturbance recovery** ∈ [0, 1], for each physical disturbance (kinds in
  ``recovery_kinds``) at t_d: clip(v_after ÷ v_before, 0, 1), v_before/after the mean
  head_s speed over [t_d − Wr, t_d] and [t_d, t_d + Wr], Wr = ``recovery_window_s``;
  mean over disturbances; NaN if none (or v_before ≤ 0).
* **Recovery distance**: e(t) the centred moving average of head_lat over one gait
  period P (removes the gait's own head swing), e_ref the mean head_lat over
  [t_d − P, t_d]; recovery is the first t ≥ t_d from which |e − e_ref| ≤
  ``recovery_band_m`` for ``recovery_hold_s``; the distance is head_s(t_r) −
  head_s(t_d) (≥ 0). Mean over recovered disturbances; ``n_recovered`` counts them.
  (The log carries no heading, so the band is on the lateral offset.)
* **Pressure concentration** of a body region (head / middle / tail thirds of s,
  strips assigned by their link's centre): the mean over time of the largest strip
  load in the region ÷ ``max_safe_skin_load_n`` (1 = at the safe skin load).
* **Endpoint error**: |head_lat(t_exit)| (successful runs; NaN otherwise);
  ``endpoint_lat_m`` keeps the sign for the spread across repeats.
* **Latency**: ``step_time`` after ``warmup_steps``: mean, p50, p99, max (ms), deadline
  misses (steps longer than 1 / ``control_hz``) and their fraction.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Mapping

import numpy as np

from snakeop.analysis.gait_quality import (  # re-exported
    contact_balance, disturbance_recovery, endpoint_error, latency_stats, phase_smoothness, pressure_concentration, recovery_distances, strip_layout, wave_coherence,
    _disturbance_times,
)
from snakeop.control.referee import RefereeConfig, judge
from snakeop.core.config import known_kwargs
from snakeop.core.spec import SnakeSpec

__all__ = [
    "FAILURE_MODES",
    "GAIT_QUALITY_KEYS",
    "MetricConfig",
    "Outcome",
    "validate_log",
    "traversal_outcome",
    "transport_cost",
    "traction_loss_events",
    "transverse_slip_events",
    "current_limit_triggers",
    "wave_coherence",
    "contact_balance",
    "phase_smoothness",
    "disturbance_recovery",
    "recovery_distances",
    "pressure_concentration",
    "endpoint_error",
    "latency_stats",
    "summarise",
]

FAILURE_MODES = ("jam", "low_traction", "current_limit_abort", "timeout")
# The six normalised gait-quality indicators of the radar (Fig. 5a), each in [0, 1].
GAIT_QUALITY_KEYS = (
    "wave_coherence",
    "contact_balance",
    "phase_smoothness",
    "disturbance_recovery",
    "load_margin",
    "slip_free",
)
_ABORTS = {"current_limit": "current_limit_abort"}
# a log that ends within this many control periods of the time limit reached it
_LIMIT_SLACK_STEPS = 1.5
_REQUIRED_META = ("total_mass_kg", "g", "exit_s", "time_limit_s", "jam_window_s", "jam_eps_m")


@dataclass(frozen=True)
class MetricConfig:
    """Thresholds of the metric definitions (see the module docstring).

    Attributes:
        back_slip_speed_m_s: backward longitudinal link speed above which a loaded link
            loses traction (m/s).
        back_slip_load_n: wall normal load above which a link's propulsive contact is
            loaded (N).
        back_slip_min_duration_s: minimum duration of a slip (traction-loss) event (s).
        slip_speed_threshold_m_s: transverse slip speed of the transverse count (m/s).
        slip_min_duration_s: minimum duration of a transverse slip run (s).
        min_distance_m: below this distance, per-metre metrics are NaN (m).
        contact_threshold_n: summed strip load that counts as contact (N).
        edge_trim_frac: share of the window dropped at each end for Hilbert phases.
        phase_stride_frac: stride of the phase second difference, in gait periods.
        recovery_window_s: window for the speed before/after a disturbance (s).
        recovery_band_m: lateral band of the recovery distance (m).
        recovery_hold_s: time the lateral offset must stay in the band (s).
        gait_period_s: gait period for the lateral moving average (s); None: the
            spec's default gait period.
        recovery_kinds: disturbance kinds that count for recovery metrics.
        warmup_steps: control steps excluded from latency statistics.
        control_hz: control rate whose period is the step deadline (Hz).
    """

    back_slip_speed_m_s: float = 0.002
    back_slip_load_n: float = 0.5
    back_slip_min_duration_s: float = 0.125
    slip_speed_threshold_m_s: float = 0.03
    slip_min_duration_s: float = 0.1
    min_distance_m: float = 0.05
    contact_threshold_n: float = 0.5
    edge_trim_frac: float = 0.1
    phase_stride_frac: float = 0.125
    recovery_window_s: float = 2.0
    recovery_band_m: float = 0.01
    recovery_hold_s: float = 0.5
    gait_period_s: float | None = None
    recovery_kinds: tuple[str, ...] = ("yaw_impulse", "load_push")
    warmup_steps: int = 10
    control_hz: float = 80.0

    def __post_init__(self) -> None:
        def chk(name: str, lo: float, hi: float, *, lo_open: bool = True) -> None:
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise ValueError(f"MetricConfig.{name} must be a finite number, got {v!r}")
            if (v <= lo if lo_open else v < lo) or v > hi:
                raise ValueError(
                    f"MetricConfig.{name}={v!r} is outside its valid range {'(' if lo_open else '['}{lo}, {hi}]"
                )

        chk("back_slip_speed_m_s", 0.0, 10.0)
        chk("back_slip_load_n", 0.0, 1e4, lo_open=False)
        chk("back_slip_min_duration_s", 0.0, 60.0, lo_open=False)
        chk("slip_speed_threshold_m_s", 0.0, 10.0)
        chk("slip_min_duration_s", 0.0, 60.0, lo_open=False)
        chk("min_distance_m", 0.0, 100.0)
        chk("contact_threshold_n", 0.0, 1e4, lo_open=False)
        chk("edge_trim_frac", 0.0, 0.4, lo_open=False)
        chk("phase_stride_frac", 0.0, 1.0)
        chk("recovery_window_s", 0.0, 600.0)
        chk("recovery_band_m", 0.0, 10.0)
        chk("recovery_hold_s", 0.0, 600.0, lo_open=False)
        if self.gait_period_s is not None:
            chk("gait_period_s", 0.0, 600.0)
        chk("control_hz", 0.0, 1e5)
        if not isinstance(self.warmup_steps, int) or isinstance(self.warmup_steps, bool) or self.warmup_steps < 0:
            raise ValueError(f"MetricConfig.warmup_steps must be a non-negative integer, got {self.warmup_steps!r}")
        if not isinstance(self.recovery_kinds, tuple) or not all(isinstance(k, str) for k in self.recovery_kinds):
            raise ValueError(f"MetricConfig.recovery_kinds must be a tuple of str, got {self.recovery_kinds!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "MetricConfig":
        kw = known_kwargs(cls, d)
        if "recovery_kinds" in kw:
            kw["recovery_kinds"] = tuple(kw["recovery_kinds"])
        return cls(**kw)


@dataclass(frozen=True)
class Outcome:
    """How a traversal ended.

    Attributes:
        success: the head passed the exit within the time limit, without jam or abort.
        failure_mode: "" on success, else one of ``FAILURE_MODES``.
        t_eval: evaluation horizon (absolute log time, s).
        elapsed_s: t_eval − t0 (s).
        distance_m: head_s at t_eval (m).
        completion_time_s: t_exit − t0 on success, else NaN (s).
        t_exit: absolute exit time, or NaN if the exit was never reached.
    """

    success: bool
    failure_mode: str
    t_eval: float
    elapsed_s: float
    distance_m: float
    completion_time_s: float
    t_exit: float

    @property
    def speed_m_s(self) -> float:
        return self.distance_m / self.elapsed_s if self.elapsed_s > 0 else math.nan


# ---------------------------------------------------------------------------------------
# log access
# ---------------------------------------------------------------------------------------
def validate_log(log: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> int:
    """Check a traversal log's keys and shapes against the reference format.

    Args:
        log: the traversal log (see the module docstring).
        meta: its scalar metadata.

    Returns:
        T, the number of samples.

    Raises:
        ValueError: a required key is missing, a shape disagrees, or ``t`` is not
            strictly increasing.
    """
    for k in ("t", "head_s"):
        if k not in log:
            raise ValueError(f"traversal log is missing required key {k!r}")
    t = np.asarray(log["t"], dtype=float)
    if t.ndim != 1 or t.size < 2:
        raise ValueError(f"log['t'] must be a 1-D array of at least 2 samples, got shape {t.shape}")
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise ValueError("log['t'] must be finite and strictly increasing")
    T = t.size
    if not np.all(np.isfinite(np.asarray(log["head_s"], dtype=float))):
        raise ValueError("log['head_s'] must be finite")
    vec = ("head_s", "head_lat", "elec_power", "proj_active", "current_limit", "step_time")
    for k, a in log.items():
        a = np.asarray(a)
        if a.shape[:1] != (T,):
            raise ValueError(f"log[{k!r}] has {a.shape[:1] or 'no'} samples along axis 0, expected {T}")
        if (k in vec or k.startswith("time_")) and a.ndim != 1:
            raise ValueError(f"log[{k!r}] must have shape (T,), got {a.shape}")
        if k == "head_xy" and a.shape != (T, 2):
            raise ValueError(f"log['head_xy'] must have shape (T, 2), got {a.shape}")
    nj = {np.asarray(log[k]).shape[1] for k in ("q", "q_cmd", "tau", "qd", "current", "amp_corr",
                                                 "phase_corr", "stiff_corr", "sat_active") if k in log}
    if len(nj) > 1:
        raise ValueError(f"per-joint log arrays disagree on the number of joints: {sorted(nj)}")
    for k in _REQUIRED_META:
        if k not in meta:
            raise ValueError(f"traversal meta is missing required key {k!r}")
        v = meta[k]
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            raise ValueError(f"meta[{k!r}] must be a finite number, got {v!r}")
    for k in ("total_mass_kg", "g", "exit_s", "time_limit_s", "jam_window_s"):
        if meta[k] <= 0:
            raise ValueError(f"meta[{k!r}]={meta[k]!r} must be > 0")
    if meta["jam_eps_m"] < 0:
        raise ValueError(f"meta['jam_eps_m']={meta['jam_eps_m']!r} must be >= 0")
    abort = meta.get("abort")
    if abort is not None and abort not in _ABORTS:
        raise ValueError(f"meta['abort']={abort!r} must be None or one of {', '.join(_ABORTS)}")
    return T


def _arr(log: Mapping[str, np.ndarray], key: str) -> np.ndarray | None:
    a = log.get(key)
    return None if a is None else np.asarray(a, dtype=float)


def _dt(t: np.ndarray) -> float:
    return float(np.median(np.diff(t)))


def _integrate_to(t: np.ndarray, y: np.ndarray, t_end: float) -> float:
    """∫ y dt over [t[0], t_end] with trapezoids and a partial last interval."""
    k = int(np.searchsorted(t, t_end, side="right"))
    total = float(np.trapezoid(y[:k], t[:k])) if k >= 2 else 0.0
    if 1 <= k < t.size and t_end > t[k - 1]:
        y_end = np.interp(t_end, t, y)
        total += 0.5 * (y[k - 1] + y_end) * (t_end - t[k - 1])
    return total


def _window(t: np.ndarray, t_eval: float) -> np.ndarray:
    """Boolean mask of the samples within [t0, t_eval]."""
    return t <= t_eval + 1e-9 * max(1.0, abs(t_eval))


# ---------------------------------------------------------------------------------------
# outcome, speed, cost
# ---------------------------------------------------------------------------------------
def traversal_outcome(log: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> Outcome:
    """Success, failure mode and evaluation horizon of one traversal.

    Args:
        log: traversal log (needs ``t``, ``head_s``).
        meta: needs ``exit_s``, ``time_limit_s``, ``jam_window_s``, ``jam_eps_m``,
            optionally ``abort``.

    Returns:
        The `Outcome` (definitions in the module docstring).
    """
    validate_log(log, meta)
    t = np.asarray(log["t"], dtype=float)
    s = np.asarray(log["head_s"], dtype=float)
    t0, t_end = float(t[0]), float(t[-1])
    exit_s, limit = float(meta["exit_s"]), float(meta["time_limit_s"])
    win, eps = float(meta["jam_window_s"]), float(meta["jam_eps_m"])

    t_exit = math.nan
    hit = np.nonzero(s >= exit_s)[0]
    if hit.size:
        k = int(hit[0])
        if k == 0:
            t_exit = t0
        else:
            frac = (exit_s - s[k - 1]) / (s[k] - s[k - 1])
            t_exit = float(t[k - 1] + frac * (t[k] - t[k - 1]))

    # The verdict is the loop's own referee replayed on the log (one definition).
    dt = _dt(t) if t.size > 1 else limit
    abort_tick = s.size - 1 if meta.get("abort") is not None else None
    verdict, k = judge(s, exit_s=exit_s, dt=dt, config=RefereeConfig(limit, win, eps), abort_tick=abort_tick)
    if verdict == "success":
        return Outcome(True, "", t_exit, t_exit - t0, exit_s, t_exit - t0, t_exit)
    if verdict == "jam":
        mode, t_eval = "jam", float(t[k])
    elif verdict == "abort":
        mode, t_eval = _ABORTS[meta["abort"]], t_end
    elif t_end - t0 >= limit - _LIMIT_SLACK_STEPS * dt:
        mode, t_eval = "low_traction", min(t_end, t0 + limit)
    else:
        mode, t_eval = "timeout", t_end
    dist = float(np.interp(t_eval, t, s))
    return Outcome(False, mode, t_eval, t_eval - t0, dist, math.nan, t_exit)


def transport_cost(log: Mapping[str, np.ndarray], meta: Mapping[str, Any], outcome: Outcome, *,
                   min_distance_m: float = 0.05) -> tuple[float, float]:
    """Electrical energy and normalised transport cost over the evaluation horizon.

    Args:
        log: needs ``elec_power`` (W).
        meta: needs ``total_mass_kg``, ``g``.
        outcome: from `traversal_outcome`.
        min_distance_m: below this distance the cost is NaN.

    Returns:
        (energy_j, cost): ∫ elec_power dt (J) and energy ÷ (m g distance); NaN if absent.
    """
    p = _arr(log, "elec_power")
    if p is None:
        return math.nan, math.nan
    t = np.asarray(log["t"], dtype=float)
    energy = _integrate_to(t, p, outcome.t_eval)
    if outcome.distance_m < min_distance_m:
        return energy, math.nan
    return energy, energy / (float(meta["total_mass_kg"]) * float(meta["g"]) * outcome.distance_m)


def _runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start indices and lengths of the runs of True in a 1-D bool array."""
    m = np.concatenate(([False], mask.astype(bool), [False]))
    d = np.diff(m.astype(np.int8))
    starts = np.nonzero(d == 1)[0]
    ends = np.nonzero(d == -1)[0]
    return starts, ends - starts


def _count_runs(mask: np.ndarray, dt: float, min_duration_s: float) -> int:
    """Runs of True per column of a (T, n) mask lasting ≥ ``min_duration_s`` (n samples last n·dt)."""
    n_min = min_duration_s / dt - 1e-9
    return sum(int(np.sum(_runs(mask[:, j])[1] >= n_min)) for j in range(mask.shape[1]))


def _traction_loss_mask(long_slip: np.ndarray, load: np.ndarray, back_speed_m_s: float,
                        load_n: float) -> np.ndarray:
    v = np.asarray(long_slip, dtype=float)
    f = np.asarray(load, dtype=float)
    if v.ndim == 1:
        v, f = v[:, None], f.reshape(-1, 1)
    if v.shape != f.shape:
        raise ValueError(f"long_slip {v.shape} and load {f.shape} must have the same shape")
    return (v < -back_speed_m_s) & (f > load_n)


def traction_loss_events(long_slip: np.ndarray, load: np.ndarray, dt: float, *, back_speed_m_s: float = 0.002,
                         load_n: float = 0.5, min_duration_s: float = 0.125) -> int:
    """Count slip events (losses of traction): per link, runs of backward slip under load.

    Args:
        long_slip: (T, n_links) signed longitudinal link velocity, positive towards the
            head (m/s).
        load: (T, n_links) normal load of each link's propulsive (wall) contact (N).
        dt: sample period (s); a run of n samples lasts n·dt.
        back_speed_m_s: a link slips when ``long_slip < −back_speed_m_s``.
        load_n: ... while ``load > load_n``.
        min_duration_s: minimum event duration (s).

    Returns:
        Total number of events over all links.
    """
    return _count_runs(_traction_loss_mask(long_slip, load, back_speed_m_s, load_n), dt, min_duration_s)


def transverse_slip_events(slip_speed: np.ndarray, dt: float, *, threshold_m_s: float = 0.03,
                           min_duration_s: float = 0.1) -> int:
    """Count transverse slip runs: per link, runs above the threshold lasting ≥ the minimum.

    (Not the slip event of the design: lateral undulation slips transversely every half
    cycle. See `traction_loss_events`.)

    Args:
        slip_speed: (T, n_links) transverse slip speed (m/s).
        dt: sample period (s); a run of n samples lasts n·dt.
        threshold_m_s: slip speed threshold (m/s).
        min_duration_s: minimum event duration (s).

    Returns:
        Total number of events over all links.
    """
    v = np.asarray(slip_speed, dtype=float)
    if v.ndim == 1:
        v = v[:, None]
    return _count_runs(v > threshold_m_s, dt, min_duration_s)


def current_limit_triggers(active: np.ndarray) -> int:
    """Rising edges of the supervisor's current-limit flag (an initial True counts)."""
    starts, _ = _runs(np.asarray(active, dtype=bool))
    return int(starts.size)


# ---------------------------------------------------------------------------------------
# the results-store row
# ---------------------------------------------------------------------------------------
def summarise(log: Mapping[str, np.ndarray], meta: Mapping[str, Any], *, spec: SnakeSpec | None = None,
              config: MetricConfig | None = None) -> dict[str, float | str]:
    """All metrics of one traversal: the row for the results store.

    Args:
        log: traversal log (module docstring).
        meta: its metadata.
        spec: the robot (strip layout, safe skin load, gait period); default `SnakeSpec()`.
        config: metric thresholds; default `MetricConfig()`.

    Returns:
        Flat dict of floats (NaN where undefined) and the string ``failure_mode``
        ("" on success). Booleans are 0.0 / 1.0.
    """
    spec = spec or SnakeSpec()
    cfg = config or MetricConfig()
    validate_log(log, meta)
    t = np.asarray(log["t"], dtype=float)
    s = np.asarray(log["head_s"], dtype=float)
    dt = _dt(t)
    out_ = traversal_outcome(log, meta)
    w = _window(t, out_.t_eval)
    nan = math.nan
    row: dict[str, float | str] = {
        "success": 1.0 if out_.success else 0.0,
        "failure_mode": out_.failure_mode,
        "distance_m": out_.distance_m,
        "progress_frac": out_.distance_m / float(meta["exit_s"]),
        "elapsed_s": out_.elapsed_s,
        "completion_time_s": out_.completion_time_s,
        "speed_m_s": out_.speed_m_s,
    }
    energy, cost = transport_cost(log, meta, out_, min_distance_m=cfg.min_distance_m)
    row["energy_j"], row["cost"] = energy, cost

    per_m = (lambda n: n / out_.distance_m) if out_.distance_m >= cfg.min_distance_m else (lambda n: nan)
    vl, wf = _arr(log, "long_slip"), _arr(log, "wall_force")
    if vl is not None and wf is not None:
        mask = _traction_loss_mask(vl[w], wf[w], cfg.back_slip_speed_m_s, cfg.back_slip_load_n)
        n_ev = _count_runs(mask, dt, cfg.back_slip_min_duration_s)
        row["slip_events"] = float(n_ev)
        row["slip_events_per_m"] = per_m(n_ev)
        row["slip_fraction"] = float(np.mean(mask))
        row["slip_free"] = 1.0 - row["slip_fraction"]
    else:
        row.update(slip_events=nan, slip_events_per_m=nan, slip_fraction=nan, slip_free=nan)
    v = _arr(log, "slip_speed")
    if v is not None:
        n_tr = transverse_slip_events(v[w], dt, threshold_m_s=cfg.slip_speed_threshold_m_s,
                                      min_duration_s=cfg.slip_min_duration_s)
        row["transverse_slip_events"] = float(n_tr)
        row["transverse_slip_events_per_m"] = per_m(n_tr)
        row["transverse_slip_fraction"] = float(np.mean(v[w] > cfg.slip_speed_threshold_m_s))
    else:
        row.update(transverse_slip_events=nan, transverse_slip_events_per_m=nan, transverse_slip_fraction=nan)

    cl = log.get("current_limit")
    if cl is not None:
        n_cl = current_limit_triggers(np.asarray(cl, dtype=bool)[w])
        row["current_limit_triggers"] = float(n_cl)
        row["current_limit_any"] = 1.0 if n_cl > 0 else 0.0
    else:
        row["current_limit_triggers"] = row["current_limit_any"] = nan

    q = _arr(log, "q")
    if q is not None and q.ndim == 2:
        row["wave_coherence"] = wave_coherence(q[w], edge_trim_frac=cfg.edge_trim_frac)
        row["phase_smoothness"] = phase_smoothness(q[w], dt, edge_trim_frac=cfg.edge_trim_frac,
                                                   stride_frac=cfg.phase_stride_frac)
    else:
        row["wave_coherence"] = row["phase_smoothness"] = nan

    p = _arr(log, "pressure")
    if p is not None and p.ndim == 2:
        links, sides = strip_layout(meta, spec)
        if p.shape[1] != links.size:
            raise ValueError(f"log['pressure'] has {p.shape[1]} strips, the layout has {links.size}")
        bal = contact_balance(p[w], sides, contact_threshold_n=cfg.contact_threshold_n)
        row["contact_balance"] = bal
        row["pressure_imbalance"] = 1.0 - bal
        conc = pressure_concentration(p[w], links, int(meta.get("n_links", spec.n_links)),
                                      spec.sensors.max_safe_skin_load_n)
        for k, c in conc.items():
            row[f"pressure_conc_{k}"] = c
        row["load_margin"] = 1.0 - min(max(np.nanmax(list(conc.values())), 0.0), 1.0)
    else:
        row.update(contact_balance=nan, pressure_imbalance=nan, pressure_conc_head=nan,
                   pressure_conc_middle=nan, pressure_conc_tail=nan, load_margin=nan)

    wf = _arr(log, "wall_force")
    row["wall_force_mean_n"] = float(np.mean(wf[w].sum(axis=1))) if wf is not None else nan
    row["wall_force_peak_n"] = float(np.max(wf[w])) if wf is not None else nan

    dist_times = _disturbance_times(meta, cfg.recovery_kinds)
    row["n_disturbances"] = float(len(dist_times))
    row["disturbance_recovery"] = disturbance_recovery(t, s, [x for _, x in dist_times],
                                                       window_s=cfg.recovery_window_s)
    lat = _arr(log, "head_lat")
    if lat is not None and dist_times:
        period = cfg.gait_period_s or 1.0 / spec.gait.frequency_hz
        rd = recovery_distances(t, s, lat, [x for _, x in dist_times], period_s=period,
                                band_m=cfg.recovery_band_m, hold_s=cfg.recovery_hold_s)
        ok = [x for x in rd if not math.isnan(x)]
        row["recovery_distance_m"] = float(np.mean(ok)) if ok else nan
        row["n_recovered"] = float(len(ok))
        row["disturbance_kind"] = ",".join(sorted({k for k, _ in dist_times}))
    else:
        row["recovery_distance_m"] = nan
        row["n_recovered"] = 0.0 if dist_times else nan
        row["disturbance_kind"] = ",".join(sorted({k for k, _ in dist_times}))
    if lat is not None:
        e = endpoint_error(t, lat, out_)
        row["endpoint_lat_m"] = e
        row["endpoint_error_m"] = abs(e)
    else:
        row["endpoint_lat_m"] = row["endpoint_error_m"] = nan

    for key, name in (("sat_active", "sat_fraction"), ("proj_active", "proj_fraction"),
                      ("supervisor_active", "supervisor_fraction")):
        a = log.get(key)
        if a is None:
            row[name] = nan
            continue
        a = np.asarray(a, dtype=bool)[w]
        row[name] = float(np.mean(a.any(axis=1) if a.ndim == 2 else a))
    for key in ("amp_corr", "phase_corr", "stiff_corr"):
        a = _arr(log, key)
        row[f"{key}_mean_abs"] = float(np.mean(np.abs(a[w]))) if a is not None else nan

    st = _arr(log, "step_time")
    if st is not None:
        row.update(latency_stats(st, warmup_steps=cfg.warmup_steps, control_hz=cfg.control_hz))
    else:
        row.update(latency_stats(np.zeros(0)))
    for key in sorted(log):
        if key.startswith("time_"):
            x = np.asarray(log[key], dtype=float)[cfg.warmup_steps:]
            row[f"timing_{key[5:]}_ms"] = float(np.nanmean(x) * 1e3) if x.size else nan
    return row
