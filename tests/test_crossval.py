"""Grouped cross-validation: the fold deal, the cluster bootstrap against its analytic
standard error, the per-sample fit against the training loss, and a whole run on a
small written dataset (test groups never trained on, trivial predictors by hand, resume,
bad input on one line)."""

import json

import numpy as np
import pytest
import torch

from snakeop.analysis.stats import cluster_bootstrap
from snakeop.cli import main
from snakeop.core.errors import SpecError
from snakeop.core.spec import SnakeSpec
from snakeop.experiments.crossval import assign_folds, cross_validate
from snakeop.experiments.targets import scale_config, targets_schema
from snakeop.operator.checkpoint import load_checkpoint
from snakeop.operator.dataset import DatasetReader, DatasetWriter
from snakeop.operator.train import TrainConfig, composite_loss, per_sample_fit

SPEC = SnakeSpec()


def test_assign_folds_deals_every_group_once_and_balances_the_labels():
    rng = np.random.default_rng(3)
    weights = {f"g{i}": float(w) for i, w in enumerate(rng.integers(5, 90, size=13))}
    folds = assign_folds(weights, 4, seed=7)
    flat = [g for f in folds for g in f]
    assert sorted(flat) == sorted(weights) and len(flat) == len(set(flat))
    loads = [sum(weights[g] for g in f) for f in folds]
    # the greedy deal (heaviest first into the lightest fold) ends within one group of balance
    assert max(loads) - min(loads) <= max(weights.values())
    assert assign_folds(weights, 4, seed=7) == folds
    with pytest.raises(SpecError, match="5 folds need at least 5 geometry groups"):
        assign_folds({"a": 1, "b": 2, "c": 3, "d": 4}, 5, seed=0)


def test_cluster_bootstrap_matches_the_analytic_standard_error_of_cluster_means():
    rng = np.random.default_rng(0)
    n_c, size = 60, 5
    effect = rng.normal(0.0, 1.0, n_c)
    a = np.repeat(effect, size) + rng.normal(0.0, 0.3, n_c * size) + 2.0
    b = np.full_like(a, 2.0)
    cl = np.repeat(np.arange(n_c), size)
    r = cluster_bootstrap(a, b, cl, n_boot=20000, seed=1)
    assert r["a"] == pytest.approx(a.mean()) and r["diff"] == pytest.approx(a.mean() - 2.0)
    assert r["ratio"] == pytest.approx(a.mean() / 2.0) and (r["n_samples"], r["n_clusters"]) == (300, 60)
    # equal clusters: a resampled mean is the mean of n_c resampled cluster means, whose
    # variance is the clusters' population variance / n_c
    m = a.reshape(n_c, size).mean(axis=1)
    se = np.sqrt(m.var() / n_c)
    assert (r["diff_hi"] - r["diff_lo"]) / (2 * 1.96) == pytest.approx(se, rel=0.08)
    assert r["ratio_lo"] < r["ratio"] < r["ratio_hi"]
    # the same samples taken as independent: an interval narrower by about √size (the
    # within-cluster noise is small), which is what treating windows as independent would claim
    r1 = cluster_bootstrap(a, b, np.arange(a.size), n_boot=20000, seed=1)
    assert (r1["diff_hi"] - r1["diff_lo"]) < 0.6 * (r["diff_hi"] - r["diff_lo"])
    # weights: a zero-weight cluster changes nothing
    w = np.ones_like(a)
    w[cl == 0] = 0.0
    rw = cluster_bootstrap(a, b, cl, weights=w, n_boot=200, seed=1)
    assert rw["a"] == pytest.approx(a[cl != 0].mean())
    with pytest.raises(ValueError, match="finite"):
        cluster_bootstrap([1.0, np.nan], [0.0, 0.0], [0, 1])
    with pytest.raises(ValueError, match="one value per sample"):
        cluster_bootstrap([1.0, 2.0], [0.0], [0, 1])


