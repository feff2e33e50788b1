import copy

import numpy as np
import pytest
from _replay import replay_check

import snakeop.experiments.targets as targets_mod
from snakeop.dynamics.scene import build_scene
from snakeop.core.spec import SnakeSpec, SpecError
from snakeop.experiments.targets import TargetsConfig, generate_targets, sample_episode_scene
from snakeop.mpc_baselines.field_basis import FieldBasis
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


def test_generate_is_resumable_and_labels_are_checked(tmp_path, monkeypatch):
    # record every solve's state, scene and label, to replay them independently below
    solves = []
    real_solve = targets_mod.ShootingTeacher.solve

    def recording_solve(self, state, **kw):
        res = real_solve(self, state, **kw)
        solves.append((self.scene, copy.deepcopy(state), res.coefs.copy(), res.check))
        return res

    monkeypatch.setattr(targets_mod.ShootingTeacher, "solve", recording_solve)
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
    assert np.all(np.isfinite(a["target_u"]))
    # each solve's label, nominal and constant-amplitude baselines, replayed in a fresh rig
    # from the recorded state: the stored verdict and numbers are what MuJoCo says
    # (measured: within 0.5 mm over the 2 s check; both labels here are rejected, 9 and
    # 36 mm short of the best constant amplitude)
    assert len(solves) == 2
    tc = _cfg(1).teacher_config
    first = {}  # the first sample of each solve carries its label (later ones: following it)
    for i, u in enumerate(a["target_u"]):
        first.setdefault(u.tobytes(), i)
    assert len(first) == 2
    for scene, state, coefs, chk in solves:
        H = tc.check_factor * tc.horizon_s
        rep = replay_check(scene, state, coefs, H, tc.const_amp_grid)
        u = FieldBasis(n_coef=tc.n_coef).field(coefs, np.linspace(0, 1, 32)).astype(np.float32)
        i = first[u.tobytes()]
        assert a["accepted"][i] == (rep["label"] > max(rep["nominal"], rep["best_const"]))
        assert a["check_progress_label_m"][i] == pytest.approx(rep["label"], abs=3e-3)
        np.testing.assert_allclose(a["check_progress_baseline_m"][i], [rep["nominal"], rep["best_const"]], atol=3e-3)


def test_bad_config():
    with pytest.raises(SpecError, match="clearance_range"):
        TargetsConfig(clearance_range=(0.9, 1.2))
    with pytest.raises(SpecError, match="teacher"):
        TargetsConfig(teacher="oracle")
