import numpy as np
import pytest

from snakeop.dynamics.scene import build_scene
from snakeop.core.spec import SnakeSpec, SpecError
from snakeop.experiments.targets import TargetsConfig, generate_targets, sample_episode_scene
from snakeop.mpc_baselines.teacher import TeacherConfig
from snakeop.operator.dataset import DatasetReader


def _cfg(n):
    return TargetsConfig(n_episodes=n, solves_per_episode=1, follow_prob=1.0, window_stride_ticks=40,
                         warmup_s=(1.0, 1.2), fixtures=("straight", "rubble"),
                         teacher_config=TeacherConfig(horizon_s=1.0, skip_s=0.25, population=4, iterations=1))


def test_episode_scenes_are_seeded_and_feasible():
    spec = SnakeSpec()
    a = [sample_episode_scene(_cfg(4), k, spec) for k in range(4)]
    b = [sample_episode_scene(_cfg(4), k, spec) for k in range(4)]
    assert a == b
    assert len({p.seed for p, _ in a}) == 4
    for p, _ in a:
        build_scene(p, spec)
        assert 1.1 <= p.clearance <= 1.8


def test_generate_is_resumable_and_labels_are_checked(tmp_path):
    out = tmp_path / "ds"
    r1 = generate_targets(str(out), _cfg(1), workers=1)
    assert r1["episodes_run"] == 1 and r1["new_samples"] >= 1
    r2 = generate_targets(str(out), _cfg(2), workers=1)  # extends: only episode 1 runs
    assert r2["episodes_done_before"] == 1 and r2["episodes_run"] == 1
    r3 = generate_targets(str(out), _cfg(2), workers=1)
    assert r3["episodes_run"] == 0 and r3["new_samples"] == 0
    rd = DatasetReader(str(out))
    a = rd.arrays(["target_u", "obs_q", "accepted", "check_progress_label_m", "check_progress_baseline_m",
                   "solver_status"], accepted_only=False)
    n = rd.n_samples
    assert n == r1["new_samples"] + r2["new_samples"]
    assert a["target_u"].shape == (n, 3, 32) and a["obs_q"].shape == (n, 20, 15)
    acc = a["check_progress_label_m"] > a["check_progress_baseline_m"].max(axis=1)
    np.testing.assert_array_equal(a["accepted"], acc)
    assert np.all(np.isfinite(a["target_u"]))


def test_bad_config():
    with pytest.raises(SpecError, match="clearance_range"):
        TargetsConfig(clearance_range=(0.9, 1.2))
    with pytest.raises(SpecError, match="teacher"):
        TargetsConfig(teacher="oracle")
