"""Training (Eq. 4): objective terms, fixture split, dropout, determinism, logs, baselines."""

import csv
import dataclasses

import numpy as np
import pytest
import torch

from snakeop.operator.checkpoint import load_checkpoint
from snakeop.operator.fields import CHANNELS, INERTIAL_CHANNELS, PRESSURE_CHANNELS
from snakeop.operator.model import OperatorConfig
from snakeop.operator.train import (
    OperatorDataset, TrainConfig, apply_sensor_dropout, composite_loss, linear_sensitivity, merge_training_sets,
    roughness, split_by_fixture, train_operator, train_recurrent,
)

torch.set_num_threads(1)
CFG = OperatorConfig(n_s=16, window=8, width=8, n_modes=6, n_layers=2, temporal_width=8, temporal_dilations=(1, 2),
                     projection_width=8)


def make_dataset(n=192, seed=0):
    rng = np.random.default_rng(seed)
    s = np.linspace(0, 1, 16)
    X = np.zeros((n, 12, 16, 8), np.float32)
    coef = rng.normal(size=(n, 6, 3, 8))
    for k in range(3):
        X[:, :6] += (coef[:, :, k, None, :] * np.cos(np.pi * k * s)[None, None, :, None])
    X[:, 6:] = 1.0
    U = np.zeros((n, 3, 16), np.float32)
    U[:, 0] = 0.3 * np.tanh(X[:, 0, :, -1])            # amplitude follows curvature (always available)
    U[:, 1] = 0.2 * np.tanh(X[:, 2, :, -1] + 0.5 * X[:, 2, :, -2])  # phase follows the recent current
    ctx = {"scene_id": np.arange(n) % 8, "clearance": np.array([1.05, 1.1, 1.2, 1.4, 1.6, 1.8])[np.arange(n) % 6],
           "fixture_id": np.arange(n) % 4}
    return OperatorDataset(X, U, ctx)


CFG_L = OperatorConfig(n_s=16, window=8, width=24, n_modes=6, n_layers=2, temporal_width=16,
                       temporal_dilations=(1, 2), projection_width=32)
FAST = TrainConfig(epochs=30, batch_size=32, lr=1e-2, patience=25, dropout_pressure_p=0.2, dropout_inertial_p=0.2)


def test_training_learns_teacher_field_and_writes_logs_and_checkpoint(tmp_path):
    ds = make_dataset()
    calls = []
    res = train_operator(ds, CFG_L, seed=1, out_dir=tmp_path, train=FAST, progress=lambda e, m: calls.append(e))
    zero_fit = float(np.mean((ds.U[res_val(ds, res)] / np.array(CFG.bounds)[None, :, None]) ** 2))
    best = res.history[res.best_epoch - 1]
    assert best["val_fit"] < 0.1 * zero_fit  # the zero-initialised operator predicts 0 (zero_fit)
    assert calls == list(range(1, len(res.history) + 1))
    rows = list(csv.DictReader(open(res.log_path)))
    assert len(rows) == len(res.history)
    assert float(rows[res.best_epoch - 1]["val_loss"]) == pytest.approx(res.best_val)
    ck = load_checkpoint(res.checkpoint_dir, expect_config=CFG_L)
    x = torch.from_numpy(ds.X[:4])
    torch.testing.assert_close(ck.model(x), res.model(x))
    assert ck.meta["extra"]["best_epoch"] == res.best_epoch
    assert ck.channels == CHANNELS


def res_val(ds, res):
    return np.isin(ds.context["scene_id"], res.val_groups)


def test_same_seed_same_run_different_seed_different_run(tmp_path):
    ds = make_dataset(n=96)
    tc = TrainConfig(epochs=3, batch_size=16, lr=5e-3)
    a = train_operator(ds, CFG, seed=3, out_dir=tmp_path / "a", train=tc)
    b = train_operator(ds, CFG, seed=3, out_dir=tmp_path / "b", train=tc)
    c = train_operator(ds, CFG, seed=4, out_dir=tmp_path / "c", train=tc)
    key = ["train_loss", "val_loss"]
    assert [[h[k] for k in key] for h in a.history] == [[h[k] for k in key] for h in b.history]
    assert [h["train_loss"] for h in a.history] != [h["train_loss"] for h in c.history]


