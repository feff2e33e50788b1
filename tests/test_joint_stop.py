"""A joint commanded past its range stops at the spec's limit (radians) in simulation."""

import numpy as np
import pytest

from snakeop.core.contract import Command
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.core.spec import SnakeSpec

SP = SnakeSpec()
# Transient overshoot allowed past the stop while a link slams into it at full servo
# torque (measured 0.043 rad for the head joint; MuJoCo's default soft limit gave 0.13 rad),
# and the steady-state band at the stop (measured within 0.005 rad).
OVERSHOOT_RAD = 0.06
STEADY_RAD = 0.01


def _drive(joint: int, sign: float, push_nm: float, ticks: int = 160) -> np.ndarray:
    rig = Rig(build_scene(SceneParams(walls=False), SP), sensor_noise=False)
    n = SP.n_joints
    q_t = np.zeros(n)
    q_t[joint] = sign * 2.0 * SP.joint_limit_rad  # twice the range: beyond what the stop allows
    k = np.full(n, SP.actuator.stiffness_nm_per_rad)
    c = np.full(n, SP.actuator.damping_nms_per_rad)
    # an external torque beyond the servo's target pushes on: only the joint stop holds it
    rig.data.qfrc_applied[rig.joint_dadr[joint]] = sign * push_nm
    q = []
    for _ in range(ticks):
        rig.apply(Command(q_t, k, c))
        q.append(rig.truth()["q"][joint])
    return np.asarray(q)


@pytest.mark.parametrize("joint,sign,push_frac", [(0, +1.0, 0.0), (7, +1.0, 0.8), (3, -1.0, 0.8)])
def test_joint_stops_at_the_specs_limit(joint, sign, push_frac):
    lim = SP.joint_limit_rad  # 1.2 rad: an MJCF range read as degrees would stop at 0.021 rad
    q = _drive(joint, sign, push_frac * SP.actuator.peak_torque_nm)
    assert np.max(np.abs(q)) <= lim + OVERSHOOT_RAD
    assert np.all(np.sign(q[-40:]) == sign)
    # it reaches the stop and rests there (the last half second)
    np.testing.assert_allclose(np.abs(q[-40:]), lim, atol=STEADY_RAD)
