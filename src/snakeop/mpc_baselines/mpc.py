"""Receding-horizon MPC baselines built on the teachers.

Both are policies inside the shared `GaitPipeline` (supervisor, Eq. 3 gait, impedance
map and projection); each returns the correction field of the last plan, sampled at the
joints, and re-plans every ``replan_s`` seconds from a copy of the pipeline's gait:

* `PrivilegedMPC` (declares ``privileged = True``: a reference): re-solves a teacher ("shooting",
  default, or "ocp") from the CURRENT plant state. It is told the scene through
  ``SceneInfo.privileged`` and reads the MuJoCo state through `attach(rig)`, which
  `snakeop.control.loop.run_traversal` calls when ``privileged=True``. Reported as a
  reference, not a competitor: it sees the geometry and simulates the true plant.
* `ProprioceptiveMPC`: no privileged information. It estimates the passage width from
  what the robot senses — when pressure strips on BOTH sides report contact, the body's
  lateral extent (`principal_axis_width`: forward kinematics of the encoder angles,
  principal axis of the body, plus the diameter) spans the passage — and plans in a straight channel of that width,
  on a MuJoCo copy whose state is reconstructed from proprioception (joint angles and
  rates from the encoders, the body placed on the channel centreline, base at rest).

The solve is blocking (it runs inside the control tick that re-plans); its real duration
is reported in ``timing()['inference']`` on that tick, and every plan's `TeacherResult`
is kept in ``plans`` (status, solve time, whether it was used). A failed plan keeps the
previous corrections (recorded, never a silent zero).
"""

from __future__ import annotations

import copy
import math
import time
from collections import deque
from dataclasses import dataclass, field

import mujoco
import numpy as np

from snakeop.core.contract import Observation, SceneInfo
from snakeop.control.pipeline import GaitPipeline
from snakeop.core.contract import Corrections
from snakeop.dynamics import casadi_dynamics as cd
from snakeop.dynamics.pinocchio_model import base_pose_from_mujoco
from snakeop.dynamics.scene import Scene, SceneParams, build_scene
from snakeop.mpc_baselines.field_basis import FieldBasis, PlantState
from snakeop.mpc_baselines.ocp import OCPConfig, OCPTeacher
from snakeop.mpc_baselines.teacher import ShootingTeacher, TeacherConfig

__all__ = ["MPCConfig", "PrivilegedMPC", "ProprioceptiveMPC", "principal_axis_width", "mpc_privileged", "mpc_proprio",
           "proprioceptive_state"]

TEACHERS = ("shooting", "ocp")


@dataclass(frozen=True)
class MPCConfig:
    """Settings of the MPC baselines.

    Attributes:
        teacher: "shooting" (CEM in MuJoCo, robust) or "ocp" (the CasADi teacher).
        replan_s: re-planning period (s), > 0.
        teacher_config: the teacher's horizon, budget and bounds.
        ocp: `OCPConfig` overrides as a dict (teacher "ocp" only); unknown keys are errors.
        n_coef: basis polynomials per channel.
        contact_threshold_n: strip load that counts as contact (N), > 0 (proprioceptive).
        width_window: width samples kept for the running median (proprioceptive).
        clearance_step: the planning channel's κ is rounded to this (teachers are cached per κ).
        friction_guess: liner friction of the planning channel (proprioceptive: unknown, nominal).
        accept_max_iter: use an OCP iterate that stopped at the iteration limit (finite, status
            "failed: Maximum_Iterations_Exceeded") as the plan; other failures keep the last plan.
    """

    teacher: str = "shooting"
    replan_s: float = 1.0
    teacher_config: TeacherConfig = field(default_factory=lambda: TeacherConfig(
        horizon_s=2.0, skip_s=0.5, population=8, iterations=2))
    ocp: dict = field(default_factory=dict)
    n_coef: int = 3
    contact_threshold_n: float = 1.5
    width_window: int = 240
    clearance_step: float = 0.05
    friction_guess: float = 0.45
    accept_max_iter: bool = True

    def __post_init__(self) -> None:
        if self.teacher not in TEACHERS:
            raise ValueError(f"teacher={self.teacher!r} must be one of {TEACHERS}")
        if not (math.isfinite(self.replan_s) and 0 < self.replan_s <= 60):
            raise ValueError(f"replan_s={self.replan_s!r} is outside its valid range (0, 60]")
        if not (math.isfinite(self.contact_threshold_n) and self.contact_threshold_n > 0):
            raise ValueError(f"contact_threshold_n={self.contact_threshold_n!r} must be > 0 (N)")
        if not (isinstance(self.width_window, int) and 1 <= self.width_window <= 100_000):
            raise ValueError(f"width_window={self.width_window!r} is outside its valid range [1, 100000]")
        if not 0 < self.clearance_step <= 0.5:
            raise ValueError(f"clearance_step={self.clearance_step!r} is outside its valid range (0, 0.5]")
        if not 0 < self.friction_guess <= 2:
            raise ValueError(f"friction_guess={self.friction_guess!r} is outside its valid range (0, 2]")
        if self.ocp:
            OCPConfig.from_dict(dict(self.ocp))  # validates the keys