def test_validation_holds_out_whole_fixture_groups():
    ds = make_dataset()
    tr, va, groups = split_by_fixture(ds.context, TrainConfig(), seed=0)
    assert set(ds.context["scene_id"][tr]).isdisjoint(ds.context["scene_id"][va])
    assert set(ds.context["scene_id"][va]) == set(groups) and len(groups) == 2  # 20 % of 8 scenes
    tr, va, groups = split_by_fixture(ds.context, TrainConfig(split_by="clearance", val_groups=(1.05,)), seed=0)
    assert np.all(ds.context["clearance"][va] == 1.05) and np.all(ds.context["clearance"][tr] != 1.05)
    tr, va, groups = split_by_fixture(ds.context, TrainConfig(split_by=("fixture_id", "clearance"),
                                                              val_groups=((0, 1.05),)), seed=0)
    assert len(va) > 0 and np.all(ds.context["fixture_id"][va] == 0) and np.all(ds.context["clearance"][va] == 1.05)
    with pytest.raises(ValueError, match="not in the dataset context"):
        split_by_fixture(ds.context, TrainConfig(split_by="liner"), seed=0)
    with pytest.raises(ValueError, match="do not occur"):
        split_by_fixture(ds.context, TrainConfig(split_by="clearance", val_groups=(2.0,)), seed=0)
    with pytest.raises(ValueError, match="at least 2 distinct"):
        split_by_fixture({"scene_id": np.zeros(5)}, TrainConfig(), seed=0)


def test_tqdm_progress_is_opt_in(tmp_path, capsys):
    ds = make_dataset(n=32)
    train_operator(ds, CFG, seed=0, out_dir=tmp_path / "q", train=TrainConfig(epochs=1))
    assert capsys.readouterr().err == ""  # quiet by default
    train_operator(ds, CFG, seed=0, out_dir=tmp_path / "t", train=TrainConfig(epochs=1), progress=True)
    assert "epoch" in capsys.readouterr().err
    with pytest.raises(ValueError, match="progress"):
        train_operator(ds, CFG, seed=0, out_dir=tmp_path / "x", train=TrainConfig(epochs=1), progress="bar")


def test_early_stopping(tmp_path):
    ds = make_dataset(n=64)
    res = train_operator(ds, CFG, seed=0, out_dir=tmp_path, train=TrainConfig(epochs=50, lr=0.0, patience=3))
    # with lr = 0 nothing improves after the first epoch
    assert res.stopped_early and len(res.history) == 4 and res.best_epoch == 1