def test_per_sample_fit_is_the_training_losss_fit_term():
    g = torch.Generator().manual_seed(0)
    u, t = torch.randn(7, 3, 9, generator=g), torch.randn(7, 3, 9, generator=g)
    bounds = torch.tensor([0.3, 0.8, 0.5])
    mask = (torch.rand(7, 3, generator=g) > 0.3).float()
    mask[2] = 0.0  # a sample with nothing labelled
    w = torch.rand(7, generator=g)
    _, terms = composite_loss(u, t, bounds, ds=0.1, tc=TrainConfig(), weights=w, mask=mask, surrogates={})
    per = per_sample_fit(u.numpy(), t.numpy(), bounds.numpy(), mask.numpy())
    assert per[2] == 0.0
    assert float((per * w.numpy()).sum() / w.numpy().sum()) == pytest.approx(terms["fit"], rel=1e-5)


# ---------------------------------------------------------------------------------
# A whole run on a small dataset: 4 geometry groups (straight, elbow × κ bands 1 and 2),
# 3 scenes each, 3 windows a scene; ΔA grows with κ, so the predictors differ.

def _chunk(schema, rng, *, fixture, kappa, scene, n=3):
    out = {}
    for f in schema.fields:
        shape = (n, *f.shape)
        out[f.name] = (np.zeros(shape, bool) if f.dtype == "bool" else
                       np.array([b""] * n, dtype=f.dtype) if f.dtype.startswith("S") else np.zeros(shape, f.dtype))
    t = np.arange(96) / 80.0
    out["obs_t"][:] = t
    out["obs_q"][:] = (0.3 * np.sin(2 * np.pi * 0.5 * t[:, None] + 0.6 * np.arange(15)) +
                       rng.normal(0, 0.02, (n, 96, 15)))
    out["obs_qd"][:] = rng.normal(0, 0.1, (n, 96, 15))
    out["obs_current"][:] = rng.normal(0, 0.1, (n, 96, 15))
    out["obs_pressure"][:] = np.abs(rng.normal(0, 0.5, (n, 96, 16)))
    out["obs_accel"][..., 2] = 9.81
    out["obs_module_ok"][:] = True
    out["ctx_fixture"] = np.array([fixture.encode()] * n)
    out["ctx_clearance"][:] = kappa
    out["ctx_friction"][:] = 0.4
    out["ctx_scene_hash"] = np.array([scene.encode()] * n)
    out["target_u"][:, 0] = 0.2 * (kappa - 1.4) + rng.normal(0, 0.01, (n, 1))
    out["target_u"][:, 1] = 0.1 + rng.normal(0, 0.02, (n, 1))
    out["accepted"][:] = True
    out["label_id"][:] = np.arange(n)
    return out


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    path = tmp_path_factory.mktemp("cv") / "data"
    cfg = scale_config()
    schema = targets_schema(SPEC, cfg)
    rng = np.random.default_rng(5)
    k = 0
    with DatasetWriter(path, schema=schema, spec=SPEC.to_dict(), config=cfg.manifest_config(),
                       code_version="test") as w:
        for fixture in ("straight", "elbow"):
            for kappas in ((1.25, 1.3, 1.35), (1.45, 1.5, 1.55)):
                for kappa in kappas:
                    w.write_chunk(k, _chunk(schema, rng, fixture=fixture, kappa=kappa, scene=f"s{k:02d}"))
                    k += 1
    return path