def _make_teacher(scene: Scene, cfg: MPCConfig, k0: float | None = None):
    basis = FieldBasis(n_coef=cfg.n_coef)
    if cfg.teacher == "ocp":
        return OCPTeacher(scene, config=cfg.teacher_config, basis=basis, ocp=OCPConfig.from_dict(dict(cfg.ocp)),
                          nominal_stiffness_nm_per_rad=k0)
    return ShootingTeacher(scene, config=cfg.teacher_config, basis=basis)


class _PlanningMixin:
    """Re-planning bookkeeping shared by both MPCs."""

    def _init_plan(self, n_joints: int) -> None:
        self._corr = np.zeros((3, n_joints))
        self._coefs: np.ndarray | None = None
        self._next_plan_t = 0.0
        self._t_infer = 0.0
        self.plans: list[dict] = []

    def _apply_plan(self, teacher, state: PlantState, t: float) -> None:
        t0 = time.perf_counter()
        try:
            res = teacher.solve(state, warm=self._coefs, check=False)
            status, coefs = res.status, res.coefs
        except ValueError as exc:  # e.g. an infeasible (reconstructed) state: keep the last plan
            status, coefs = f"failed: {exc}", np.full((3, teacher.basis.n_coef), np.nan)
        dt = time.perf_counter() - t0
        usable = not status.startswith("failed") or (self.config.accept_max_iter and "Maximum_Iterations" in status)
        ok = bool(np.all(np.isfinite(coefs)) and usable)
        if ok:
            self._coefs = coefs.copy()
            self._corr = teacher.evaluator.joint_corrections(coefs)
        self.plans.append({"t": t, "status": status, "solve_s": dt, "coefs": np.asarray(coefs).tolist(), "used": ok})
        self._t_infer = dt

    def _nominal_k0(self, info: SceneInfo) -> float | None:
        """The nominal gait's constant stiffness (what the plan's Δk is around), if it sets one."""
        return getattr(info.nominal, "stiffness_nm_per_rad", None)

    def bind_gait(self, snapshot) -> None:
        """The pipeline hands a planner a function returning a copy of its gait (read-only view)."""
        self._gait_snapshot = snapshot

    def _corrections(self, width: float | None = None) -> Corrections:
        return Corrections(self._corr[0].copy(), self._corr[1].copy(), self._corr[2].copy(),
                           width_estimate_m=width, timing={"inference": self._t_infer})


