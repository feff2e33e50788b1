"""The safety supervisor: current saturation, a peak strip load and lack of progress.

Each control tick it reads proprioceptive summaries only. When a limit is exceeded for
long enough it intervenes as the paper describes: it ramps the wave amplitude down
(a global scale factor) and raises local compliance (a stiffness scale < 1 around the
offending joints), then resumes adaptation with hysteresis.

Causes and their rules (thresholds in `SupervisorConfig`):

* ``current``: max_i |i_i| / i_peak above ``current_enter`` for ``current_time_s``;
  released once below ``current_exit`` for ``min_hold_s``.
* ``pressure``: the most loaded strip above ``pressure_enter`` x max safe skin load, or
  (when it carries at least ``share_min_load`` of it) a share of the total pressure
  above ``share_enter``, for ``pressure_time_s``; released once below both exit levels
  for ``min_hold_s``.
* ``progress``: a progress estimate (dimensionless, ~ estimated speed / desired speed;
  the controller supplies it from proprioception) below ``progress_enter`` for
  ``progress_time_s``; the intervention is a timed unjamming attempt that lasts
  ``progress_hold_s`` and then resumes; its timer restarts, so it can fire again only
  after another ``progress_time_s`` without progress.

Every cause stays engaged at least ``min_hold_s``. The output ramps with a smoothstep
of an intensity that moves at most dt / ``ramp_s`` per tick, so the supervisor never
makes the gait jump. Missing inputs (None or NaN) neither advance nor reset a timer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from snakeop.control.kernels import current_signal, pressure_signal, progress_mean_squares
from snakeop.core.config import known_kwargs
from snakeop.core.contract import Observation
from snakeop.core.errors import check_int, check_range
from snakeop.core.spec import SnakeSpec
from snakeop.core.state import Snapshot

__all__ = ["SupervisorConfig", "SupervisorAction", "SafetySupervisor", "ProgressProxy", "peak_strip_load", "CAUSES"]

CAUSES = ("current", "pressure", "progress")


@dataclass(frozen=True)
class SupervisorConfig:
    """Thresholds, times and action sizes of the safety supervisor.

    Attributes (times in s, signals dimensionless):
        current_enter, current_exit: normalised current |i| / i_peak enter / exit levels.
        current_time_s: how long the current must stay above ``current_enter``.
        pressure_enter, pressure_exit: strip load / max safe skin load enter / exit levels.
        share_enter, share_exit: most loaded strip's share of the total pressure.
        share_min_load: the share rule applies only when the top strip carries at least
            this fraction of the max safe load (a light touch does not count).
        pressure_time_s: how long a pressure condition must hold (rejects single spikes).
        progress_enter: progress estimate below which there is no progress.
        progress_time_s: how long progress must be missing (w).
        progress_hold_s: duration of a no-progress intervention.
        min_hold_s: minimum engaged time of any cause, and how long its exit condition
            must hold before it releases.
        ramp_s: time for the action to ramp fully in or out.
        amp_floor: amplitude scale at full intervention, in [0, 1).
        stiffness_floor: stiffness scale at the offending joints at full intervention, in (0, 1).
        neighbourhood_joints: compliance spreads to joints within this distance of an
            offending joint (raised-cosine weights), >= 0.
    """

    current_enter: float = 0.95
    current_exit: float = 0.80
    current_time_s: float = 0.25
    pressure_enter: float = 0.90
    pressure_exit: float = 0.70
    share_enter: float = 0.60
    share_exit: float = 0.45
    share_min_load: float = 0.40
    pressure_time_s: float = 0.025
    progress_enter: float = 0.10
    progress_time_s: float = 4.0
    progress_hold_s: float = 2.0
    min_hold_s: float = 1.0
    ramp_s: float = 0.5
    amp_floor: float = 0.5
    stiffness_floor: float = 0.4
    neighbourhood_joints: int = 2

    def __post_init__(self) -> None:
        def chk(nm: str, lo: float, hi: float, *, lo_open: bool = False, hi_open: bool = False) -> None:
            check_range(nm, getattr(self, nm), lo, hi, lo_open=lo_open, hi_open=hi_open)
        chk("current_enter", 0.0, 10.0, lo_open=True)
        chk("current_exit", 0.0, self.current_enter)
        chk("pressure_enter", 0.0, 100.0, lo_open=True)
        chk("pressure_exit", 0.0, self.pressure_enter)
        chk("share_enter", 0.0, 1.0, lo_open=True)
        chk("share_exit", 0.0, self.share_enter)
        chk("share_min_load", 0.0, 100.0)
        chk("progress_enter", -10.0, 10.0)
        for nm in ("current_time_s", "pressure_time_s", "min_hold_s"):
            chk(nm, 0.0, 1e4)
        for nm in ("progress_time_s", "progress_hold_s", "ramp_s"):
            chk(nm, 0.0, 1e4, lo_open=True)
        chk("amp_floor", 0.0, 1.0, hi_open=True)
        chk("stiffness_floor", 0.0, 1.0, lo_open=True, hi_open=True)
        check_int("neighbourhood_joints", self.neighbourhood_joints, 0, 64)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "SupervisorConfig":
        """Build from a mapping; unknown keys are errors."""
        return cls(**known_kwargs(cls, data))


@dataclass(frozen=True)
class SupervisorAction:
    """What the supervisor asks of the gait this tick.

    Attributes:
        amp_scale: (n_joints,) multiplier of the wave amplitude, in [amp_floor, 1].
        stiffness_scale: (n_joints,) multiplier of the servo stiffness, in [stiffness_floor, 1].
        active: True while any cause is engaged (the ramp-out after release is not active).
    """

    amp_scale: np.ndarray
    stiffness_scale: np.ndarray
    active: bool


def peak_strip_load(pressure_norm: np.ndarray) -> tuple[float, float, int]:
    """The most loaded strip of one tick: its normalised load, its share of the total, its index.

    (An instantaneous per-strip reading for the supervisor's ``pressure`` cause; not the
    per-body-third, time-averaged `snakeop.analysis.metrics.pressure_concentration`.)

    Args:
        pressure_norm: (n_strips,) strip load / max safe skin load; NaN strips are ignored,
            negative values count as 0.

    Returns:
        (max ratio, share of the total on the most loaded strip, index of that strip);
        (nan, nan, -1) when no strip is finite. The share is 0 when the total is 0.
    """
    p = np.asarray(pressure_norm, dtype=float)
    ok = np.isfinite(p)
    if not ok.any():
        return math.nan, math.nan, -1
    p = np.where(ok, np.maximum(p, 0.0), 0.0)
    k = int(np.argmax(p))
    tot = float(p.sum())
    return float(p[k]), (float(p[k]) / tot if tot > 0.0 else 0.0), k


class ProgressProxy:
    """The supervisor's ``progress`` input from proprioception: measured ÷ commanded wave amplitude.

    Exponential running means (time constant one gait period) of the mean square of the
    measured joint angles and of the previous tick's commanded angles; the square root of
    their ratio is ~1 when the wave runs freely and ~0 when the body is pinned. None while
    the commanded wave has not ramped in (mean square below 1e-4 rad²) or when no measured
    joint angle is finite. `snakeop.control.pipeline.GaitPipeline` feeds it to the
    supervisor every tick; so does a gait verified under the supervisor
    (`snakeop.experiments.ceiling.CeilingGait`).

    Args:
        control_period_s: the control tick (s).
        gait_frequency_hz: the gait's temporal frequency (1 / the averaging time).
    """

    def __init__(self, control_period_s: float, gait_frequency_hz: float) -> None:
        self._ema = control_period_s / (1.0 / gait_frequency_hz)
        self.ms_q = 0.0
        self.ms_cmd = 0.0

    def __call__(self, q: np.ndarray, q_prev: np.ndarray) -> float | None:
        """One tick: ``q`` the measured joint angles, ``q_prev`` the previous tick's command."""
        n_ok, mq, mc = progress_mean_squares(np.asarray(q, dtype=float), q_prev)
        if n_ok == 0:
            return None
        a = self._ema
        self.ms_q += a * (mq - self.ms_q)
        self.ms_cmd += a * (mc - self.ms_cmd)
        if self.ms_cmd < 1e-4:
            return None  # wave not yet ramped in
        return math.sqrt(self.ms_q / self.ms_cmd)


