"""State API: a snapshot mid-traversal continues bit for bit (rig and gait pipeline)."""

import numpy as np
import pytest

from snakeop.control.registry import make_controller
from snakeop.core.contract import SceneInfo
from snakeop.dynamics.disturbances import SensorNoise, YawImpulse
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene


def _run(rig, ctrl, obs, n):
    qs, cmds = [], []
    for _ in range(n):
        cmd = ctrl.step(obs)
        rig.apply(cmd)
        obs = rig.observe()
        qs.append(rig.data.qpos.copy())
        cmds.append(cmd.q_target.copy())
    return obs, np.array(qs), np.array(cmds)


@pytest.mark.parametrize("controller", ["fixed", "impedance"])
def test_rig_and_pipeline_state_round_trip_is_bit_identical(controller):
    scene = build_scene(SceneParams(fixture="straight", clearance=1.6, friction=0.45, length_m=1.5))
    rig = Rig(scene, seed=3, disturbances=(SensorNoise(), YawImpulse(start_s=0.9, end_s=1.0)))
    ctrl = make_controller(controller)
    obs = rig.reset(seed=3)
    ctrl.reset(SceneInfo(spec=scene.snake), seed=3)
    obs, _, _ = _run(rig, ctrl, obs, 60)  # 0.75 s: wave ramping in, projector warm
    rs, cs = rig.get_state(), ctrl.get_state()
    obs_a, q_a, c_a = _run(rig, ctrl, obs, 80)  # crosses the yaw impulse at 0.9 s
    rig.set_state(rs)
    ctrl.set_state(cs)
    obs_b, q_b, c_b = _run(rig, ctrl, obs, 80)
    np.testing.assert_array_equal(q_a, q_b)
    np.testing.assert_array_equal(c_a, c_b)
    np.testing.assert_array_equal(obs_a.current, obs_b.current)


def test_rig_state_restores_model_fields_changed_during_the_run():
    scene = build_scene(SceneParams(fixture="straight", clearance=1.6, friction=0.45, length_m=1.5))
    rig = Rig(scene, seed=0)
    rig.reset(seed=0)
    st = rig.get_state()
    rig.model.jnt_range[rig.joint_ids[3]] = (0.1, 0.1001)
    rig.model.actuator_forcerange[:, 1] = 0.01
    rig.set_state(st)
    np.testing.assert_array_equal(rig.model.jnt_range, st.model_fields["jnt_range"])
    np.testing.assert_array_equal(rig.model.actuator_forcerange, st.model_fields["actuator_forcerange"])