class PrivilegedMPC(_PlanningMixin):
    """Receding-horizon teacher on the true plant state and geometry (a privileged reference).

    Args:
        config: MPC settings.
    """

    name = "mpc_privileged"
    privileged = True

    def __init__(self, *, config: MPCConfig = MPCConfig()) -> None:
        self.config = config
        self._rig = None
        self._teachers: dict[str, object] = {}

    def attach(self, rig) -> None:
        """Give the controller the rig, whose MuJoCo state it re-plans from (privileged)."""
        self._rig = rig

    def reset(self, info: SceneInfo, *, seed: int = 0) -> None:
        scene = info.privileged
        if not isinstance(scene, Scene):
            raise ValueError("PrivilegedMPC needs the scene in SceneInfo.privileged "
                             "(run_traversal(..., privileged=True))")
        key = scene.xml
        if key not in self._teachers:
            self._teachers = {key: _make_teacher(scene, self.config, self._nominal_k0(info))}
        self.teacher = self._teachers[key]
        self._k0 = self._nominal_k0(info)
        self._init_plan(info.spec.n_joints)

    def __call__(self, obs: Observation) -> Corrections:
        self._t_infer = 0.0
        if obs.t + 1e-9 >= self._next_plan_t:
            if self._rig is None:
                raise RuntimeError("PrivilegedMPC needs attach(rig) before it can plan")
            state = PlantState.capture(self._rig, self._gait_snapshot(), nominal_stiffness_nm_per_rad=self._k0)
            self._apply_plan(self.teacher, state, obs.t)
            self._next_plan_t = obs.t + self.config.replan_s
        return self._corrections()


# ---------------------------------------------------------------------------------
# proprioceptive passage estimate and state reconstruction
# ---------------------------------------------------------------------------------


def _axis_points(q_joints: np.ndarray, spec) -> np.ndarray:
    """(n_links + 1, 2) capsule-axis end points (joints, head and tail ends) in the head frame."""
    q = np.concatenate([[0.0, 0.0, 0.0], np.asarray(q_joints, dtype=float)])
    pts = [(k, 0.0, 0.0) for k in range(spec.n_links)] + [(spec.n_links - 1, -spec.link_length_m, 0.0)]
    P, _ = cd.point_states(q, np.zeros_like(q), pts, spec)
    return P


def _principal_frame(P: np.ndarray) -> tuple[np.ndarray, float]:
    """Centroid and heading (rad) of the body's principal axis, oriented tail -> head."""
    c = P.mean(axis=0)
    _, _, Vt = np.linalg.svd(P - c, full_matrices=False)
    d = Vt[0]
    if np.dot(P[0] - P[-1], d) < 0:  # head first
        d = -d
    return c, math.atan2(d[1], d[0])


def principal_axis_width(q_joints: np.ndarray, spec) -> float:
    """Lateral extent of the body (m) across its principal axis, diameter included.

    An instantaneous measurement from joint angles (one pose); not the gait-design
    `snakeop.serpenoid.gait.envelope_width`, the maximum over a commanded gait period.

    Args:
        q_joints: (n_joints,) joint angles (rad), e.g. encoder readings (NaN = 0).
        spec: the robot.

    Returns:
        max − min of the axis points' lateral coordinates + the body diameter (m).
    """
    q = np.nan_to_num(np.asarray(q_joints, dtype=float).reshape(spec.n_joints))
    P = _axis_points(q, spec)
    c, h = _principal_frame(P)
    lat = -(P[:, 0] - c[0]) * math.sin(h) + (P[:, 1] - c[1]) * math.cos(h)
    return float(lat.max() - lat.min() + spec.diameter_m)


