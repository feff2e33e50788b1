"""The teachers plan with the servo the pipeline deploys: Δk around the nominal's stiffness."""

import numpy as np
import pytest

from snakeop.control.nominal import shipped_nominal
from snakeop.control.registry import make_controller
from snakeop.core.contract import SceneInfo
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.mpc_baselines.field_basis import FieldBasis, FieldEvaluator, PlantState


def _state(scene, ctrl, n=40):
    rig = Rig(scene, seed=0, sensor_noise=False)
    obs = rig.reset(seed=0)
    ctrl.reset(SceneInfo(spec=scene.snake))
    for _ in range(n):
        rig.apply(ctrl.step(obs))
        obs = rig.observe()
    return PlantState.capture(rig, ctrl.gait, nominal_stiffness_nm_per_rad=ctrl.impedance.k0)


def test_field_evaluator_uses_the_nominal_stiffness_of_the_state():
    scene = build_scene(SceneParams(fixture="straight", clearance=1.6, length_m=1.0))
    nominal = shipped_nominal()
    ctrl = make_controller("fixed")
    state = _state(scene, ctrl)
    assert state.nominal_stiffness_nm_per_rad == pytest.approx(nominal.stiffness_nm_per_rad)
    ev = FieldEvaluator(scene, basis=FieldBasis(), max_batch=1)
    ev.evaluate(state, np.zeros((1, 3, FieldBasis().n_coef)), horizon_s=0.1)
    lo, hi = scene.snake.actuator.stiffness_range_nm_per_rad
    # zero Δk field: the candidate's servos run at the nominal stiffness, as the pipeline's do
    np.testing.assert_allclose(ev.models[0].actuator_gainprm[:, 0], np.clip(nominal.stiffness_nm_per_rad, lo, hi))
    k_pipe, _ = ctrl.impedance.gains(np.zeros(scene.snake.n_joints))
    np.testing.assert_allclose(ev.models[0].actuator_gainprm[:, 0], k_pipe)


def test_impedance_map_around_a_nominal_stiffness_keeps_the_spec_damping_ratio():
    import math

    from snakeop.core.spec import SnakeSpec
    from snakeop.serpenoid import ImpedanceMap

    sp = SnakeSpec()
    base, stiff = ImpedanceMap(sp), ImpedanceMap(sp, nominal_stiffness_nm_per_rad=20.0)
    assert stiff.k0 == 20.0 and stiff.damping_ratio == base.damping_ratio
    k, c = stiff.gains(np.zeros(sp.n_joints))
    np.testing.assert_allclose(k, 20.0)
    # c = 2 ζ sqrt(k J), clipped to the damping range, with the spec's ζ
    want = np.clip(2 * base.damping_ratio * math.sqrt(20.0 * base.inertia_kgm2), *base.c_range)
    np.testing.assert_allclose(c, want)
    with pytest.raises(ValueError, match="nominal_stiffness_nm_per_rad"):
        ImpedanceMap(sp, nominal_stiffness_nm_per_rad=10 * sp.actuator.stiffness_range_nm_per_rad[1])
