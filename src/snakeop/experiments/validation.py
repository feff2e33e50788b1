"""Physics validation experiments: does the rig do what real snakes do, and not what they cannot?

Each function is a small, seeded experiment returning plain numbers; the tests assert
on them and ``benchmarks/physics_validation.py`` prints the full tables as JSON.

* `open_ground_speed`: mean forward speed of a serpenoid on open ground (whole gait
  cycles after a two-cycle start), isotropic or anisotropic floor friction.
* `fit_speed_exponents`: fit v = c A^a omega^b at small amplitude (Liljebäck et al.'s
  averaged model, with viscous friction, predicts a = 2, b = 1).
* `passage_table`: mean forward speed and mean wall force against amplitude for each
  clearance ratio in the straight pipe.
* `energy_balance`: actuator work against dissipation plus the change of mechanical
  energy, accumulated at the physics rate.
"""

from __future__ import annotations

import math
from typing import Sequence

import mujoco
import numpy as np

from snakeop.control.fixed import OpenLoopSerpenoid
from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.core.spec import SnakeSpec

__all__ = ["open_ground_speed", "fit_speed_exponents", "passage_table", "energy_balance", "cycle_speed"]


def cycle_speed(t: np.ndarray, x: np.ndarray, period_s: float, skip_cycles: int = 2) -> float:
    """Mean speed of ``x`` over the whole gait cycles after ``skip_cycles``."""
    i0 = int(np.searchsorted(t, skip_cycles * period_s))
    n = int((t[-1] - t[i0]) / period_s + 1e-9)
    if n < 1:
        raise ValueError("the run is shorter than one gait cycle after the start-up")
    i1 = int(np.searchsorted(t, t[i0] + n * period_s - 1e-9))
    return float((x[i1] - x[i0]) / (t[i1] - t[i0]))


def open_ground_speed(amplitude_rad: float, frequency_hz: float, *, phase_lag_rad: float = -0.6,
                      isotropic: bool = False, cycles: int = 4, friction: float = 0.45,
                      spec: SnakeSpec | None = None) -> float:
    """Forward speed (m/s, along the initial heading) of the body's mean position."""
    spec = spec or SnakeSpec()
    scene = build_scene(SceneParams(walls=False, isotropic_floor=isotropic, friction=friction), spec)
    per = 1.0 / frequency_hz
    cfg = LoopConfig(time_limit_s=(cycles + 2) * per + 0.05, jam_window_s=1e3, log_sensors=False, stop_at_exit=False)
    tr = run_traversal(Rig(scene, sensor_noise=False), OpenLoopSerpenoid(
        amplitude_rad=amplitude_rad, frequency_hz=frequency_hz, phase_lag_rad=phase_lag_rad, ramp_s=per), config=cfg)
    x = tr.log["link_pose"][:, :, 0].mean(axis=1)
    return cycle_speed(tr.log["t"], x, per)


def fit_speed_exponents(amplitudes: Sequence[float] = (0.08, 0.12, 0.18),
                        frequencies_hz: Sequence[float] = (0.4, 0.6, 0.8), **kw) -> dict:
    """Least-squares fit of log v = log c + a log A + b log omega over a grid."""
    rows = [(A, f, open_ground_speed(A, f, **kw)) for A in amplitudes for f in frequencies_hz]
    r = np.array(rows)
    X = np.column_stack([np.log(r[:, 0]), np.log(2 * math.pi * r[:, 1]), np.ones(len(r))])
    coef, res, *_ = np.linalg.lstsq(X, np.log(np.maximum(r[:, 2], 1e-9)), rcond=None)
    pred = X @ coef
    r2 = 1 - np.sum((np.log(r[:, 2]) - pred) ** 2) / np.sum((np.log(r[:, 2]) - np.log(r[:, 2]).mean()) ** 2)
    return {"amplitude_exponent": float(coef[0]), "frequency_exponent": float(coef[1]), "r2": float(r2),
            "runs": [{"amplitude_rad": a, "frequency_hz": f, "speed_m_s": v} for a, f, v in rows]}