def proprioceptive_state(model: mujoco.MjModel, scene: Scene, q_joints: np.ndarray, qd_joints: np.ndarray,
                         gait, t: float, *, nominal_stiffness_nm_per_rad: float | None = None) -> PlantState:
    """A `PlantState` of a straight-channel scene reconstructed from proprioception.

    The body takes the measured joint angles and rates; its principal axis is laid along
    the channel centreline (head first, the lateral envelope centred on it, the head at the
    scene's start position); the base is at rest.

    Args:
        model: the compiled straight scene (``scene.compile()``).
        scene: the scene (its centreline).
        q_joints, qd_joints: (n_joints,) encoder angles (rad) and rates (rad/s); NaN = 0.
        gait: the controller's `CorrectedGait` (deep-copied).
        t: the controller's time (s).
    """
    sp = scene.snake
    lim = sp.joint_limit_rad
    q = np.clip(np.nan_to_num(np.asarray(q_joints, dtype=float)), -lim, lim)
    qd = np.clip(np.nan_to_num(np.asarray(qd_joints, dtype=float)), -sp.actuator.speed_limit_rad_s,
                 sp.actuator.speed_limit_rad_s)
    P = _axis_points(q, sp)
    c, h = _principal_frame(P)
    lat = -(P[:, 0] - c[0]) * math.sin(h) + (P[:, 1] - c[1]) * math.cos(h)
    mid = 0.5 * (lat.max() + lat.min())
    # rotate by -h (axis along +x), centre the envelope on y = 0
    ch, sh = math.cos(-h), math.sin(-h)
    Pr = np.stack([ch * (P[:, 0] - c[0]) - sh * (P[:, 1] - c[1]), sh * (P[:, 0] - c[0]) + ch * (P[:, 1] - c[1])], 1)
    Pr[:, 1] -= mid
    head_xy, head_yaw = scene.centreline.point_at(scene.centreline.s_start_head)
    # link 0's front joint is P[0]; the head tip is r ahead of it along link 0 (heading -h)
    tip_r = Pr[0] + sp.radius_m * np.array([math.cos(-h), math.sin(-h)])
    shift = np.asarray(head_xy) - np.array([tip_r[0], 0.0])
    ca_, sa_ = math.cos(head_yaw), math.sin(head_yaw)
    X0 = Pr[0] + shift
    X = np.array([ca_ * X0[0] - sa_ * X0[1], sa_ * X0[0] + ca_ * X0[1]]) if abs(head_yaw) > 1e-12 else X0
    yaw = head_yaw - h
    x0, y0, yaw0 = base_pose_from_mujoco(model)
    c0, s0 = math.cos(yaw0), math.sin(yaw0)
    dx, dy = X[0] - x0, X[1] - y0
    d = mujoco.MjData(model)
    qadr = {n: model.jnt_qposadr[model.joint(n).id] for n in ("root_x", "root_y", "root_z", "root_yaw")}
    d.qpos[qadr["root_x"]] = c0 * dx + s0 * dy
    d.qpos[qadr["root_y"]] = -s0 * dx + c0 * dy
    d.qpos[qadr["root_yaw"]] = yaw - yaw0
    for j in range(sp.n_joints):
        jid = model.joint(f"joint{j}").id
        d.qpos[model.jnt_qposadr[jid]] = q[j]
        d.qvel[model.jnt_dofadr[jid]] = qd[j]
    d.ctrl[:] = q
    d.time = t
    mujoco.mj_forward(model, d)
    spec_ = mujoco.mjtState.mjSTATE_FULLPHYSICS
    st = np.empty(mujoco.mj_stateSize(model, spec_))
    mujoco.mj_getState(model, d, st, spec_)
    return PlantState(mj_state=st, gait=copy.deepcopy(gait), t=t,
                      nominal_stiffness_nm_per_rad=nominal_stiffness_nm_per_rad)


