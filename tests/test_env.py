import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import snakeop  # noqa: F401  (registers the environment)
from snakeop.control.nominal import open_space_nominal
from snakeop.experiments.env import ENV_ID, SnakeConfinedEnv
from snakeop.core.spec import SpecError


@pytest.mark.parametrize("mode", ["gait", "joint"])
def test_check_env(mode):
    env = gym.make(ENV_ID, action_mode=mode, scene={"fixture": "straight", "clearance": 1.4}).unwrapped
    check_env(env, skip_render_check=True)


def test_registered_and_deterministic():
    def rollout(seed):
        env = gym.make(ENV_ID, scene={"fixture": "rubble", "clearance": 1.2, "seed": 2})
        obs, _ = env.reset(seed=seed)
        acts = np.random.default_rng(0).uniform(-1, 1, (40, env.action_space.shape[0]))
        out = [obs["current"]]
        total = 0.0
        for a in acts:
            obs, r, term, trunc, info = env.step(a.astype(np.float32))
            out.append(obs["current"])
            total += r
        return np.array(out), total

    a, ra = rollout(7)
    b, rb = rollout(7)
    c, _ = rollout(8)
    assert np.array_equal(a, b) and ra == rb
    assert not np.array_equal(a, c)


def test_zero_gait_action_is_the_nominal_gait_and_progress_is_the_reward():
    env = SnakeConfinedEnv(scene={"walls": False, "length_m": 5.0}, nominal=open_space_nominal())
    env.reset(seed=0)
    total = 0.0
    for _ in range(400):
        _, r, term, trunc, info = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
        total += r
    assert info["head_s"] > 0.3  # the open-space gait moves head first on open ground
    assert total == pytest.approx(info["head_s"], abs=0.01)


def test_render_and_bad_arguments():
    env = SnakeConfinedEnv(render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    assert img.ndim == 3 and img.shape[2] == 3
    with pytest.raises(SpecError, match="action_mode"):
        SnakeConfinedEnv(action_mode="torque")
    with pytest.raises(SpecError, match="clearance"):
        SnakeConfinedEnv(scene={"clearance": 0.9})