def test_crossval_never_trains_on_a_test_group_and_scores_the_trivial_predictors_exactly(tiny_data, tmp_path):
    out = tmp_path / "run"
    kw = dict(folds=2, seed=1, width=24, epochs=1, patience=1, workers=1, n_boot=200)
    s = cross_validate([tiny_data], out, **kw)
    plan = json.loads((out / "folds.json").read_text())
    assert sorted(g for f in plan["folds"] for g in f) == ["elbow:1", "elbow:2", "straight:1", "straight:2"]
    assert s["n_labels"] == 36 and s["n_test_windows"] == 36 and s["n_test_groups"] == 4
    for fold, test in enumerate(plan["folds"]):
        for kind in ("operator", "recurrent"):
            extra = load_checkpoint(out / f"fold_{fold}" / kind, spec=SPEC).meta["extra"]
            assert extra["data"]["excluded_groups"] == sorted(test)
            assert extra["data"]["n_labels"] == 36 - 9 * len(test)
            assert not set(extra["val_groups"]) & set(test)
    # the zero and constant-mean predictors by hand, from the labels read back: the other fold's mean label
    a = DatasetReader(str(tiny_data)).arrays(["target_u", "ctx_fixture", "ctx_clearance"])
    labels = a["target_u"].astype(np.float64)
    groups = np.array([f"{f.decode()}:{1 if k < 1.4 else 2}" for f, k in zip(a["ctx_fixture"], a["ctx_clearance"])])
    b = load_checkpoint(out / "fold_0" / "operator", spec=SPEC).model.bounds.numpy().reshape(1, 3, 1)
    sc = [np.load(out / f"fold_{i}" / "scores.npz") for i in range(2)]
    for i, test in enumerate(plan["folds"]):
        te = np.isin(groups, test)
        mean = labels[~te].mean(axis=0)
        assert np.allclose(sc[i]["operator/constant_mean"], (((mean[None] - labels[te]) / b) ** 2).mean(axis=(1, 2)),
                           rtol=1e-5)
        assert np.allclose(sc[i]["operator/zero"], ((labels[te] / b) ** 2).mean(axis=(1, 2)), rtol=1e-5)
        assert list(sc[i]["group"]) == list(groups[te])
    for g, row in s["operator"]["per_group"].items():  # each group's fit, by hand from its windows
        fold = next(i for i, t in enumerate(plan["folds"]) if g in t)
        mine = sc[fold]["group"] == g
        assert row["weight"] == 9 and row["zero"] == pytest.approx(sc[fold]["operator/zero"][mine].mean())
    pooled = np.concatenate([x["operator/constant_mean"] for x in sc]).mean()
    assert s["operator"]["fit"]["constant_mean"] == pytest.approx(pooled)
    assert s["operator"]["paired"]["nearest_kappa"]["geometry_groups"]["n_clusters"] == 4
    assert s["operator"]["paired"]["nearest_kappa"]["scenes"]["n_clusters"] == 12
    assert all(r["code_version"] == s["code_version"] for r in s["fold_runs"])  # each fold records its code
    # each fold's training fit, read back from its own log
    for i, ft in enumerate(s["fold_training"]):
        with open(out / f"fold_{i}" / "train_log_recurrent.csv") as fh:
            last = fh.read().strip().splitlines()[-1].split(",")
        assert ft["recurrent"]["epochs"] == 1 and ft["recurrent"]["best_epoch"] == 1
        assert ft["recurrent"]["train_fit_last"] == pytest.approx(float(last[2]))
    assert s["operator"]["train_fit_last_mean"] == pytest.approx(
        np.mean([ft["operator"]["train_fit_last"] for ft in s["fold_training"]]))

    # resume: the finished folds are not trained again, the summary is the same
    ck_file = out / "fold_0" / "operator" / "weights.safetensors"
    stamp = ck_file.stat().st_mtime_ns
    again = cross_validate([tiny_data], out, **kw)
    assert ck_file.stat().st_mtime_ns == stamp
    assert again["operator"]["fit"] == s["operator"]["fit"]
    with pytest.raises(SpecError, match="another plan"):
        cross_validate([tiny_data], out, **(kw | {"epochs": 2}))
    (out / "fold_1" / "scores.npz").write_bytes(b"not a zip")
    with pytest.raises(SpecError, match="fold_1/scores.npz: not a readable fold score file"):
        cross_validate([tiny_data], out, **kw)


def test_crossval_cli_bad_input_is_one_line_before_any_work(tmp_path, capsys):
    assert main(["crossval", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "o")]) == 2
    assert "--data" in capsys.readouterr().err and not (tmp_path / "o").exists()
    (tmp_path / "d").mkdir()
    assert main(["crossval", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "o"), "--folds", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--folds must be ≥ 2" in err
    (tmp_path / "f").write_text("")
    assert main(["crossval", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "f" / "o")]) == 2
    assert "--out" in capsys.readouterr().err
    assert main(["crossval", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "o2")]) == 2
    assert "not a snakeop dataset" in capsys.readouterr().err
    for lr, needle in (("x", "--lr must be a comma-separated list"), ("2e-3,0", "learning rates must lie in (0, 10]")):
        assert main(["crossval", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "o3"), "--lr", lr]) == 2
        assert needle in capsys.readouterr().err and not (tmp_path / "o3").exists()


