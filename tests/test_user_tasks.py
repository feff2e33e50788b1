"""The design card's user tasks through the public API (README, "The four user tasks")."""

import gymnasium as gym
import numpy as np
import pytest

from snakeop.control.registry import CONTROLLERS, REGISTRY, make_controller
from snakeop.core.contract import Observation, SceneInfo
from snakeop.core.spec import SnakeSpec
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.serpenoid import SerpenoidParams

GAIT = SerpenoidParams(amplitude_rad=0.35, omega_rad_s=np.pi, phase_lag_rad=-1.5)
CHEAP = {"mpc_privileged": {"population": 4, "iterations": 1, "horizon_s": 0.5},
         "mpc_proprio": {"population": 4, "iterations": 1, "horizon_s": 0.5}}


# reference rows with a fixed gait of their own (fixed_open_space) take no nominal: tests/test_tuning.py
@pytest.mark.parametrize("name", [c for c in CONTROLLERS() if not REGISTRY[c].own_gait])
def test_every_controller_corrects_the_nominal_it_is_given(name):
    ctrl = make_controller(name, nominal=GAIT, **CHEAP.get(name, {}))
    scene = build_scene(SceneParams(fixture="straight", clearance=1.6, length_m=1.5))
    rig = Rig(scene, seed=0)
    obs = rig.reset(seed=0)
    if REGISTRY[name].privileged:  # the loop's order: the plant first, then the reset
        ctrl.attach(rig)
    ctrl.reset(SceneInfo(spec=scene.snake, privileged=scene if REGISTRY[name].privileged else None))
    assert ctrl.gait.params is GAIT and ctrl.info.nominal is GAIT
    for _ in range(3):
        cmd = ctrl.step(obs)
        rig.apply(cmd)
        obs = rig.observe()
    assert np.all(np.isfinite(cmd.q_target))


def test_the_fixed_baseline_follows_the_nominal_eq1():
    """With zero corrections and the ramp done, the fixed gait is Eq. 1 of the nominal."""
    sp = SnakeSpec()
    ctrl = make_controller("fixed", nominal=GAIT, supervisor=False, projection=False)
    ctrl.reset(SceneInfo(spec=sp))
    ctrl.gait.reset(start_amplitude_rad=None)  # start at the nominal amplitude

    z = np.zeros(sp.n_joints)
    obs = Observation(t=0.0, q=z, qd=z, current=z, accel=np.zeros((sp.n_links, 3)),
                      pressure=np.zeros(len(sp.strip_names)), module_ok=np.ones(sp.n_links, bool))
    for n in range(1, 41):
        q = ctrl.step(obs).q_target
    t = 40 * sp.control_period_s
    ref = GAIT.amplitude_rad * np.sin(GAIT.omega_rad_s * t + np.arange(sp.n_joints) * GAIT.phase_lag_rad)
    np.testing.assert_allclose(q, ref, rtol=0, atol=1e-12)  # sat() is exactly the identity below its knee


def test_the_gym_env_takes_the_nominal_and_runs_the_pipeline():
    env = gym.make("snakeop/SnakeConfined-v0", scene={"clearance": 1.6, "length_m": 1.5}, nominal=GAIT).unwrapped
    env.reset(seed=0)
    env.step(np.zeros(env.action_space.shape))
    assert env.pipeline.gait.params is GAIT
    assert env.pipeline.supervisor is not None and env.pipeline.projector is not None


def test_bad_nominal_is_a_clear_error():
    with pytest.raises(ValueError, match="nominal must be a SerpenoidParams"):
        make_controller("fixed", nominal={"amplitude_rad": 0.3})
