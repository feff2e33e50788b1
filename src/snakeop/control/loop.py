"""The closed loop at the spec's control rate (80 Hz): rig, controller and referee.

`run_traversal` joins a `Rig` and a `Controller`, times every control step (and the
parts a controller reports: field update, inference, projection), logs commands,
sensors and ground truth into preallocated arrays, and referees the trial with the
one `snakeop.control.referee.Referee` (success, jam, abort, timeout; the same rule
the Gym environment and the metrics use). The scene geometry is handed only to a
controller that declares ``privileged = True``.

The log is the reference format of `snakeop.analysis.metrics` (keys documented there).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any, Callable

import numpy as np

from snakeop.control.referee import Referee, RefereeConfig
from snakeop.core.contract import Command, Controller, SceneInfo
from snakeop.dynamics.rig import Rig

__all__ = ["LoopConfig", "Traversal", "run_traversal"]


@dataclass(frozen=True)
class LoopConfig:
    """Referee and logging settings of one traversal.

    Attributes:
        time_limit_s: trial time limit (s).
        jam_window_s: window over which no progress means a jam (s).
        jam_eps_m: progress below which the window counts as a jam (m).
        forward_speed_m_s: the low-rate task command sent to every controller.
        log_sensors: also log the raw sensor streams the controller saw.
        stop_at_exit: end the trial when the head passes the exit (False for
            fixed-duration experiments, e.g. speed measurements on open ground).
    """

    time_limit_s: float = 60.0
    jam_window_s: float = 10.0
    jam_eps_m: float = 0.02
    forward_speed_m_s: float = 0.05
    log_sensors: bool = True
    stop_at_exit: bool = True

    def __post_init__(self) -> None:
        self.referee  # validates the referee fields (one rule, `RefereeConfig`)

    @property
    def referee(self) -> RefereeConfig:
        return RefereeConfig(time_limit_s=self.time_limit_s, jam_window_s=self.jam_window_s,
                             jam_eps_m=self.jam_eps_m)


@dataclass
class Traversal:
    """The outcome of one trial: the log arrays, scalar metadata and supervisor events."""

    log: dict[str, np.ndarray]
    meta: dict[str, Any]
    events: list[dict[str, Any]]

    @property
    def success(self) -> bool:
        return bool(self.meta["success"])


def run_traversal(rig: Rig, controller: Controller, *, config: LoopConfig = LoopConfig(), seed: int = 0,
                  progress: Callable[[float], None] | None = None) -> Traversal:
    """Run one traversal from the rig's initial state until success, jam, abort or timeout.

    A controller that declares ``privileged`` gets the scene in `SceneInfo.privileged`
    and, if it has ``attach``, the rig itself (the MPC reference re-plans from the
    plant state); every other controller sees proprioception only.
    """
    sp = rig.spec
    obs = rig.reset(seed=seed)
    privileged = bool(getattr(controller, "privileged", False))
    info = SceneInfo(spec=sp, forward_speed_m_s=config.forward_speed_m_s,
                     privileged=rig.scene if privileged else None)
    if privileged and hasattr(controller, "attach"):
        controller.attach(rig)
    controller.reset(info, seed=seed)
    dt = sp.control_period_s
    n_max = int(round(config.time_limit_s / dt))
    nj, nl, ns = sp.n_joints, sp.n_links, len(sp.strip_names)
    log = _alloc(n_max, nj, nl, ns, config.log_sensors)
    record = _recorder(log, config.log_sensors)
    log_obs = config.log_sensors
    exit_s = rig.exit_distance_m
    referee = Referee(config.referee, exit_s=exit_s, dt=dt)
    n = 0
    events: list[dict[str, Any]] = []
    for n in range(n_max):
        t0 = time.perf_counter()
        cmd = controller.step(obs)
        t_ctrl = time.perf_counter() - t0
        rig.apply(cmd)
        obs_next = rig.observe()
        tr = rig.truth()
        record(n, tr, cmd, rig, obs if log_obs else None, t_ctrl, controller.timing())
        obs = obs_next
        if progress is not None and n % 80 == 0:
            progress(tr["t"])
        abort = bool(cmd.info.get("abort"))
        if abort and referee.verdict is None:
            events.append({"t": tr["t"], "cause": cmd.info.get("abort"), "action": "abort"})
        verdict = referee.update(tr["head_s"], abort=abort)
        if verdict in ("abort", "jam") or (verdict == "success" and config.stop_at_exit):
            break
    outcome = referee.verdict or "timeout"
    T = n + 1
    log = {k: v[:T] for k, v in log.items()}
    sup = getattr(controller, "supervisor", None)
    if sup is not None:
        events.extend(getattr(sup, "events", []))
    meta = {
        "outcome": outcome,
        "success": outcome == "success",
        "controller": getattr(controller, "name", type(controller).__name__),
        "exit_s": exit_s,
        "time_limit_s": config.time_limit_s,
        "jam_window_s": config.jam_window_s,
        "jam_eps_m": config.jam_eps_m,
        "total_mass_kg": float(rig.model.body_subtreemass[rig.link_body_ids[0]]),
        "g": float(-rig.model.opt.gravity[2]),
        "n_links": sp.n_links,
        "link_length_m": sp.link_length_m,
        "control_hz": sp.control_hz,
        "abort": events[-1]["cause"] if outcome == "abort" else None,
        "privileged": privileged,
        "disturbances": [d.to_dict() for d in rig.disturbances],
        "seed": seed,
        "loop": asdict(config),
        "energy_j": rig.energy_j,
        **{k: v for k, v in rig.scene.params.to_dict().items()},
        "width_m": rig.scene.width_m,
    }
    return Traversal(log=log, meta=meta, events=events)


def _alloc(n: int, nj: int, nl: int, ns: int, sensors: bool) -> dict[str, np.ndarray]:
    f = lambda *shape: np.zeros((n, *shape))  # noqa: E731
    log = {
        "t": f(), "head_s": f(), "head_lat": f(), "head_xy": f(2), "heading_err": f(), "z": f(),
        "q": f(nj), "qd": f(nj), "q_cmd": f(nj), "stiffness": f(nj), "tau": f(nj), "current": f(nj),
        "elec_power": f(), "slip_speed": f(nl), "long_slip": f(nl), "wall_force": f(nl),
        "floor_force": f(nl), "pressure": f(ns), "temp_c": f(nj),
        "link_pose": f(nl, 3),
        "amp_corr": f(nj), "phase_corr": f(nj), "stiff_corr": f(nj), "head_offset": f(),
        "sat_active": np.zeros((n, nj), dtype=bool), "proj_active": np.zeros(n, dtype=bool),
        "current_limit": np.zeros(n, dtype=bool), "supervisor_active": np.zeros(n, dtype=bool), "step_time": f(),
        "time_field": f(), "time_inference": f(), "time_projection": f(),
    }
    if sensors:
        log.update({"obs_q": f(nj), "obs_qd": f(nj), "obs_current": f(nj), "obs_accel": f(nl, 3),
                    "obs_pressure": f(ns)})
    return log


def _recorder(log: dict[str, np.ndarray], sensors: bool) -> Callable[..., None]:
    """``record(n, tr, cmd, rig, obs, t_ctrl, timing)``: write tick ``n`` into ``log``.

    The log arrays are bound once per traversal (closure cells, not a dict lookup per
    column per tick); the values written are exactly those of the ground truth, the
    command's info, the controller's timing and (``sensors``) the observation.
    """
    t_, head_s, head_lat, head_xy, heading_err, z = (log[k] for k in ("t", "head_s", "head_lat", "head_xy",
                                                                       "heading_err", "z"))
    q_, qd_, q_cmd, stiffness, tau, current, elec_power = (log[k] for k in ("q", "qd", "q_cmd", "stiffness", "tau",
                                                                           "current", "elec_power"))
    slip, long_slip, wall, floor, pressure, temp_c, link_pose = (log[k] for k in (
        "slip_speed", "long_slip", "wall_force", "floor_force", "pressure", "temp_c", "link_pose"))
    corr = tuple((k, log[k]) for k in ("amp_corr", "phase_corr", "stiff_corr", "head_offset", "sat_active"))
    proj_active, current_limit, step_time = log["proj_active"], log["current_limit"], log["step_time"]
    supervisor_active = log["supervisor_active"]
    t_field, t_inference, t_projection = log["time_field"], log["time_inference"], log["time_projection"]
    if sensors:
        o_q, o_qd, o_cur, o_acc, o_pres = (log[k] for k in ("obs_q", "obs_qd", "obs_current", "obs_accel",
                                                              "obs_pressure"))

    def record(n: int, tr: dict, cmd: Command, rig: Rig, obs, t_ctrl: float, timing: dict) -> None:
        t_[n] = tr["t"]
        head_s[n] = tr["head_s"]
        head_lat[n] = tr["head_lat"]
        head_xy[n] = tr["head_xy"]
        heading_err[n] = tr["head_heading_err"]
        z[n] = tr["z"]
        q_[n] = tr["q"]
        qd_[n] = tr["qd"]
        q_cmd[n] = rig.commanded
        stiffness[n] = rig.stiffness
        tau[n] = tr["tau"]
        current[n] = tr["current"]
        elec_power[n] = tr["elec_power"]
        slip[n] = tr["slip_speed"]
        long_slip[n] = tr["long_slip"]
        wall[n] = tr["wall_force"]
        floor[n] = tr["floor_force"]
        pressure[n] = tr["pressure"]
        temp_c[n] = tr["temp_c"]
        link_pose[n] = rig.link_poses()
        info = cmd.info
        if info:
            for key, arr in corr:
                if key in info:
                    arr[n] = info[key]
            proj_active[n] = bool(info.get("proj_active", False))
            current_limit[n] = bool(info.get("current_limit", False))
            supervisor_active[n] = bool(info.get("supervisor_active", False))
        # else: the preallocated False/0 already stand
        step_time[n] = t_ctrl
        get = timing.get
        t_field[n] = get("field", 0.0)
        t_inference[n] = get("inference", 0.0)
        t_projection[n] = get("projection", 0.0)
        if obs is not None:
            o_q[n] = obs.q
            o_qd[n] = obs.qd
            o_cur[n] = obs.current
            o_acc[n] = obs.accel
            o_pres[n] = obs.pressure

    return record
