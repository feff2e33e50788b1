"""Every controller through one conformance test, and the command bounds under any input."""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from snakeop.core.contract import Observation, SceneInfo
from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.control.registry import CONTROLLERS, is_privileged, make_controller
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.core.spec import SnakeSpec, SpecError

SPEC = SnakeSpec()
FAST = [c for c in CONTROLLERS() if not c.startswith("mpc")]  # MPCs have their own tests


def _bounds_ok(cmd, q_prev, spec=SPEC):
    a = spec.actuator
    rate = a.speed_limit_rad_s * spec.control_period_s
    q = cmd.q_target
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(cmd.stiffness)) and np.all(np.isfinite(cmd.damping))
    assert np.all(np.abs(q) <= spec.joint_limit_rad + 1e-9)
    assert np.all(np.abs(q - q_prev) <= rate + 1e-9)
    lo, hi = a.stiffness_range_nm_per_rad
    assert np.all((cmd.stiffness >= lo - 1e-12) & (cmd.stiffness <= hi + 1e-12))
    lo, hi = a.damping_range_nms_per_rad
    assert np.all((cmd.damping >= lo - 1e-12) & (cmd.damping <= hi + 1e-12))


@pytest.mark.parametrize("name", FAST)
def test_controller_conformance(name):
    def run(seed):
        rig = Rig(build_scene(SceneParams(fixture="elbow", clearance=1.2, seed=1)), seed=seed)
        return run_traversal(rig, make_controller(name), config=LoopConfig(time_limit_s=3.0), seed=seed)

    a, b = run(3), run(3)
    assert np.array_equal(a.log["q_cmd"], b.log["q_cmd"])  # same seed, same trajectory
    q = a.log["q_cmd"]
    rate = SPEC.actuator.speed_limit_rad_s * SPEC.control_period_s
    assert np.all(np.abs(np.diff(q, axis=0)) <= rate + 1e-9)
    assert np.all(np.isfinite(a.log["q"]))
    assert a.meta["controller"] == make_controller(name).name


def test_unknown_controller():
    with pytest.raises(SpecError, match="fixed"):
        make_controller("telepathy")


_floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
_special = st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -1e300, 0.0])


def _arr(n):
    """A channel: normal values, special values, all-missing, or a wrongly shaped / absent array."""
    vals = st.lists(st.one_of(st.floats(-3, 3), _special, _floats), min_size=n, max_size=n).map(np.array)
    return st.one_of(vals, st.just(np.full(n, np.nan)), st.just(np.zeros(0)), st.just(None))


_RIG: list = []


def _privileged_rig() -> Rig:
    if not _RIG:
        _RIG.append(Rig(build_scene(SceneParams(fixture="elbow", clearance=1.6, seed=1)), seed=0))
    return _RIG[0]


@pytest.mark.parametrize("name", FAST)
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.large_base_example])
@given(data=st.data())
def test_any_observation_gives_a_bounded_continuous_command(name, data):
    ctrl = make_controller(name)
    if is_privileged(name):  # a reference reads the scene and the plant (as the loop hands them)
        rig = _privileged_rig()
        ctrl.attach(rig)
        ctrl.reset(SceneInfo(spec=SPEC, privileged=rig.scene), seed=0)
    else:
        ctrl.reset(SceneInfo(spec=SPEC), seed=0)
    q_prev = np.zeros(SPEC.n_joints)
    for k in range(4):
        obs = Observation(
            t=k * SPEC.control_period_s if data.draw(st.booleans()) else data.draw(_floats),
            q=data.draw(_arr(15)), qd=data.draw(_arr(15)), current=data.draw(_arr(15)),
            accel=data.draw(_arr(48)), pressure=data.draw(_arr(16)),
            module_ok=np.array(data.draw(st.lists(st.booleans(), min_size=16, max_size=16))))
        cmd = ctrl.step(obs)
        _bounds_ok(cmd, q_prev)
        q_prev = cmd.q_target


def test_fixed_gait_succeeds_wide_and_jams_in_a_narrow_elbow():
    wide = run_traversal(Rig(build_scene(SceneParams(fixture="straight", clearance=4.0))), make_controller("fixed"),
                         config=LoopConfig(time_limit_s=30.0))
    assert wide.meta["outcome"] == "success"
    narrow = run_traversal(Rig(build_scene(SceneParams(fixture="elbow", clearance=1.1, friction=0.32))),
                           make_controller("fixed"), config=LoopConfig(time_limit_s=30.0))
    assert narrow.meta["outcome"] == "jam"
    assert narrow.log["head_s"][-1] < 0.05
