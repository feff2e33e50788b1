"""Independent MuJoCo replay of a correction field, for checking teacher labels in tests.

Deliberately shares no code with `snakeop.mpc_baselines.field_basis.FieldEvaluator` or
`check_label`: a fresh `Rig` is set to the captured MuJoCo state, the field is evaluated
at the joints with numpy's Legendre series, the gait is stepped tick by tick and sent
through `Rig.apply`, and progress is read from `Rig.truth` (the head tip's centreline
coordinate).
"""

from __future__ import annotations

import copy

import mujoco
import numpy as np

from snakeop.control.fixed import fixed_serpenoid
from snakeop.core.contract import Command, SceneInfo
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.mpc_baselines.field_basis import PlantState
from snakeop.serpenoid import ImpedanceMap

SCALE = (0.3, 0.8, 1.0)  # FieldBasis' default physical size of a unit coefficient per channel


def replay_progress(scene, state, coefs, horizon_s: float, *, motor=None, travel_offsets=None) -> float:
    """Head progress (m) of coefficients (3, n_coef) applied open loop from a `PlantState`
    (``travel_offsets``: a travelling-offset target (rad, per joint) held every tick)."""
    sp = scene.snake
    coefs = np.asarray(coefs, dtype=float)
    x = 2.0 * np.asarray(sp.joint_s) - 1.0
    corr = np.stack([np.polynomial.legendre.legval(x, coefs[ch]) * SCALE[ch] for ch in range(3)])
    r = Rig(scene, sensor_noise=False)
    mujoco.mj_setState(r.model, r.data, np.asarray(state.mj_state), mujoco.mjtState.mjSTATE_FULLPHYSICS)
    if state.warmstart is not None:
        r.data.qacc_warmstart[:] = state.warmstart
    if motor is not None:
        r.motor = copy.deepcopy(motor)  # the same (barely warmed) drives
    mujoco.mj_forward(r.model, r.data)
    g = copy.deepcopy(state.gait)
    # Δk is around the nominal gait's stiffness the state was captured with
    k, c = ImpedanceMap(sp, nominal_stiffness_nm_per_rad=state.nominal_stiffness_nm_per_rad).gains(corr[2])
    s0 = r.truth()["head_s"]
    for _ in range(int(round(horizon_s / sp.control_period_s))):
        r.apply(Command(g.step(sp.control_period_s, corr[0], corr[1], travel_offsets=travel_offsets), k, c))
    return float(r.truth()["head_s"] - s0)


def replay_check(scene, state, coefs, horizon_s: float, const_amp_grid, *, motor=None) -> dict:
    """Progress of the label, the nominal gait and each uniform ΔA of the grid."""
    n = np.asarray(coefs).shape[-1]
    label = replay_progress(scene, state, coefs, horizon_s, motor=motor)
    nominal = replay_progress(scene, state, np.zeros((3, n)), horizon_s, motor=motor)
    const = []
    for a in const_amp_grid:
        C = np.zeros((3, n))
        C[0, 0] = a  # a uniform ΔA (P_0 = 1), no phase or impedance change
        const.append(replay_progress(scene, state, C, horizon_s, motor=motor))
    return {"label": label, "nominal": nominal, "best_const": max(const), "const": const}


def settled_state(fixture: str, kappa: float, ticks: int = 240):
    """The shipped fixed gait for ``ticks`` control ticks (3 s) in a 2 m passage, no sensor
    noise, then a `PlantState` capture: (scene, state)."""
    scene = build_scene(SceneParams(fixture=fixture, clearance=kappa, length_m=2.0))
    rig = Rig(scene, sensor_noise=False)
    ctrl = fixed_serpenoid(supervisor=False, projection=False)
    ctrl.reset(SceneInfo(spec=scene.snake))
    obs = rig.observe()
    for _ in range(ticks):
        rig.apply(ctrl.step(obs))
        obs = rig.observe()
    return scene, PlantState.capture(rig, ctrl.gait, nominal_stiffness_nm_per_rad=ctrl.impedance.k0)
