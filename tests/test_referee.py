"""One referee: the loop, the Gym env's termination and the metrics agree on every log."""

import gymnasium as gym
import numpy as np
import pytest

from snakeop.analysis.metrics import traversal_outcome
from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.control.referee import Referee, RefereeConfig, judge
from snakeop.control.registry import make_controller
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene

DT = 0.0125
CFG = RefereeConfig(time_limit_s=10.0, jam_window_s=2.0, jam_eps_m=0.02)


def _series(fn, n):
    t = (np.arange(n) + 1) * DT
    return t, fn(t)


def test_jam_is_judged_on_best_progress_not_net_progress():
    # advance 5 cm/s for 4 s, then oscillate ±3 cm around the best point: no new best -> jam
    t, s = _series(lambda t: np.where(t < 4, 0.05 * t, 0.2 - 0.03 + 0.03 * np.cos(2 * np.pi * (t - 4))), 800)
    verdict, k = judge(s, exit_s=1.0, dt=DT, config=CFG)
    assert verdict == "jam"
    # independent reference: first tick n >= win where max(s[:n+1]) - max(s[:n-win+1]) < eps
    win = int(round(CFG.jam_window_s / DT))
    best = np.maximum.accumulate(s)
    ref = next(n for n in range(win, s.size) if best[n] - best[n - win] < CFG.jam_eps_m)
    assert k == ref


def test_success_abort_timeout_and_first_event_wins():
    _, s = _series(lambda t: 0.2 * t, 800)  # 1 m exit reached at t = 5 s
    assert judge(s, exit_s=1.0, dt=DT, config=CFG) == ("success", int(round(5.0 / DT)) - 1)
    assert judge(s, exit_s=1.0, dt=DT, config=CFG, abort_tick=10)[0] == "abort"
    _, slow = _series(lambda t: 0.011 * t * 2, 800)  # 2.2 cm / 2 s: never a jam, never the exit
    assert judge(slow, exit_s=1.0, dt=DT, config=CFG) == ("timeout", 799)
    ref = Referee(CFG, exit_s=1.0, dt=DT)
    for v in s[:400]:
        ref.update(v)
    assert ref.verdict == "success"
    assert ref.update(-5.0) == "success"  # decided: later events change nothing


def test_referee_rejects_bad_settings():
    with pytest.raises(ValueError, match="jam_window_s"):
        RefereeConfig(jam_window_s=0.0)
    with pytest.raises(ValueError, match="time_limit_s"):
        RefereeConfig(time_limit_s=float("nan"))


def test_loop_env_and_metrics_agree_on_the_same_run():
    # the open-space default wave in a tight pipe backs up: a jam well inside the limit
    params = SceneParams(fixture="straight", clearance=1.4, friction=0.45, length_m=1.5)
    loop = LoopConfig(time_limit_s=12.0, jam_window_s=3.0, jam_eps_m=0.02)
    tr = run_traversal(Rig(build_scene(params), seed=5), make_controller("fixed"), config=loop, seed=5)
    env = gym.make("snakeop/SnakeConfined-v0", scene=params, time_limit_s=12.0, jam_window_s=3.0,
                   jam_eps_m=0.02).unwrapped
    env.reset(seed=5)
    zero = np.zeros(env.action_space.shape)
    n = 0
    while True:
        _, _, term, trunc, info = env.step(zero)
        n += 1
        if term or trunc:
            break
    out = traversal_outcome(tr.log, tr.meta)
    assert tr.meta["outcome"] == info["outcome"]
    assert n == tr.log["t"].size  # same decisive tick
    np.testing.assert_allclose(info["head_s"], tr.log["head_s"][-1], rtol=0, atol=1e-12)
    expected_mode = {"success": "", "jam": "jam", "timeout": "low_traction"}[tr.meta["outcome"]]
    assert out.success == (tr.meta["outcome"] == "success") and out.failure_mode == expected_mode
