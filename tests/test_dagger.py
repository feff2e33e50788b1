"""The DAgger loop: pre-label training pairs, marked label-executing windows, the student driving."""

import numpy as np
import torch

import snakeop.experiments.targets as targets_mod
from snakeop.core.spec import SnakeSpec
from snakeop.experiments.dagger import run_dagger
from snakeop.experiments.targets import BEHAVIOUR_LABEL, BEHAVIOUR_STUDENT, TargetsConfig
from snakeop.mpc_baselines.teacher import TeacherConfig
from snakeop.operator.dataset import DatasetReader
from snakeop.operator.fields import Calibration
from snakeop.operator.from_targets import load_training_set
from snakeop.operator.model import OperatorConfig
from snakeop.operator.train import TrainConfig, train_operator

torch.set_num_threads(1)
TINY = OperatorConfig(n_s=32, window=20, width=8, n_modes=4, n_layers=1, temporal_width=8, temporal_dilations=(1,),
                      projection_width=8)


def test_two_rounds_pairs_are_pre_label_windows_and_the_student_drives(tmp_path, monkeypatch):
    spec = SnakeSpec()
    built = []
    real_make = targets_mod.make_controller

    def recording_make(name, spec_, **kw):
        ctrl = real_make(name, spec_, **kw)
        built.append((name, kw, ctrl))
        return ctrl

    monkeypatch.setattr(targets_mod, "make_controller", recording_make)
    # labels unchecked (no MuJoCo verdict: every label may be followed), so that round 0
    # exercises the label-executing windows whatever this tiny teacher finds
    real_solve = targets_mod.ShootingTeacher.solve
    monkeypatch.setattr(targets_mod.ShootingTeacher, "solve", lambda self, st, **kw: real_solve(self, st, check=False))
    trained = []

    def trainer(data, out, seed):
        ds = load_training_set(data, spec, Calibration.default(spec), accepted_only=False)
        trained.append(len(ds))
        res = train_operator(ds, TINY, seed=seed, out_dir=out, train=TrainConfig(epochs=1), spec=spec)
        return res.checkpoint_dir

    cfg = TargetsConfig(n_episodes=2, solves_per_episode=1, follow_prob=1.0, window_stride_ticks=20,
                        warmup_s=(0.6, 0.7), fixtures=("straight",), clearance_range=(1.5, 1.7),
                        teacher_config=TeacherConfig(horizon_s=0.5, skip_s=0.1, population=4, iterations=1))
    rep = run_dagger(tmp_path / "dg", cfg, rounds=2, trainer=trainer)["rounds"]
    r0, r1 = (DatasetReader(str(tmp_path / "dg" / f"round{r}" / "data")) for r in (0, 1))
    keys = ["executing_label", "label_id", "on_policy", "behaviour", "obs_t", "ctx_time_s", "target_u", "accepted"]
    a0, a1 = (r.arrays(keys, accepted_only=False) for r in (r0, r1))
    # round 0: one fresh pair per solve (2), then the followed label's windows (0.5 s / 20 ticks
    # = 2 per label), marked and sharing the fresh pair's label
    fresh0 = ~a0["executing_label"]
    assert fresh0.sum() == 2
    n_acc = 2
    assert a0["executing_label"].sum() == 2 * n_acc
    assert np.all(a0["behaviour"][a0["executing_label"]] == BEHAVIOUR_LABEL)
    for i in np.flatnonzero(a0["executing_label"]):
        j = np.flatnonzero(fresh0 & (a0["label_id"] == a0["label_id"][i]))
        assert len(j) == 1 and np.array_equal(a0["target_u"][i], a0["target_u"][j[0]])
        assert a0["obs_t"][i, -1] > a0["ctx_time_s"][j[0]]  # recorded after the solve tick
    # the pairs: every tick of a fresh window precedes its solve (the label has not acted)
    for a in (a0, a1):
        f = ~a["executing_label"]
        assert np.all(a["obs_t"][f].max(axis=1) < a["ctx_time_s"][f])
    # round 1: the student (round 0's checkpoint) drives the deployed pipeline; pure DAgger
    # (dagger_beta = 0) follows no label, so every window is fresh and on-policy
    assert [b[0] for b in built] == ["gano", "gano"]
    assert all(str(b[1]["checkpoint"]).endswith("round0/train/operator") for b in built)
    assert all(b[2].supervisor is not None and b[2].projector is not None for b in built)
    assert not a1["executing_label"].any() and np.all(a1["behaviour"] == BEHAVIOUR_STUDENT)
    # on-policy fraction: 0 windows of 2 + 4 in round 0, 2 of 2 in round 1
    assert rep[0]["on_policy_fraction"] == 0.0 and rep[0]["n_windows"] == 2 + 2 * n_acc
    assert rep[1]["on_policy_fraction"] == 1.0 and rep[1]["n_windows"] == 2
    assert rep[1]["student"] == "round0/train/operator"
    # the loader trains on fresh states only: 2 pairs after round 0, 4 after round 1
    assert trained == [2, 4]
    assert all(np.isfinite(r["progress_m_s"]) for r in rep)
    # resumable: done rounds are neither collected nor trained again
    again = run_dagger(tmp_path / "dg", cfg, rounds=2, trainer=trainer)["rounds"]
    assert trained == [2, 4] and again == rep