class ProprioceptiveMPC(_PlanningMixin):
    """MPC on a straight channel of the proprioceptively estimated width (not privileged).

    Args:
        config: MPC settings (``replan_s`` defaults to a few seconds here: 2 s).
    """

    name = "mpc_proprio"
    privileged = False

    def __init__(self, *, config: MPCConfig = MPCConfig(replan_s=2.0)) -> None:
        self.config = config
        self._teachers: dict[float, tuple] = {}

    def reset(self, info: SceneInfo, *, seed: int = 0) -> None:
        sp = info.spec
        self.spec = sp
        self._k0 = self._nominal_k0(info)
        self._init_plan(sp.n_joints)
        self._widths: deque = deque(maxlen=self.config.width_window)
        self._w_est: float | None = None
        self.width_samples = 0
        sides = np.array(sp.strip_sides)
        self._left = sides == "left"
        self._right = sides == "right"

    @property
    def width_estimate_m(self) -> float | None:
        """Running median of the principal-axis widths measured while both sides touched (m), or None."""
        return self._w_est

    def _update_width(self, obs: Observation) -> None:
        p = np.nan_to_num(np.asarray(obs.pressure, dtype=float), nan=0.0)
        thr = self.config.contact_threshold_n
        if not (self._left.any() and self._right.any()):
            return
        if np.any(p[self._left] > thr) and np.any(p[self._right] > thr):
            q = np.asarray(obs.q, dtype=float)
            if np.all(np.isfinite(q)):
                self._widths.append(principal_axis_width(q, self.spec))
                self.width_samples += 1
                self._w_est = float(np.median(self._widths))

    def _teacher_for(self, width: float, q: np.ndarray):
        sp, cfg = self.spec, self.config
        kap = max(width, principal_axis_width(q, sp) + 0.004) / sp.diameter_m
        kap = float(np.clip(cfg.clearance_step * math.ceil(kap / cfg.clearance_step - 1e-9), 1.02, 5.0))
        if kap not in self._teachers:
            if len(self._teachers) >= 4:
                self._teachers.pop(next(iter(self._teachers)))
            scene = build_scene(SceneParams(fixture="straight", clearance=kap, friction=cfg.friction_guess,
                                            length_m=1.0), sp)
            teacher = _make_teacher(scene, cfg, self._k0)
            self._teachers[kap] = (scene, teacher, scene.compile())
        return self._teachers[kap]

    def __call__(self, obs: Observation) -> Corrections:
        self._t_infer = 0.0
        self._update_width(obs)
        if self._w_est is not None and obs.t + 1e-9 >= self._next_plan_t:
            q = np.nan_to_num(np.asarray(obs.q, dtype=float))
            scene, teacher, model = self._teacher_for(self._w_est, q)
            state = proprioceptive_state(model, scene, q, np.asarray(obs.qd, dtype=float), self._gait_snapshot(),
                                         obs.t, nominal_stiffness_nm_per_rad=self._k0)
            self._apply_plan(teacher, state, obs.t)
            self._next_plan_t = obs.t + self.config.replan_s
        return self._corrections(self._w_est)


def _mpc_factory(cls, default: MPCConfig):
    """Registry factory: accepts ``config=MPCConfig(...)`` or flat JSON settings
    (``teacher``, ``replan_s``, ``horizon_s``, ``population``, ``iterations``), so
    campaigns can store an MPC's budget as plain data."""

    def make(spec, *, config: MPCConfig | None = None, teacher: str | None = None, replan_s: float | None = None,
             horizon_s: float | None = None, population: int | None = None, iterations: int | None = None, **kw):
        cfg = config or default
        tc = cfg.teacher_config
        tc_kw = {k: v for k, v in (("horizon_s", horizon_s), ("population", population),
                                   ("iterations", iterations)) if v is not None}
        if "horizon_s" in tc_kw:
            tc_kw["skip_s"] = min(tc.skip_s, 0.25 * tc_kw["horizon_s"])
        if tc_kw:
            from dataclasses import replace

            cfg = replace(cfg, teacher_config=replace(tc, **tc_kw))
        if teacher is not None or replan_s is not None:
            from dataclasses import replace

            cfg = replace(cfg, **{k: v for k, v in (("teacher", teacher), ("replan_s", replan_s)) if v is not None})
        pol = cls(config=cfg)
        return GaitPipeline(pol, name=pol.name, **kw)

    return make


mpc_privileged = _mpc_factory(PrivilegedMPC, MPCConfig())
mpc_proprio = _mpc_factory(ProprioceptiveMPC, MPCConfig(replan_s=2.0))