def passage_table(clearances: Sequence[float] = (1.1, 1.4, 1.8), amplitudes: Sequence[float] = (0.1, 0.2, 0.35, 0.5),
                  *, phase_lag_rad: float = -0.6, frequency_hz: float = 0.5, cycles: int = 4,
                  friction: float = 0.45, spec: SnakeSpec | None = None) -> list[dict]:
    """Speed and wall force of fixed serpenoids in the straight pipe (and on open ground, κ=None)."""
    spec = spec or SnakeSpec()
    per = 1.0 / frequency_hz
    cfg = LoopConfig(time_limit_s=(cycles + 2) * per + 0.05, jam_window_s=1e3, log_sensors=False, stop_at_exit=False)
    out = []
    for kappa in list(clearances) + [None]:
        for A in amplitudes:
            params = SceneParams(fixture="straight", clearance=kappa or 1.4, walls=kappa is not None,
                                 friction=friction)
            rig = Rig(build_scene(params, spec), sensor_noise=False)
            tr = run_traversal(rig, OpenLoopSerpenoid(amplitude_rad=A, frequency_hz=frequency_hz,
                                                   phase_lag_rad=phase_lag_rad, ramp_s=per), config=cfg)
            t = tr.log["t"]
            x = tr.log["link_pose"][:, :, 0].mean(axis=1)
            i0 = int(np.searchsorted(t, 2 * per))
            out.append({
                "clearance": kappa, "width_m": None if kappa is None else kappa * spec.diameter_m,
                "amplitude_rad": A, "speed_m_s": cycle_speed(t, x, per),
                "mean_wall_force_n": float(tr.log["wall_force"][i0:].sum(axis=1).mean()),
                "mean_strip_load_n": float(tr.log["pressure"][i0:].sum(axis=1).mean()),
            })
    return out


def energy_balance(*, duration_s: float = 4.0, clearance: float = 1.4, amplitude_rad: float = 0.3,
                   spec: SnakeSpec | None = None, options: dict | None = None) -> dict:
    """Work-energy check at the physics rate in the straight pipe.

    W_act = sum(qfrc_actuator . qvel) dt; the constraint (contact, friction, limit)
    forces dissipate D = -sum(qfrc_constraint . qvel) dt; the mechanical energy E is
    MuJoCo's kinetic + potential energy. Velocities are taken at the start of each
    step (the semi-implicit update uses forces from that state). ``options`` overrides
    fields of the model's ``mjOption`` (e.g. ``{"iterations": 4}``), to check a solver
    setting against the same balance.
    """
    spec = spec or SnakeSpec()
    rig = Rig(build_scene(SceneParams(fixture="straight", clearance=clearance), spec), sensor_noise=False)
    m, d = rig.model, rig.data
    for k, v in (options or {}).items():
        setattr(m.opt, k, v)
    m.opt.enableflags |= mujoco.mjtEnableBit.mjENBL_ENERGY
    mujoco.mj_forward(m, d)
    e0 = float(d.energy.sum())
    dt = m.opt.timestep
    w_act = w_con = w_pas = 0.0
    omega = 2 * math.pi * spec.gait.frequency_hz
    idx = np.arange(spec.n_joints)
    n = int(round(duration_s / dt))
    for k in range(n):
        t = k * dt
        d.ctrl[:] = min(1.0, t) * amplitude_rad * np.sin(omega * t + idx * spec.gait.phase_lag_rad)
        mujoco.mj_forward(m, d)
        v0 = d.qvel.copy()
        fa, fc, fp = d.qfrc_actuator.copy(), d.qfrc_constraint.copy(), d.qfrc_passive.copy()
        mujoco.mj_step(m, d)
        v = 0.5 * (v0 + d.qvel)
        w_act += float(fa @ v) * dt
        w_con += float(fc @ v) * dt
        w_pas += float(fp @ v) * dt
    mujoco.mj_forward(m, d)
    de = float(d.energy.sum()) - e0
    dissipated = -(w_con + w_pas)
    err = w_act - (dissipated + de)
    return {"actuator_work_j": w_act, "dissipated_j": dissipated, "delta_energy_j": de,
            "residual_j": err, "relative_error": abs(err) / max(abs(w_act), 1e-12)}