def test_roughness_and_fit_terms_against_closed_forms():
    s = torch.linspace(0, 1, 33)
    bounds = torch.tensor([0.35, 0.4, 1.0])
    slopes = torch.tensor([0.1, -0.2, 0.5])
    u = (slopes[:, None] * s[None, :])[None].repeat(2, 1, 1)
    # ∫ (∂_s (u/b))² ds = (a/b)² per channel, averaged over channels
    exact = float(((slopes / bounds) ** 2).mean())
    np.testing.assert_allclose(roughness(u / bounds[None, :, None], 1 / 32).numpy(), exact, rtol=1e-5)
    tc = TrainConfig(lambda_fit=2.0, lambda_r=0.5, lambda_p=0.3)
    target = torch.zeros_like(u)
    g = torch.randn(2, 3, 33)
    loss, terms = composite_loss(u, target, bounds, ds=1 / 32, tc=tc, aux={"progress_sensitivity": g})
    fit = float(((u / bounds[None, :, None]) ** 2).mean())
    prog = float(-(g * u).mean())
    assert terms["fit"] == pytest.approx(fit, rel=1e-5)
    assert terms["progress"] == pytest.approx(prog, rel=1e-5, abs=1e-7)
    assert float(loss) == pytest.approx(2.0 * fit + 0.5 * exact + 0.3 * prog, rel=1e-5)
    # without the sensitivity the progress term is off
    _, t2 = composite_loss(u, target, bounds, ds=1 / 32, tc=tc)
    assert "progress" not in t2
    # sample weights: a zero weight removes a sample
    u2 = torch.cat([u[:1], 10 * u[:1]])
    l_w, _ = composite_loss(u2, target, bounds, ds=1 / 32, tc=tc, weights=torch.tensor([1.0, 0.0]))
    l_1, _ = composite_loss(u2[:1], target[:1], bounds, ds=1 / 32, tc=tc)
    assert float(l_w) == pytest.approx(float(l_1), rel=1e-6)
    # a custom surrogate plugs in
    custom = {"slip": (1.0, lambda uu, tt, aux: (uu ** 2).sum(dim=(1, 2)))}
    _, t3 = composite_loss(u, target, bounds, ds=1 / 32, tc=tc, surrogates=custom)
    assert t3["slip"] == pytest.approx(float((u[0] ** 2).sum()), rel=1e-5)


def test_progress_sensitivity_pulls_the_prediction_along_the_gradient(tmp_path):
    ds = make_dataset(n=96)
    g = np.zeros_like(ds.U)
    g[:, 2] = 1.0  # more impedance correction = more progress, everywhere
    ds_g = OperatorDataset(ds.X, ds.U, ds.context, aux={"progress_sensitivity": g})
    tc = TrainConfig(epochs=8, batch_size=32, lr=1e-2, lambda_p=0.5, patience=50)
    res = train_operator(ds_g, CFG, seed=0, out_dir=tmp_path, train=tc)
    with torch.no_grad():
        u = res.model(torch.from_numpy(ds.X)).numpy()
    # minimiser of (u/b)^2 - 0.5 u  (per point) is u = 0.25 b^2 = 0.25 for b = 1
    assert 0.1 < u[:, 2].mean() < 0.4
    assert "val_progress" in res.history[-1]


def test_sensor_dropout_drops_exactly_pressure_and_inertial_channels():
    x = torch.ones(400, 12, 4, 3)
    gen = torch.Generator().manual_seed(0)
    y = apply_sensor_dropout(x, 1.0, 0.0, gen)
    assert torch.all(y[:, list(PRESSURE_CHANNELS)] == 0)
    others = [c for c in range(12) if c not in PRESSURE_CHANNELS]
    assert torch.all(y[:, others] == 1) and torch.all(x == 1)
    y = apply_sensor_dropout(x, 0.0, 0.5, gen)
    dropped = (y[:, INERTIAL_CHANNELS[0]] == 0).all(dim=(1, 2))
    assert 150 < int(dropped.sum()) < 250
    assert torch.all(y[dropped][:, list(INERTIAL_CHANNELS)] == 0)
    assert apply_sensor_dropout(x, 0.0, 0.0, gen) is x


def test_merge_and_save_load(tmp_path):
    a, b = make_dataset(n=10, seed=1), make_dataset(n=6, seed=2)
    b.weights = np.full(6, 2.0, np.float32)
    m = merge_training_sets(a, b)
    assert len(m) == 16
    np.testing.assert_array_equal(m.weights, [1.0] * 10 + [2.0] * 6)
    np.testing.assert_array_equal(m.X[10:], b.X)
    p = m.save(tmp_path / "d.npz")
    r = OperatorDataset.load(p)
    np.testing.assert_array_equal(r.X, m.X)
    np.testing.assert_array_equal(r.context["clearance"], m.context["clearance"])
    c = make_dataset(n=4)
    c.context.pop("fixture_id")
    with pytest.raises(ValueError, match="context keys"):
        merge_training_sets(a, c)
    with pytest.raises(ValueError, match="U must be"):
        OperatorDataset(a.X, a.U[:, :2], a.context)
    with pytest.raises(ValueError, match="finite"):
        OperatorDataset(a.X * np.nan, a.U, a.context)


