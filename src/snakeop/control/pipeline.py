"""The one gait pipeline every gait-based controller, the Gym env, DAgger and the analysis use.

    policy(obs) -> Corrections (ΔA, Δφ, Δk per joint; b_0 at the head)
        -> width bound (ΔA capped so the wave fits ``Corrections.envelope_width_m``, `WidthFit`)
        -> safety supervisor (current saturation, pressure concentration, no progress)
        -> travelling offset (b_0 carried down the body as it advances, `TravellingOffset`)
        -> Eq. 3 with a phase accumulator (`CorrectedGait`, smooth saturation)
        -> impedance map (Δk -> servo stiffness and damping)
        -> OSQP projection (angle, rate, torque, clearance bounds)
        -> Command

Controllers differ only in their policy (composition, not inheritance): the nominal
gait, the bounds, the supervisor and the projection are the same objects for all of
them, so comparisons are fair. The nominal gait is an input (`SerpenoidParams`, or a
`NominalGait` that also fixes the constant stiffness the impedance corrections are
around); by default it is the shipped tuned gait (`snakeop.control.nominal.shipped_nominal`).
The wave is ramped in from a straight body.

Turning: the head offset b_0 (``Corrections.head_offset_rad``, bounded by
``CorrectionBounds.head_offset_rad`` and its rate) travels down the body at the
proprioceptive forward-speed estimate `gait_speed_m_s` of the wave being applied
(no-slip speed × the open-ground slip factor; ``speed_source="command"`` uses the task
command ``SceneInfo.forward_speed_m_s`` instead). It adds to the nominal offsets b_i.

Width: a policy that knows (or estimates) the passage width under the body sets
``Corrections.envelope_width_m``; each joint's amplitude A0 + ΔA_i is then capped at
`WidthFit`'s amplitude for that width at the joint's corrected lag φ0 + Δφ_i (Δφ clipped
to its bound), so a correction can shorten the wave or change its amplitude but never make
it wider than the passage. The cap only lowers ΔA; the bounds and the saturation act after it.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from typing import Any

import numpy as np

from snakeop.control.nominal import shipped_nominal
from snakeop.control.projection import CommandProjector, ProjectionConfig
from snakeop.control.supervisor import ProgressProxy, SafetySupervisor, SupervisorConfig
from snakeop.core.bounds import CorrectionBounds
from snakeop.core.contract import Command, Controller, Corrections, Observation, Policy, SceneInfo
from snakeop.core.errors import SpecError
from snakeop.serpenoid import CorrectedGait, ImpedanceMap, SerpenoidParams, WidthFit
from snakeop.serpenoid.steering import (OPEN_GROUND_SLIP_FACTOR, STEERING_SLIP_FACTOR, TravellingOffset,
                                        gait_speed_m_s)
from snakeop.serpenoid.gait_file import NominalGait

__all__ = ["GaitPipeline", "ZeroPolicy", "sanitise_observation"]


class ZeroPolicy:
    """No corrections: the nominal gait through the shared pipeline (the fixed baseline)."""

    name = "fixed"
    privileged = False

    def reset(self, info: SceneInfo, *, seed: int = 0) -> None:
        self._z = np.zeros(info.spec.n_joints)

    def __call__(self, obs: Observation) -> Corrections:
        z = self._z
        return Corrections(z, z, z)

    def get_state(self) -> dict:
        return {}

    def set_state(self, state: dict) -> None:
        pass


def _channel(x: Any, shape: tuple[int, ...]) -> tuple[np.ndarray, bool]:
    """(array of ``shape``, ok): a channel of another shape (not just size) is malformed."""
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        return np.full(shape, np.nan), False
    if a.shape != shape:
        return np.full(shape, np.nan), False
    return a, True


def sanitise_observation(obs: Observation, spec, *, t_fallback: float) -> tuple[Observation, int]:
    """Shape-exact float arrays; a missing or malformed channel becomes all-NaN (read as missing).

    Returns:
        (clean observation, number of malformed channels). A transposed or flattened
        accelerometer array is malformed, never silently reshaped.
    """
    nj, nl, ns = spec.n_joints, spec.n_links, len(spec.strip_names)
    bad = 0
    chans = {}
    for key, shape in (("q", (nj,)), ("qd", (nj,)), ("current", (nj,)), ("accel", (nl, 3)), ("pressure", (ns,))):
        chans[key], ok = _channel(getattr(obs, key, None), shape)
        bad += not ok
    try:
        t = float(obs.t)
    except (TypeError, ValueError):
        t = float("nan")
    if not np.isfinite(t):
        t = t_fallback
    mo = getattr(obs, "module_ok", None)
    ok_mask = np.asarray(mo, dtype=bool) if mo is not None else np.ones(nl, bool)
    if ok_mask.shape != (nl,):
        ok_mask = np.ones(nl, bool)
    return Observation(t=t, module_ok=ok_mask, **chans), bad


class GaitPipeline(Controller):
    """A policy composed with the shared supervisor, Eq. 3, impedance map and projection.

    Args:
        policy: observation -> `Corrections` (see `snakeop.core.contract.Policy`).
        nominal: the nominal gait every correction is around (None: the shipped tuned
            gait, `shipped_nominal`). A `NominalGait` also sets the constant stiffness
            k0 the impedance corrections dk are around (it must lie in the spec's servo
            range); a plain `SerpenoidParams` runs at the spec's nominal stiffness.
        bounds: correction bounds (None: the policy's own ``bounds`` if it has them,
            e.g. a trained operator's output scaling, else the defaults). If both are
            given they must agree (on b_0's bound too for a policy that ``steers``).
        supervisor: True for the standard `SafetySupervisor`, a `SupervisorConfig` to
            configure it, False to disable it (experiments only).
        projection: True for the standard OSQP projection, a `ProjectionConfig`, or
            False to send Eq. 3's command unprojected (experiments only).
        name: report name (default: the policy's).
        speed_source: forward speed at which the head offset travels: ``"gait"`` (the
            applied wave's no-slip speed × ``slip_factor``) or ``"command"`` (the task
            command).
        slip_factor: measured ÷ no-slip speed for ``"gait"`` (None: `STEERING_SLIP_FACTOR`
            for a policy that ``steers``, a learned curvature channel trained with the
            steering expert's bend speed, else the open-ground `OPEN_GROUND_SLIP_FACTOR`).
    """

    def __init__(self, policy: Policy, *, nominal: SerpenoidParams | None = None,
                 bounds: CorrectionBounds | None = None, supervisor: bool | SupervisorConfig = True,
                 projection: bool | ProjectionConfig = True, name: str | None = None,
                 speed_source: str = "gait", slip_factor: float | None = None) -> None:
        if speed_source not in ("gait", "command"):
            raise SpecError(f"speed_source={speed_source!r}: valid sources are 'gait', 'command'")
        if slip_factor is None:
            slip_factor = STEERING_SLIP_FACTOR if getattr(policy, "steers", False) else OPEN_GROUND_SLIP_FACTOR
        if not (isinstance(slip_factor, (int, float)) and 0.0 <= slip_factor <= 2.0):
            raise SpecError(f"slip_factor={slip_factor!r} is outside its valid range [0, 2]")
        self.speed_source = speed_source
        self.slip_factor = float(slip_factor)
        pb = getattr(policy, "bounds", None)
        if bounds is None:
            bounds = pb if isinstance(pb, CorrectionBounds) else CorrectionBounds()
        elif isinstance(pb, CorrectionBounds):
            # a model's output scaling: ΔA/Δφ/Δk, and b_0 for a model with the curvature channel
            def scaled(b: CorrectionBounds) -> tuple[float, ...]:
                return b.magnitudes + ((float(b.head_offset_rad),) if getattr(policy, "steers", False) else ())

            if scaled(pb) != scaled(bounds):
                raise SpecError(f"bounds {scaled(bounds)} disagree with the policy's own output bounds "
                                f"{scaled(pb)} (a trained model's scaling): pass matching bounds or none")
        if nominal is not None and not isinstance(nominal, SerpenoidParams):
            raise SpecError(f"nominal must be a SerpenoidParams (see snakeop.serpenoid), got {type(nominal).__name__}")
        self.policy = policy
        self.nominal = shipped_nominal() if nominal is None else nominal
        self.bounds = bounds
        self._sup_cfg = supervisor
        self._proj_cfg = projection
        self.name = name or getattr(policy, "name", type(policy).__name__)
        self.privileged = bool(getattr(policy, "privileged", False))
        self._timing = {"field": 0.0, "inference": 0.0, "projection": 0.0}
        self.spec = None

    def attach(self, rig) -> None:
        """Hand the plant to a privileged policy (the MPC reference re-plans from its state)."""
        if not self.privileged:
            raise SpecError(f"{self.name} is not privileged: it may not see the plant")
        if hasattr(self.policy, "attach"):
            self.policy.attach(rig)

    # ---- the shared pipeline ------------------------------------------------------------
    def reset(self, info: SceneInfo, *, seed: int = 0) -> None:
        sp = info.spec
        if info.privileged is not None and not self.privileged:
            raise SpecError(f"{self.name} is not privileged but was handed the scene")
        self.spec = sp
        b = self.bounds
        nominal = self.nominal
        k_lo, k_hi = sp.actuator.stiffness_range_nm_per_rad
        k0 = nominal.stiffness_nm_per_rad if isinstance(nominal, NominalGait) else sp.actuator.stiffness_nm_per_rad
        if not k_lo <= k0 <= k_hi:
            raise SpecError(f"nominal stiffness {k0:g} N m/rad is outside the spec's servo range [{k_lo:g}, {k_hi:g}]")
        self.gait = CorrectedGait(sp, nominal, bounds=b)
        self.gait.reset(start_amplitude_rad=0.0)
        self.impedance = ImpedanceMap(sp, bounds=b, nominal_stiffness_nm_per_rad=k0)
        self.travel = TravellingOffset.from_spec(sp, max_offset_rad=b.head_offset_rad,
                                                 max_rate_rad_s=b.head_offset_rate_rad_s)
        self.speed_m_s = 0.0
        pc = self._proj_cfg
        self.projector = (CommandProjector(sp, config=pc if isinstance(pc, ProjectionConfig) else ProjectionConfig())
                          if pc else None)
        cfg = self._sup_cfg
        self.supervisor = (SafetySupervisor(sp, cfg if isinstance(cfg, SupervisorConfig) else SupervisorConfig())
                           if cfg else None)
        n = sp.n_joints
        self.n_malformed = 0
        self._q_prev = np.zeros(n)
        # running mean squares of measured and commanded joint motion (~1 gait cycle)
        self._progress = ProgressProxy(sp.control_period_s, nominal.frequency_hz)
        self._fit: WidthFit | None = None  # built on the first width bound (an FK envelope of the nominal)
        self.info = dataclasses.replace(info, nominal=nominal)
        if hasattr(self.policy, "bind_gait"):  # planners read a copy of the gait they correct
            self.policy.bind_gait(lambda: copy.deepcopy(self.gait))
        self.policy.reset(self.info, seed=seed)

    def _progress_proxy(self, q: np.ndarray) -> float | None:
        """Measured ÷ commanded wave amplitude (1 = the wave runs freely, ~0 = pinned): `ProgressProxy`."""
        return self._progress(q, self._q_prev)

    def sanitise(self, obs: Observation) -> Observation:
        """The observation as every policy sees it (see `sanitise_observation`)."""
        clean, bad = sanitise_observation(obs, self.spec, t_fallback=self.gait.t)
        self.n_malformed += bad
        return clean

    def step(self, obs: Observation) -> Command:
        sp = self.spec
        obs = self.sanitise(obs)
        corr = self.policy(obs)
        da, dp, dk = corr.amp, corr.phase, corr.impedance
        phase_corr = self._clipped_phase(dp)
        w_env = corr.envelope_width_m
        if w_env is not None and math.isfinite(w_env):
            da = self._width_cap(da, phase_corr, float(w_env))
        for k in ("field", "inference"):
            self._timing[k] = float(corr.timing.get(k, 0.0))
        info: dict = {}
        amp_scale = stiff_scale = None
        if self.supervisor is not None:
            act = self.supervisor.step_observation(obs, progress=self._progress_proxy(obs.q))
            amp_scale, stiff_scale = act.amp_scale, act.stiffness_scale
            info["current_limit"] = bool(self.supervisor.current_limit_active)
            info["supervisor_active"] = bool(act.active)
        g = self.gait
        if self.speed_source == "gait":
            self.speed_m_s = gait_speed_m_s(g.amp, g.psi, g.params.omega_rad_s, sp.link_length_m, self.slip_factor)
        else:
            self.speed_m_s = float(self.info.forward_speed_m_s)
        b_travel = self.travel.step(sp.control_period_s, corr.head_offset_rad, self.speed_m_s)
        q_star = g.step(sp.control_period_s, da, dp, amp_scale=amp_scale, travel_offsets=b_travel)
        k, c = self.impedance.gains(dk, stiff_scale)
        t0 = time.perf_counter()
        if self.projector is not None:
            res = self.projector.project(q_des=q_star, q=obs.q, qd=obs.qd, q_prev=self._q_prev,
                                         stiffness=k, damping=c, w_est=corr.width_estimate_m)
            q_cmd = res.q_cmd
            dq = np.subtract(q_cmd, q_star)
            info["proj_active"] = bool(np.maximum.reduce(np.abs(dq, out=dq)) > 1e-6)  # = np.max, no wrapper
        else:
            q_cmd = q_star
        self._timing["projection"] = time.perf_counter() - t0
        self._q_prev = q_cmd
        info.update(amp_corr=self.gait.amp - self.gait.params.amplitude_rad,
                    phase_corr=phase_corr,
                    stiff_corr=np.log(k / self.impedance.k0),
                    head_offset=self.travel.head_rad,
                    sat_active=self.gait.saturating)
        return Command(q_target=q_cmd, stiffness=k, damping=c, info=info)

    def _clipped_phase(self, dp) -> np.ndarray:
        """Δφ as Eq. 3 applies it: NaN read as 0, clipped to its bound (the width cap's lag and the log's)."""
        dpa = np.asarray(dp, dtype=float)
        b_ph = self.bounds.phase_rad
        if b_ph > 0.0 and np.logical_and.reduce(np.isfinite(dpa), axis=None):  # = .all(), no wrapper
            # all finite: nan_to_num is a copy, and with non-zero bounds np.clip is minimum(maximum(.))
            return np.minimum(np.maximum(dpa, -b_ph), b_ph)
        return np.clip(np.nan_to_num(dpa), -b_ph, b_ph)

    def _width_cap(self, da, phase_corr: np.ndarray, width_m: float) -> np.ndarray:
        """ΔA capped so that each joint's wave fits ``width_m`` at its corrected (clipped) lag."""
        if self._fit is None:
            try:
                self._fit = WidthFit(self.nominal, self.spec)
            except ValueError as exc:
                raise SpecError(f"{self.name}: a width bound needs a travelling nominal wave: {exc}") from None
        room = self._fit.amplitude(width_m, self.nominal.phase_lag_rad + phase_corr) - self.nominal.amplitude_rad
        return np.minimum(np.nan_to_num(np.asarray(da, dtype=float)), room)

    def timing(self) -> dict[str, float]:
        return dict(self._timing)

    # ---- state API ------------------------------------------------------------------------
    def get_state(self) -> dict[str, Any]:
        """Everything that determines the future commands: gait, supervisor, projector, policy."""
        pol = self.policy.get_state() if hasattr(self.policy, "get_state") else None
        if pol is None:
            raise SpecError(f"policy {self.name} has no state API (get_state/set_state)")
        return {
            "gait": self.gait.get_state(),
            "supervisor": self.supervisor.get_state() if self.supervisor is not None else None,
            "projector": self.projector.get_state() if self.projector is not None else None,
            "travel": self.travel.get_state(),
            "policy": pol,
            "pipeline": {"q_prev": self._q_prev.copy(), "ms_q": self._progress.ms_q, "ms_cmd": self._progress.ms_cmd,
                         "n_malformed": self.n_malformed, "speed_m_s": self.speed_m_s},
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore a `get_state` snapshot; the pipeline must have been `reset` on the same spec."""
        self.gait.set_state(state["gait"])
        if self.supervisor is not None:
            self.supervisor.set_state(state["supervisor"])
        if self.projector is not None:
            self.projector.set_state(state["projector"])
        self.travel.set_state(state["travel"])
        self.policy.set_state(state["policy"])
        p = state["pipeline"]
        self._q_prev = p["q_prev"].copy()
        self._progress.ms_q, self._progress.ms_cmd, self.n_malformed = p["ms_q"], p["ms_cmd"], p["n_malformed"]
        self.speed_m_s = p["speed_m_s"]