def test_train_from_datasets_refuses_an_excluded_group_the_data_lacks(tiny_data, tmp_path):
    from snakeop.operator.workflow import train_from_datasets

    with pytest.raises(SpecError, match=r"exclude_groups \['tray:1'\] do not occur"):
        train_from_datasets([tiny_data], tmp_path / "o", epochs=1, exclude_groups=["tray:1"])
    with pytest.raises(SpecError, match="leave no sample"):
        train_from_datasets([tiny_data], tmp_path / "o", epochs=1,
                            exclude_groups=["straight:1", "straight:2", "elbow:1", "elbow:2"])


def test_crossval_chooses_each_students_learning_rate_on_its_inner_validation_alone(tiny_data, tmp_path):
    out = tmp_path / "run"
    s = cross_validate([tiny_data], out, folds=2, seed=1, width=24, epochs=2, patience=2, workers=1, n_boot=50,
                       lrs=[2e-3, 1e-7])
    for i, run in enumerate(s["fold_runs"]):
        sc = np.load(out / f"fold_{i}" / "scores.npz")
        for kind in ("operator", "recurrent"):
            inner = [json.loads((out / f"fold_{i}" / f"lr_{j}" / "train_summary.json").read_text())[kind]["best_val"]
                     for j in range(2)]
            j = int(np.argmin(inner))
            assert run["chosen_lr"][kind] == [2e-3, 1e-7][j] and run["inner_val"][kind] == pytest.approx(inner)
            assert np.array_equal(sc[f"{kind}/{kind}"], sc[f"{kind}/lr_{j}"])
    assert set(s["operator"]["fit_per_lr"]) == {"lr_0", "lr_1"}
    assert json.loads((out / "folds.json").read_text())["lrs"] == [2e-3, 1e-7]
    with pytest.raises(SpecError, match="learning rates must be in"):
        cross_validate([tiny_data], tmp_path / "o", folds=2, lrs=[0.0])


def test_crossval_trains_the_encoder_it_is_asked_for_and_records_it(tiny_data, tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["crossval", "--data", str(tiny_data), "--out", str(out), "--folds", "2", "--seed", "1", "--width", "24",
            "--epochs", "1", "--patience", "1", "--n-boot", "50", "--no-recurrent", "--temporal-width", "8",
            "--temporal-kernel", "5", "--clearance-head"]
    assert main(argv) == 0
    assert json.loads(capsys.readouterr().out)["n_test_windows"] == 36
    # the command recorded is the one run, whatever the process's own argv (here pytest's)
    assert json.loads((out / "crossval.json").read_text())["command"] == "snakeop " + " ".join(argv)
    plan = json.loads((out / "folds.json").read_text())
    for fold, test in enumerate(plan["folds"]):  # the head's every-window load is filtered too
        extra = load_checkpoint(out / f"fold_{fold}" / "operator", spec=SPEC).meta["extra"]
        assert extra["data"]["clearance_head"]["n_windows"] == 36 - 9 * len(test)
        assert extra["data"]["excluded_groups"] == sorted(test)
    cfg = load_checkpoint(out / "fold_0" / "operator", spec=SPEC).config
    assert (cfg.temporal_width, cfg.temporal_kernel) == (8, 5) and cfg.clearance_head
    assert cfg.temporal_dilations == (1, 2, 4, 8, 8) and cfg.receptive_field == 93  # spans the 96-tick window
    assert json.loads((out / "folds.json").read_text())["temporal"] == {"width": 8, "kernel": 5}
    assert not (out / "fold_0" / "recurrent").exists()


@pytest.mark.parametrize("cmd", ["train", "crossval"])
def test_a_bad_temporal_encoder_is_one_line_before_any_work(cmd, tmp_path, capsys):
    (tmp_path / "d").mkdir()
    assert main([cmd, "--data", str(tmp_path / "d"), "--out", str(tmp_path / "o"), "--temporal-kernel", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--temporal-kernel must be a whole number in [2, 64], got 1" in err
    assert main([cmd, "--data", str(tmp_path / "d"), "--out", str(tmp_path / "o"), "--temporal-width", "0"]) == 2
    assert "--temporal-width must be" in capsys.readouterr().err and not (tmp_path / "o").exists()