class SafetySupervisor(Snapshot):
    """Watches current, pressure and progress; ramps amplitude down and compliance up.

    Args:
        spec: the robot (n_joints, strip layout, control period).
        config: thresholds and action sizes.

    Attributes:
        events: list of {t, cause, joints, action} dicts, one per intervention
            (action "intervene") and per release (action "resume").
        current_limit_triggers: number of current-limit interventions since reset.
    """

    _SHARED = ("spec", "config")  # immutable settings, left out of state snapshots

    def __init__(self, spec: SnakeSpec, config: SupervisorConfig = SupervisorConfig()) -> None:
        self.spec = spec
        self.config = config
        self.n = spec.n_joints
        nj = self.n
        # strip -> link -> the joints at its two ends (link k sits between joints k-1 and k).
        w = spec.strip_to_joint_matrix()
        self._strip_joint_mask = np.ascontiguousarray(w != 0)  # (joint, strip)
        self._off_current = np.zeros(nj, dtype=bool)  # the kernels' offender outputs (read, never kept)
        self._off_pressure = np.zeros(nj, dtype=bool)
        r = config.neighbourhood_joints
        d = np.abs(np.arange(nj)[:, None] - np.arange(nj)[None, :]).astype(float)
        self._kernel = 0.5 * (1.0 + np.cos(np.pi * d / (r + 1))) * (d <= r)  # (joint, offender)
        self.reset()

    def reset(self) -> None:
        """Forget all state and events."""
        self.t: float | None = None
        self.events: list[dict[str, Any]] = []
        self.current_limit_triggers = 0
        self._enter_s = {c: 0.0 for c in CAUSES}
        self._exit_s = {c: 0.0 for c in CAUSES}
        self._since = {c: 0.0 for c in CAUSES}
        self._engaged = {c: False for c in CAUSES}
        self._joints = {c: np.zeros(self.n, dtype=bool) for c in CAUSES}
        self._intensity = 0.0
        self._weights = np.zeros(self.n)

    @property
    def active(self) -> bool:
        return any(self._engaged.values())

    @property
    def current_limit_active(self) -> bool:
        """True while the current-limit protection is engaged (for the loop's log)."""
        return self._engaged["current"]

    @property
    def engaged_causes(self) -> tuple[str, ...]:
        return tuple(c for c in CAUSES if self._engaged[c])

    def _log(self, t: float, cause: str, action: str) -> None:
        joints = [int(j) for j in np.flatnonzero(self._joints[cause])]
        self.events.append({"t": float(t), "cause": cause, "joints": joints, "action": action})

    def _update(self, cause: str, dt: float, enter: bool | None, exit_ok: bool | None,
                offenders: np.ndarray | None, t: float) -> None:
        """One cause's state machine; enter/exit None = signal missing (timers hold)."""
        c = self.config
        if not self._engaged[cause]:
            if enter is None:
                return
            if not enter:
                self._enter_s[cause] = 0.0
                if cause != "progress":
                    self._joints[cause][:] = False
                return
            self._enter_s[cause] += dt
            if offenders is not None:
                self._joints[cause] |= offenders
            need = {"current": c.current_time_s, "pressure": c.pressure_time_s, "progress": c.progress_time_s}[cause]
            if self._enter_s[cause] >= need - 1e-12:
                self._engaged[cause] = True
                self._since[cause] = 0.0
                self._exit_s[cause] = 0.0
                if cause == "progress":
                    self._joints[cause][:] = True
                if cause == "current":
                    self.current_limit_triggers += 1
                self._log(t, cause, "intervene")
            return
        self._since[cause] += dt
        if cause == "progress":
            if self._since[cause] >= c.progress_hold_s - 1e-12:
                self._release(cause, t)
            return
        if offenders is not None and enter:
            self._joints[cause] |= offenders
        if exit_ok is None:
            return
        self._exit_s[cause] = self._exit_s[cause] + dt if exit_ok else 0.0
        if self._since[cause] >= c.min_hold_s - 1e-12 and self._exit_s[cause] >= c.min_hold_s - 1e-12:
            self._release(cause, t)

    def _release(self, cause: str, t: float) -> None:
        self._log(t, cause, "resume")
        self._engaged[cause] = False
        self._enter_s[cause] = 0.0
        self._exit_s[cause] = 0.0
        self._joints[cause][:] = False

    def step_observation(self, obs: Observation, *, progress: float | None = None) -> SupervisorAction:
        """`step` on an observation: its time, its currents ÷ the spec's peak current, its strip
        loads ÷ the max safe skin load (what every caller reads: `GaitPipeline`, and a gait
        verified under the supervisor, `snakeop.experiments.ceiling.CeilingGait`)."""
        sp = self.spec
        return self.step(obs.t, current_norm=np.abs(obs.current) / sp.actuator.peak_current_a,
                         pressure_norm=obs.pressure / sp.sensors.max_safe_skin_load_n, progress=progress)

    def step(self, t: float, *, current_norm: np.ndarray | None = None, pressure_norm: np.ndarray | None = None,
             progress: float | None = None) -> SupervisorAction:
        """One control tick.

        Args:
            t: controller time (s); NaN = previous t + control period.
            current_norm: (n_joints,) |i| / peak current per joint; NaN joints ignored.
            pressure_norm: (n_strips,) strip load / max safe skin load, ordered as
                ``spec.strip_names``; NaN strips ignored.
            progress: progress estimate (dimensionless, ~ speed / desired speed), None/NaN
                = unknown.

        Returns:
            The action (finite arrays).
        """
        c = self.config
        t = float(t) if t is not None and math.isfinite(t) else (
            (self.t if self.t is not None else 0.0) + self.spec.control_period_s)
        dt = self.spec.control_period_s if self.t is None else max(0.0, t - self.t)
        self.t = t

        # current (the signal arithmetic is compiled: `snakeop.control.kernels`)
        enter = exit_ok = None
        offenders = None
        if current_norm is not None:
            cur = np.asarray(current_norm, dtype=float).reshape(-1)
            if cur.shape != (self.n,):
                raise ValueError(f"current_norm must have shape ({self.n},), got {cur.shape}")
            has, e, x = current_signal(cur, c.current_enter, c.current_exit, self._off_current)
            if has:
                enter, exit_ok, offenders = e, x, self._off_current
        self._update("current", dt, enter, exit_ok, offenders, t)

        # pressure
        enter = exit_ok = None
        offenders = None
        if pressure_norm is not None:
            p = np.asarray(pressure_norm, dtype=float).reshape(-1)
            ns = self._strip_joint_mask.shape[1]
            if p.shape != (ns,):
                raise ValueError(f"pressure_norm must have shape ({ns},), got {p.shape}")
            has, e, x = pressure_signal(p, c.pressure_enter, c.pressure_exit, c.share_min_load, c.share_enter,
                                        c.share_exit, self._strip_joint_mask, self._off_pressure)
            if has:
                enter, exit_ok, offenders = e, x, self._off_pressure
        self._update("pressure", dt, enter, exit_ok, offenders, t)

        # progress
        pr = None if progress is None or not math.isfinite(float(progress)) else float(progress)
        self._update("progress", dt, None if pr is None else pr < c.progress_enter, None, None, t)

        # action: intensity ramps; local weights persist until the ramp-out ends
        active = self.active
        step = dt / c.ramp_s
        self._intensity = min(1.0, self._intensity + step) if active else max(0.0, self._intensity - step)
        if active:
            off = np.zeros(self.n, dtype=bool)
            for cause in CAUSES:
                if self._engaged[cause]:
                    off |= self._joints[cause]
            w = self._kernel[:, off].max(axis=1) if off.any() else np.zeros(self.n)
            self._weights = np.maximum(self._weights, w)
        elif self._intensity == 0.0:
            self._weights[:] = 0.0
        g = self._intensity
        sm = g * g * (3.0 - 2.0 * g)
        amp = np.full(self.n, 1.0 - (1.0 - c.amp_floor) * sm)
        stiff = 1.0 - (1.0 - c.stiffness_floor) * sm * self._weights
        return SupervisorAction(amp_scale=amp, stiffness_scale=stiff, active=active)