def test_train_recurrent_same_data_and_budget(tmp_path):
    from snakeop.operator.recurrent import RecurrentConfig

    ds = make_dataset()
    cfg = RecurrentConfig(n_s=16, window=8, hidden=32)
    res = train_recurrent(ds, cfg, seed=1, out_dir=tmp_path, train=FAST)
    out = res.model(torch.from_numpy(ds.X[:3]))
    assert out.shape == (3, 3, 15)
    assert res.history[res.best_epoch - 1]["val_fit"] < res.history[0]["val_fit"]
    assert load_checkpoint(res.checkpoint_dir).kind == "recurrent"


def test_config_and_data_validation(tmp_path):
    with pytest.raises(ValueError, match="dropout_pressure_p"):
        TrainConfig(dropout_pressure_p=1.5)
    with pytest.raises(ValueError, match="unknown key"):
        TrainConfig.from_dict({"epoch": 3})
    tc = TrainConfig(split_by=("fixture_id", "clearance"), val_groups=((0, 1.05),))
    assert TrainConfig.from_dict(tc.to_dict()) == tc
    with pytest.raises(ValueError, match="config needs"):
        train_operator(make_dataset(n=8), OperatorConfig(), seed=0, out_dir=tmp_path)


def _raw_arrays(n, w, rng):
    from snakeop.core.spec import SnakeSpec

    spec = SnakeSpec()
    nj, nl, ns = spec.n_joints, spec.n_links, len(spec.strip_names)
    return spec, {
        "obs_t": np.tile(np.arange(w) / 80.0, (n, 1)),
        "obs_q": rng.normal(0, 0.3, (n, w, nj)).astype(np.float32),
        "obs_qd": rng.normal(0, 1, (n, w, nj)).astype(np.float32),
        "obs_current": rng.normal(0, 0.3, (n, w, nj)).astype(np.float32),
        "obs_accel": (rng.normal(0, 1, (n, w, nl, 3)) + [0, 0, 9.8]).astype(np.float32),
        "obs_pressure": rng.uniform(0, 4, (n, w, ns)).astype(np.float32),
        "obs_module_ok": np.ones((n, w, nl), bool),
        "ctx_fixture": np.array([b"straight_pipe", b"elbow", b"elbow"], dtype="S16")[:n],
        "ctx_clearance": np.array([1.05, 1.2, 1.8])[:n],
        "ctx_scene_hash": np.array([b"aa", b"bb", b"cc"], dtype="S64")[:n],
    }


def test_training_set_from_raw_arrays_streams_a_field_builder():
    from snakeop.core.contract import Observation
    from snakeop.operator.fields import FieldBuilder
    from snakeop.operator.train import training_set_from_arrays

    rng = np.random.default_rng(0)
    spec, arr = _raw_arrays(3, 24, rng)
    s_t = np.linspace(0, 1, 9)
    slope = rng.normal(size=(3, 3, 1))
    arr["target_u"] = (0.1 * slope * s_t[None, None, :]).astype(np.float32)  # linear in s
    ds = training_set_from_arrays(arr, spec, s_grid=s_t, n_s=32, window=20)
    assert ds.X.shape == (3, 12, 32, 20) and ds.U.shape == (3, 3, 32)
    fb = FieldBuilder(spec)
    for k in range(24):
        win = fb.update(Observation(k / 80, *(arr[f][1, k] for f in ("obs_q", "obs_qd", "obs_current", "obs_accel",
                                                                    "obs_pressure", "obs_module_ok"))))
    np.testing.assert_array_equal(ds.X[1], win)
    np.testing.assert_allclose(ds.U, 0.1 * slope * np.linspace(0, 1, 32)[None, None, :], atol=1e-6)
    assert list(ds.context["fixture_id"]) == ["straight_pipe", "elbow", "elbow"]
    assert list(ds.context["scene_id"]) == ["aa", "bb", "cc"]


