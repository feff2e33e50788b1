"""RWR fine-tuning: the return-weighted target, paired branches from one snapshot, resumable collection."""

import numpy as np
import pytest
import torch

from snakeop.core.errors import SpecError
from snakeop.core.spec import SnakeSpec
from snakeop.experiments.finetune import FinetuneConfig, collect_rwr, rwr_target
from snakeop.experiments.targets import scale_config
from snakeop.operator.dataset import DatasetReader
from snakeop.operator.fields import Calibration
from snakeop.operator.model import OperatorConfig
from snakeop.operator.train import TrainConfig, train_operator

torch.set_num_threads(1)


def test_rwr_target_is_the_softmax_weighted_mean_of_the_clipped_fields():
    u0 = np.zeros((3, 4))
    u0[0] = 0.40  # ΔA near its 0.45 bound: the +0.1 offset is clipped there
    eps = np.array([[0, 0, 0], [0.1, 0.2, 0.0], [-0.1, -0.2, 0.5]])
    r = np.array([0.0, 0.01, -0.01])
    t, w = rwr_target(u0, eps, r, 0.005, (0.45, 1.2, 1.0))
    ref = np.exp([0.0, 2.0, -2.0])
    ref /= ref.sum()
    np.testing.assert_allclose(w, ref, rtol=1e-12)
    np.testing.assert_allclose(t[0], ref[0] * 0.40 + ref[1] * 0.45 + ref[2] * 0.30, rtol=1e-12)
    np.testing.assert_allclose(t[1], ref[1] * 0.2 - ref[2] * 0.2, rtol=1e-12)
    np.testing.assert_allclose(t[2], ref[2] * 0.5, rtol=1e-12)
    # a reference far better than every try: the target is the student's own field
    t2, w2 = rwr_target(u0, eps, np.array([0.1, 0.0, 0.0]), 0.005, (0.45, 1.2, 1.0))
    assert w2[0] > 1 - 1e-8
    np.testing.assert_allclose(t2, u0, atol=1e-8)
    with pytest.raises(ValueError):
        rwr_target(u0, eps[::-1], r, 0.005, (0.45, 1.2, 1.0))  # row 0 must be the reference


def test_config_rejects_bad_values():
    with pytest.raises(SpecError):
        FinetuneConfig(n_perturb=0)
    with pytest.raises(SpecError):
        FinetuneConfig(sigma=(0.1, -0.2, 0.0))
    with pytest.raises(SpecError):
        FinetuneConfig(beta_m=0.0)


def _tiny_checkpoint(tmp_path, spec):
    """A width-8 operator trained for one epoch on random windows (any student will do)."""
    from snakeop.operator.train import OperatorDataset

    cfg = OperatorConfig(window=20, width=8, n_modes=4, n_layers=1, temporal_width=8, temporal_dilations=(1,),
                         projection_width=8)
    rng = np.random.default_rng(0)
    n = 8
    ds = OperatorDataset(X=rng.standard_normal((n, cfg.n_channels, 32, 20)).astype(np.float32),
                         U=(0.1 * rng.standard_normal((n, 3, 32))).astype(np.float32),
                         context={"fixture_id": np.array(["straight", "rubble"] * 4), "scene_id": np.arange(n)})
    res = train_operator(ds, cfg, seed=0, out_dir=tmp_path / "ck", train=TrainConfig(epochs=1, split_by=("fixture_id",)),
                         spec=spec)
    Calibration.default(spec).save(res.checkpoint_dir / "calibration.json")
    return res.checkpoint_dir


def test_collection_probes_from_the_students_states_and_resumes(tmp_path):
    spec = SnakeSpec()
    ck = _tiny_checkpoint(tmp_path, spec)
    cfg = FinetuneConfig(n_episodes=1, probes_per_episode=2, n_perturb=2, segment_s=0.5, warmup_s=(0.3, 0.4),
                         energy_weight=0.0,
                         scenes=scale_config(window_ticks=20, fixtures=("straight",), clearance_range=(1.5, 1.6)))
    r = collect_rwr(tmp_path / "rwr", cfg, checkpoint=ck)
    assert r["new_probes"] == 2
    rd = DatasetReader(str(tmp_path / "rwr"))
    a = rd.arrays(["target_u", "check_progress_label_m", "check_progress_baseline_m", "ctx_time_s", "obs_t",
                   "on_policy", "solver_status"], accepted_only=False)
    # the episode goes on from each probe's reference branch: with no energy term the
    # reference returns add up to the episode's head progress since the first probe (had it
    # gone on from a perturbed branch, they would miss a whole 0.5 s segment, ~1 cm). Not
    # to the bit: after a snapshot restore `Rig.truth` reads the head where `mj_forward`
    # puts it, after a step where the step began (one 1/320 s physics step behind):
    # measured 0.07 mm a probe
    episode_progress = rd.chunks[0].meta["progress"]["head_progress_m"]
    assert a["check_progress_baseline_m"][:, 0].sum() == pytest.approx(episode_progress, abs=5e-4)
    assert np.all(np.abs(a["check_progress_label_m"]) < 0.1)  # physical: < 10 cm in 0.5 s
    assert np.all(np.abs(a["target_u"]) <= np.array([0.45, 1.2, 1.0])[None, :, None] + 1e-6)
    # the window precedes its probe; the second probe comes one segment after the first
    assert np.all(a["obs_t"].max(axis=1) < a["ctx_time_s"])
    assert a["ctx_time_s"][1] - a["ctx_time_s"][0] == pytest.approx(0.5, abs=1e-9)
    assert a["on_policy"].all() and set(a["solver_status"].tolist()) == {b"rwr"}
    again = collect_rwr(tmp_path / "rwr", cfg, checkpoint=ck)
    assert again["episodes_run"] == 0


def test_the_reference_branch_does_not_see_the_perturbed_ones(tmp_path):
    # the perturbed branches run first from the snapshot; the episode then continues from the
    # reference: its returns must not depend on how many perturbed branches ran before it
    from dataclasses import replace

    from snakeop.experiments.finetune import rwr_episode

    spec = SnakeSpec()
    ck = _tiny_checkpoint(tmp_path, spec)
    cfg = FinetuneConfig(n_episodes=1, probes_per_episode=2, n_perturb=1, segment_s=0.5, warmup_s=(0.3, 0.4),
                         scenes=scale_config(window_ticks=20, fixtures=("rubble",), clearance_range=(1.4, 1.5)))
    runs = [rwr_episode({"config": c, "episode": 0, "spec": spec.to_dict(), "checkpoint": str(ck)})
            for c in (cfg, replace(cfg, n_perturb=3))]
    ref = [[s["check_progress_baseline_m"][0] for s in r["samples"]] for r in runs]
    assert ref[0] == ref[1]  # bit-identical
    assert runs[0]["progress"] == runs[1]["progress"]


def test_cli_rejects_a_missing_checkpoint_in_one_line(tmp_path, capsys):
    from snakeop.cli import main

    assert main(["finetune", "--checkpoint", str(tmp_path / "nope"), "--data", str(tmp_path),
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is not an operator checkpoint" in err
    assert not (tmp_path / "o").exists()  # checked before any work
