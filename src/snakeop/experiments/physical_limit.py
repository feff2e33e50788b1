"""The physical limit: the best progress any gait of a rich family achieves in a scene.

A privileged search (it sees the scene and uses the simulator itself) over open-loop
gaits, run as batched `mujoco.rollout` calls:

    q_i(t) = A (1 + m (s_i - 1/2)) sin(omega t + i phi),    stiffness k for all joints,

i.e. the serpenoid plus a travelling amplitude modulation m along the body and the
impedance. The cross-entropy method (CEM) maximises the head's centreline progress
over a horizon. Every controller's speed is reported as a fraction of this limit, so
the report can say how close to physics each one gets — and where nothing moves.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import mujoco
import numpy as np
from mujoco import rollout

from snakeop.dynamics.scene import Scene

__all__ = ["GaitFamily", "LimitResult", "rollout_progress", "search_physical_limit"]


@dataclass(frozen=True)
class GaitFamily:
    """Bounds of the searched gait parameters."""

    amplitude_rad: tuple[float, float] = (0.02, 0.9)
    phase_lag_rad: tuple[float, float] = (-2.6, -0.2)
    frequency_hz: tuple[float, float] = (0.2, 1.5)
    modulation: tuple[float, float] = (-1.0, 1.0)
    log_stiffness: tuple[float, float] = (math.log(2.0), math.log(25.0))

    def bounds(self) -> np.ndarray:
        return np.array([self.amplitude_rad, self.phase_lag_rad, self.frequency_hz, self.modulation,
                         self.log_stiffness])


@dataclass(frozen=True)
class LimitResult:
    fixture: str
    clearance: float
    friction: float
    best_speed_m_s: float
    best_params: dict
    nominal_speed_m_s: float
    n_rollouts: int
    horizon_s: float

    def to_dict(self) -> dict:
        return asdict(self)


_KEYS = ("amplitude_rad", "phase_lag_rad", "frequency_hz", "modulation", "log_stiffness")


def _controls(scene: Scene, x: np.ndarray, n_ticks: int, ramp_s: float = 1.0) -> np.ndarray:
    """(B, n_ticks * substeps, nu) joint targets of gait parameters x (B, 5)."""
    sp = scene.snake
    n = sp.n_joints
    t = np.arange(n_ticks) * sp.control_period_s
    s = np.asarray(sp.joint_s)
    A, phi, f, mod = x[:, 0, None, None], x[:, 1, None, None], x[:, 2, None, None], x[:, 3, None, None]
    i = np.arange(n)[None, None, :]
    ramp = np.minimum(1.0, t / ramp_s)[None, :, None]
    q = ramp * A * (1 + mod * (s[None, None, :] - 0.5)) * np.sin(2 * np.pi * f * t[None, :, None] + i * phi)
    q = np.clip(q, -sp.joint_limit_rad, sp.joint_limit_rad)
    return np.repeat(q, sp.substeps, axis=1)  # zero-order hold over the physics substeps


def rollout_progress(scene: Scene, x: np.ndarray, *, horizon_s: float = 8.0, skip_s: float = 2.0,
                     nthread: int = 1) -> np.ndarray:
    """Mean head speed along the centreline (m/s) after ``skip_s``, for each gait in x (B, 5)."""
    x = np.atleast_2d(np.asarray(x, dtype=float))
    sp = scene.snake
    base = scene.compile()
    models = []
    for k in range(x.shape[0]):
        m = mujoco.MjModel.from_xml_string(scene.xml) if k else base
        kk = float(np.exp(x[k, 4]))
        c = sp.actuator.damping_nms_per_rad * math.sqrt(kk / sp.actuator.stiffness_nm_per_rad)
        m.actuator_gainprm[:, 0] = kk
        m.actuator_biasprm[:, 1] = -kk
        m.actuator_biasprm[:, 2] = -np.clip(c, *sp.actuator.damping_range_nms_per_rad)
        models.append(m)
    datas = [mujoco.MjData(base) for _ in range(max(1, nthread))]
    d0 = mujoco.MjData(base)
    mujoco.mj_forward(base, d0)
    spec_state = mujoco.mjtState.mjSTATE_FULLPHYSICS
    st = np.zeros(mujoco.mj_stateSize(base, spec_state))
    mujoco.mj_getState(base, d0, st, spec_state)
    n_ticks = int(round(horizon_s / sp.control_period_s))
    ctrl = _controls(scene, x, n_ticks)
    state, _ = rollout.rollout(models, datas, np.tile(st, (x.shape[0], 1)), ctrl)
    # FULLPHYSICS state = [time, qpos, qvel, act, ...]: head tip from the root joints
    qx, qy, qyaw = (1 + int(base.jnt_qposadr[base.joint(n).id]) for n in ("root_x", "root_y", "root_yaw"))
    sub = sp.substeps
    X = state[:, sub - 1::sub, qx]
    Y = state[:, sub - 1::sub, qy]
    yaw = state[:, sub - 1::sub, qyaw]
    # root slides are offsets from link0's initial pose (heading h0 at the start)
    p0 = base.body_pos[base.body("link0").id][:2]
    q0 = base.body_quat[base.body("link0").id]
    h0 = 2 * math.atan2(q0[3], q0[0])
    hx = p0[0] + X + sp.radius_m * np.cos(h0 + yaw)
    hy = p0[1] + Y + sp.radius_m * np.sin(h0 + yaw)
    s, _, _ = scene.centreline.project(np.stack([hx, hy], axis=-1))
    t = (np.arange(n_ticks) + 1) * sp.control_period_s
    i0 = int(np.searchsorted(t, skip_s))
    return (s[:, -1] - s[:, i0]) / (t[-1] - t[i0])


def search_physical_limit(scene: Scene, *, family: GaitFamily = GaitFamily(), population: int = 16,
                          iterations: int = 4, elite_frac: float = 0.25, horizon_s: float = 8.0, seed: int = 0,
                          nthread: int = 1) -> LimitResult:
    """CEM over the gait family; returns the best mean speed found and its parameters."""
    rng = np.random.default_rng(seed)
    b = family.bounds()
    lo, hi = b[:, 0], b[:, 1]
    sp = scene.snake
    nominal = np.array([[sp.gait.amplitude_rad, sp.gait.phase_lag_rad, sp.gait.frequency_hz, 0.0,
                         math.log(sp.actuator.stiffness_nm_per_rad)]])
    mu = 0.5 * (lo + hi)
    sigma = 0.35 * (hi - lo)
    best_x, best_v = nominal[0], -np.inf
    n_roll = 0
    v_nom = float(rollout_progress(scene, nominal, horizon_s=horizon_s, nthread=nthread)[0])
    n_roll += 1
    n_elite = max(2, int(round(elite_frac * population)))
    for it in range(iterations):
        xs = np.clip(mu + sigma * rng.standard_normal((population, len(mu))), lo, hi)
        if it == 0:
            xs[0] = nominal[0]
        v = rollout_progress(scene, xs, horizon_s=horizon_s, nthread=nthread)
        n_roll += population
        order = np.argsort(-v)
        if v[order[0]] > best_v:
            best_v, best_x = float(v[order[0]]), xs[order[0]].copy()
        elite = xs[order[:n_elite]]
        mu = 0.3 * mu + 0.7 * elite.mean(axis=0)
        sigma = np.maximum(0.3 * sigma + 0.7 * elite.std(axis=0), 0.03 * (hi - lo))
    best_v = max(best_v, v_nom)
    p = scene.params
    return LimitResult(fixture=p.fixture, clearance=p.clearance, friction=p.friction, best_speed_m_s=best_v,
                       best_params={k: float(v) for k, v in zip(_KEYS, best_x)}, nominal_speed_m_s=v_nom,
                       n_rollouts=n_roll, horizon_s=horizon_s)