def test_training_set_keys_exist_in_the_target_dataset_schema():
    # a failing import of the package's own module is a failure, not a skip
    import snakeop.operator.dataset as dsm
    from snakeop.core.spec import SnakeSpec
    from snakeop.operator.train import _CTX_FROM_ARRAYS

    schema = dsm.target_field_schema(SnakeSpec(), window_ticks=20, s_grid=np.linspace(0, 1, 32))
    names = set(schema.names() if callable(schema.names) else schema.names)
    need = {"obs_t", "obs_q", "obs_qd", "obs_current", "obs_accel", "obs_pressure", "obs_module_ok", "target_u"}
    assert need <= names
    assert set(_CTX_FROM_ARRAYS) <= names


def test_reference_predictors_against_hand_computed_values():
    from snakeop.operator.train import reference_predictors

    S = 2
    # training: scene a (straight, κ 1.2) labels 0.1 and 0.3 in ΔA; scene b (straight, κ 1.6) 0.5;
    # scene c (elbow, κ 1.4) 0.9; all other channels 0
    Ut = np.zeros((4, 3, S))
    Ut[:, 0, :] = np.array([0.1, 0.3, 0.5, 0.9])[:, None]
    ctx_t = {"scene_id": np.array(["a", "a", "b", "c"]), "fixture_id": np.array(["s", "s", "s", "e"]),
             "clearance": np.array([1.2, 1.2, 1.6, 1.4])}
    # validation: a straight scene at κ 1.5 (nearest straight: b), ΔA = 0.4; a tray (no such fixture trained)
    Uv = np.zeros((2, 3, S))
    Uv[0, 0] = 0.4
    Uv[1, 0] = 0.2
    ctx_v = {"scene_id": np.array(["d", "t"]), "fixture_id": np.array(["s", "t"]), "clearance": np.array([1.5, 1.5])}
    b = (0.5, 1.0, 1.0)
    r = reference_predictors(Ut, Uv, b, ctx_train=ctx_t, ctx_val=ctx_v)
    # fit = mean over samples of mean over (3 channels x S points) of ((u - u*)/b)^2; only ΔA differs:
    # zero: ((0.4/0.5)^2 + (0.2/0.5)^2) / 3 / 2
    assert r["zero"]["fit"] == pytest.approx((0.64 + 0.16) / 6)
    # training mean ΔA = 0.45: errors 0.05 and 0.25
    assert r["constant_mean"]["fit"] == pytest.approx(((0.05 / 0.5) ** 2 + (0.25 / 0.5) ** 2) / 6)
    # nearest κ: sample 0 -> scene b (|1.6 - 1.5| < |1.2 - 1.5|), 0.5 vs 0.4; sample 1 -> the mean (fallback)
    assert r["nearest_kappa"]["fit"] == pytest.approx(((0.1 / 0.5) ** 2 + (0.25 / 0.5) ** 2) / 6)
    assert r["nearest_kappa"]["n_fallback"] == 1
    assert r["zero"]["rmse_dA"] == pytest.approx(np.sqrt((0.16 + 0.04) / 2))
    assert r["zero"]["rmse_dphi"] == 0.0
    # weights: only sample 0 counts
    rw = reference_predictors(Ut, Uv, b, ctx_train=ctx_t, ctx_val=ctx_v, w_val=np.array([1.0, 0.0]))
    assert rw["nearest_kappa"]["fit"] == pytest.approx((0.1 / 0.5) ** 2 / 3)


