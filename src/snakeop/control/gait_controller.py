"""The command pipeline every gait-based controller shares.

    policy(obs) -> corrections (ΔA, Δφ, Δk per joint)
        -> safety supervisor (current saturation, pressure concentration, no progress)
        -> Eq. 3 with a phase accumulator (`CorrectedGait`, smooth saturation)
        -> impedance map (Δk -> servo stiffness and damping)
        -> OSQP projection (angle, rate, torque, clearance bounds)
        -> Command

Controllers differ only in ``policy``; the gait skeleton, the bounds, the supervisor
and the projection are identical, so comparisons are fair. Every controller starts
from the spec's open-space default gait with the wave ramped in from a straight body.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from snakeop.control.base import Command, Controller, Observation, SceneInfo
from snakeop.control.supervisor import SafetySupervisor, SupervisorConfig
from snakeop.serpenoid import CorrectedGait, ImpedanceMap, SerpenoidParams

__all__ = ["CorrectionBounds", "GaitController"]


@dataclass(frozen=True)
class CorrectionBounds:
    """Largest corrections a policy may apply (the smooth bounds of Eq. 3's inputs).

    Attributes:
        amp_rad: |ΔA_i| bound (rad).
        phase_rad: |Δφ_i| bound (rad); wide enough to shorten the body wave to the
            ~1.5 rad lags a tight pipe needs from the 0.6 rad open-space default.
        amp_rate_rad_s, phase_rate_rad_s: rate limits of the applied amplitude and
            per-joint phase offsets (phase continuity).
    """

    amp_rad: float = 0.45
    phase_rad: float = 1.2
    amp_rate_rad_s: float = 0.5
    phase_rate_rad_s: float = 1.5

    def __post_init__(self) -> None:
        for nm in ("amp_rad", "phase_rad", "amp_rate_rad_s", "phase_rate_rad_s"):
            v = getattr(self, nm)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"{nm}={v!r} must be a non-negative finite number")


class GaitController(Controller):
    """Base class: subclasses implement `policy` (and optionally `reset_policy`).

    Args:
        bounds: correction bounds.
        supervisor: True for the standard `SafetySupervisor`, a `SupervisorConfig` to
            configure it, False to disable it (only for experiments).
        project: run the OSQP projection (False only for experiments).
    """

    name = "gait"

    def __init__(self, *, bounds: CorrectionBounds = CorrectionBounds(), supervisor: bool | SupervisorConfig = True,
                 project: bool = True) -> None:
        self.bounds = bounds
        self._sup_cfg = supervisor
        self._project = project
        self._timing = {"field": 0.0, "inference": 0.0, "projection": 0.0}

    # ---- to override --------------------------------------------------------------
    def reset_policy(self, info: SceneInfo, *, seed: int) -> None:
        """Reset the policy's own state (filters, hidden states)."""

    def policy(self, obs: Observation) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Corrections (ΔA, Δφ, Δk), each (n_joints,), from one observation."""
        z = self._zeros
        return z, z, z

    def passage_width_estimate(self) -> float | None:
        """Width for the projection's clearance rows; proprioceptive controllers don't know it."""
        return None

    # ---- the shared pipeline ------------------------------------------------------------
    def reset(self, info: SceneInfo, *, seed: int = 0) -> None:
        from snakeop.mpc_baselines.projection import CommandProjector

        sp = info.spec
        self.spec = sp
        self.info = info
        b = self.bounds
        self.gait = CorrectedGait(sp, SerpenoidParams.from_spec(sp), max_amp_rate=b.amp_rate_rad_s,
                                  max_phase_rate=b.phase_rate_rad_s, max_delta_amp=b.amp_rad,
                                  max_delta_phase=b.phase_rad)
        self.gait.reset(start_amplitude_rad=0.0)
        self.impedance = ImpedanceMap(sp)
        self.projector = CommandProjector(sp) if self._project else None
        cfg = self._sup_cfg
        self.supervisor = (SafetySupervisor(sp, cfg if isinstance(cfg, SupervisorConfig) else SupervisorConfig())
                           if cfg else None)
        n = sp.n_joints
        self._zeros = np.zeros(n)
        self._n_malformed = 0
        self._q_prev = np.zeros(n)
        self._i_peak = sp.actuator.peak_current_a
        self._p_max = sp.sensors.max_safe_skin_load_n
        # running mean squares of measured and commanded joint motion (~1 gait cycle)
        self._ms_q = 0.0
        self._ms_cmd = 0.0
        self._ema = sp.control_period_s / (1.0 / sp.gait.frequency_hz)
        self.reset_policy(info, seed=seed)

    def _progress_proxy(self, q: np.ndarray) -> float | None:
        """Measured ÷ commanded wave amplitude (1 = the wave runs freely, ~0 = pinned)."""
        ok = np.isfinite(q)
        if not ok.any():
            return None
        q = np.clip(q, -np.pi, np.pi)  # an encoder cannot read more than a turn
        a = self._ema
        self._ms_q += a * (float(np.mean(q[ok] ** 2)) - self._ms_q)
        self._ms_cmd += a * (float(np.mean(self._q_prev[ok] ** 2)) - self._ms_cmd)
        if self._ms_cmd < 1e-4:
            return None  # wave not yet ramped in
        return float(np.sqrt(self._ms_q / self._ms_cmd))

    def _sanitise(self, obs: Observation) -> Observation:
        """Shape-correct float arrays; a missing or malformed channel becomes all-NaN (missing)."""
        sp = self.spec
        nj, nl, ns = sp.n_joints, sp.n_links, len(sp.strip_names)

        def arr(x, shape):
            try:
                a = np.asarray(x, dtype=float)
            except (TypeError, ValueError):
                a = np.empty(0)
            if a.size != int(np.prod(shape)):
                self._n_malformed += 1
                return np.full(shape, np.nan)
            return a.reshape(shape)

        try:
            t = float(obs.t)
        except (TypeError, ValueError):
            t = float("nan")
        if not np.isfinite(t):
            t = self.gait.t  # the controller's own clock
        ok = np.asarray(obs.module_ok, dtype=bool) if obs.module_ok is not None else np.ones(nl, bool)
        if ok.shape != (nl,):
            ok = np.ones(nl, bool)
        return Observation(t=t, q=arr(obs.q, (nj,)), qd=arr(obs.qd, (nj,)), current=arr(obs.current, (nj,)),
                           accel=arr(obs.accel, (nl, 3)), pressure=arr(obs.pressure, (ns,)), module_ok=ok)

    def step(self, obs: Observation) -> Command:
        sp = self.spec
        obs = self._sanitise(obs)
        da, dp, dk = self.policy(obs)
        info: dict = {}
        amp_scale = stiff_scale = None
        if self.supervisor is not None:
            cur = np.abs(np.asarray(obs.current, dtype=float)) / self._i_peak
            pres = np.asarray(obs.pressure, dtype=float) / self._p_max
            act = self.supervisor.step(obs.t, current_norm=cur, pressure_norm=pres,
                                       progress=self._progress_proxy(np.asarray(obs.q, dtype=float)))
            amp_scale, stiff_scale = act.amp_scale, act.stiffness_scale
            info["current_limit"] = bool(getattr(self.supervisor, "current_limit_active", False))
            info["supervisor_active"] = bool(act.active)
        q_star = self.gait.step(sp.control_period_s, da, dp, amp_scale=amp_scale)
        k, c = self.impedance.gains(dk, stiff_scale)
        t0 = time.perf_counter()
        if self.projector is not None:
            res = self.projector.project(q_des=q_star, q=np.asarray(obs.q, dtype=float),
                                         qd=np.asarray(obs.qd, dtype=float), q_prev=self._q_prev,
                                         stiffness=k, damping=c, w_est=self.passage_width_estimate())
            q_cmd = res.q_cmd
            info["proj_active"] = bool(np.max(np.abs(q_cmd - q_star)) > 1e-6)
        else:
            q_cmd = q_star
        self._timing["projection"] = time.perf_counter() - t0
        self._q_prev = q_cmd
        info.update(amp_corr=self.gait.amp - sp.gait.amplitude_rad,
                    phase_corr=np.clip(np.nan_to_num(np.asarray(dp, dtype=float)), -self.bounds.phase_rad,
                                       self.bounds.phase_rad),
                    stiff_corr=np.log(k / sp.actuator.stiffness_nm_per_rad),
                    sat_active=self.gait.saturating)
        return Command(q_target=q_cmd, stiffness=k, damping=c, info=info)

    def timing(self) -> dict[str, float]:
        return dict(self._timing)