def test_held_out_groups_must_hold_several_scenes(tmp_path):
    ctx = {"geometry_group": np.array(["g1", "g1", "g1", "g2", "g2", "g3"]),
           "scene_id": np.array(["a", "a", "b", "c", "d", "e"])}
    tc = TrainConfig(split_by="geometry_group", min_scenes_per_group=2, val_groups=("g3",))
    with pytest.raises(ValueError, match="fewer than 2 scenes"):
        split_by_fixture(ctx, tc, seed=0)
    for seed in range(6):  # drawn groups: only g1 and g2 (two scenes each) are eligible
        _, va, groups = split_by_fixture(ctx, TrainConfig(split_by="geometry_group", min_scenes_per_group=2,
                                                          val_fraction=0.5), seed=seed)
        assert set(groups) <= {"g1", "g2"} and len(set(ctx["scene_id"][va])) >= 2
    with pytest.raises(ValueError, match="holds 3 or more scenes"):
        split_by_fixture(ctx, TrainConfig(split_by="geometry_group", min_scenes_per_group=3), seed=0)
    # the trained model's summary carries the predictors on the same validation windows
    ds = make_dataset(n=64)
    res = train_operator(ds, CFG, seed=0, out_dir=tmp_path, train=TrainConfig(epochs=1))
    va = res_val(ds, res)
    zero = float(np.mean((ds.U[va] / np.array(CFG.bounds)[None, :, None]) ** 2))
    assert res.val_baselines["zero"]["fit"] == pytest.approx(zero, rel=1e-5)
    assert load_checkpoint(res.checkpoint_dir).meta["extra"]["val_baselines"] == res.val_baselines


def test_l1_fit_term_against_its_closed_form_and_mse_is_always_reported():
    bounds = torch.tensor([0.35, 0.4, 1.0])
    u, t = torch.randn(4, 3, 9), torch.randn(4, 3, 9)
    e = (u - t) / bounds[None, :, None]
    l1, terms = composite_loss(u, t, bounds, ds=0.1, tc=TrainConfig(fit_loss="l1", lambda_r=0.0))
    assert terms["fit"] == pytest.approx(float(e.abs().mean()), rel=1e-6)
    assert terms["mse"] == pytest.approx(float((e ** 2).mean()), rel=1e-6)
    assert float(l1) == pytest.approx(terms["fit"], rel=1e-6)
    _, t2 = composite_loss(u, t, bounds, ds=0.1, tc=TrainConfig(lambda_r=0.0))
    assert t2["fit"] == pytest.approx(t2["mse"], rel=1e-7)
    with pytest.raises(ValueError, match="fit_loss"):
        TrainConfig(fit_loss="huber")


def test_l1_learns_the_median_of_two_label_regimes_and_mse_their_mean(tmp_path):
    """Indistinguishable inputs whose labels are 0 (70 %) or +0.2 rad (30 %): the MSE
    student learns the mean, 0.06 rad, a correction no label asked for; the L1 student
    learns the median, 0 (the regime most labels are in)."""
    n = 200
    ds = make_dataset(n=n, seed=3)
    ds.X[:] = 0.0
    ds.X[:, 6:] = 1.0  # every window alike: the best the net can do is one constant field
    ds.U[:] = 0.0
    ds.U[np.arange(n) % 10 < 3, 1] = 0.2
    tc = TrainConfig(epochs=40, batch_size=50, lr=1e-2, patience=40, lambda_r=0.0, dropout_pressure_p=0.0,
                     dropout_inertial_p=0.0, val_fraction=0.25)
    out = {}
    for loss in ("mse", "l1"):
        res = train_operator(ds, CFG, seed=0, out_dir=tmp_path / loss, train=dataclasses.replace(tc, fit_loss=loss),
                             progress=None)
        with torch.no_grad():
            out[loss] = float(res.model(torch.from_numpy(ds.X[:8]))[:, 1].mean())
    assert out["mse"] == pytest.approx(0.06, abs=0.015)
    assert abs(out["l1"]) < 0.01
