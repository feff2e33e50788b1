"""The regime head: candidate fields and a classifier that commits to one (snakeop.operator.regimes)."""

import dataclasses

import numpy as np
import pytest
import torch

from snakeop.core.spec import SnakeSpec
from snakeop.operator.checkpoint import load_checkpoint, save_checkpoint
from snakeop.operator.model import GaitOperator, OperatorConfig
from snakeop.operator.recurrent import RecurrentConfig, RecurrentPolicy
from snakeop.operator.regimes import commit, fit_errors, split_regimes
from snakeop.operator.runtime import FastOperator
from snakeop.operator.train import TrainConfig, regime_loss, train_operator, train_recurrent

from test_operator_train import CFG, make_dataset

torch.set_num_threads(1)
SPEC = SnakeSpec()


def _generic(cfg, seed=0):
    torch.manual_seed(seed)
    m = GaitOperator(cfg)
    with torch.no_grad():  # Q's hidden layer starts at zero: make it a generic net
        m.proj1.weight.normal_(0, 0.3)
        m.proj1.bias.normal_(0, 0.1)
        m.proj2.weight.normal_(0, 0.5)
        m.proj2.bias.normal_(0, 0.1)
    return m.eval()


def test_layout_and_commit_by_hand():
    # per point: regime 0's K channels, regime 1's, then the two logit contributions
    b, s, k, r = 2, 5, 3, 2
    z = torch.arange(b * s * (r * k + r), dtype=torch.float32).reshape(b, s, r * k + r)
    fields, logits = split_regimes(z, k, r)
    assert fields.shape == (b, r, k, s) and logits.shape == (b, r)
    assert float(fields[1, 1, 2, 3]) == float(z[1, 3, 1 * k + 2])
    torch.testing.assert_close(logits, z[:, :, r * k:].mean(dim=1))
    logits = torch.tensor([[0.0, 1.0], [2.0, -1.0]])
    u = commit(fields, logits)
    torch.testing.assert_close(u[0], fields[0, 1])
    torch.testing.assert_close(u[1], fields[1, 0])


def test_model_outputs_the_candidate_of_the_largest_logit_and_zero_when_untrained():
    cfg = dataclasses.replace(CFG, regimes=3)
    x = torch.randn(4, cfg.n_channels, cfg.n_s, cfg.window)
    assert torch.count_nonzero(GaitOperator(cfg)(x)) == 0  # untrained: the pure serpenoid
    m = _generic(cfg)
    u_all, logits = m.regime_outputs(x)
    assert u_all.shape == (4, 3, 3, cfg.n_s)
    pick = torch.argmax(logits, dim=1)
    torch.testing.assert_close(m(x), u_all[torch.arange(4), pick])
    # the committed field is bounded like any other, and raw is its pre-saturation value
    torch.testing.assert_close(m(x), torch.tanh(m.raw(x)) * torch.tensor(cfg.bounds)[None, :, None])
    with pytest.raises(ValueError, match="regimes"):
        OperatorConfig(regimes=0)
    with pytest.raises(ValueError, match="regimes"):
        RecurrentConfig(regimes=9)


def test_fast_backend_and_checkpoint_commit_like_torch(tmp_path):
    cfg = OperatorConfig(width=16, n_layers=2, regimes=2)
    m = _generic(cfg, seed=4)
    rng = np.random.default_rng(0)
    wins = [rng.normal(size=(cfg.n_channels, cfg.n_s, cfg.window)).astype(np.float32) for _ in range(12)]
    with torch.no_grad():  # centre the logits' difference on these windows: both regimes get committed to
        d = [float(torch.diff(m.regime_outputs(torch.from_numpy(w[None]))[1])[0, 0]) for w in wins]
        m.proj2.bias[-1] -= float(np.median(d))
    fast = FastOperator(m)
    picks = set()
    with torch.inference_mode():
        for win in wins:
            ref = m(torch.from_numpy(win[None]))[0].numpy()
            np.testing.assert_allclose(fast.infer(win), ref, atol=2e-5)
            picks.add(int(torch.argmax(m.regime_outputs(torch.from_numpy(win[None]))[1])))
    assert picks == {0, 1}  # both candidates were committed to on these windows
    save_checkpoint(m, tmp_path / "op", spec=SPEC)
    ck = load_checkpoint(tmp_path / "op", expect_config=cfg)
    x = torch.from_numpy(rng.normal(size=(3, cfg.n_channels, cfg.n_s, cfg.window)).astype(np.float32))
    torch.testing.assert_close(ck.model(x), m(x))


def test_onnx_export_of_a_regime_head(tmp_path):
    pytest.importorskip("onnxruntime")
    from snakeop.operator.export import export_onnx

    cfg = OperatorConfig(width=16, n_layers=1, regimes=2)
    save_checkpoint(_generic(cfg, seed=2), tmp_path / "op", spec=SPEC)
    ck = load_checkpoint(tmp_path / "op")
    export_onnx(ck, tmp_path / "op.onnx")  # verify=True raises on a mismatch
    export_onnx(ck, tmp_path / "op_step.onnx", streaming=True)
    torch.manual_seed(3)
    rec = RecurrentPolicy(RecurrentConfig(hidden=16, regimes=2))
    with torch.no_grad():
        rec.head.weight.normal_(0, 0.3)
        rec.head.bias.normal_(0, 0.1)
    save_checkpoint(rec.eval(), tmp_path / "rec", spec=SPEC)
    export_onnx(load_checkpoint(tmp_path / "rec"), tmp_path / "rec.onnx")


def test_regime_loss_trains_the_winner_and_the_logits_towards_it():
    cfg = dataclasses.replace(CFG, regimes=2)
    m = _generic(cfg, seed=1).train()
    x = torch.randn(6, cfg.n_channels, cfg.n_s, cfg.window)
    bounds = torch.tensor(cfg.bounds)
    u_all, logits = m.regime_outputs(x)
    target = u_all[:, 1].detach().clone()  # regime 1 fits every label exactly
    tc = TrainConfig(lambda_r=0.0, lambda_p=0.0, regime_eps=0.05, lambda_regime=0.01)
    loss, terms = regime_loss(*m.regime_outputs(x), target, bounds, ds=1 / 15, tc=tc)
    err = fit_errors(u_all.detach(), target, bounds)
    ce = torch.nn.functional.cross_entropy(logits.detach(), torch.ones(6, dtype=torch.long))
    # the winner's fit is 0: the loss is eps of the mean candidate fit plus the weighed cross-entropy
    assert float(loss.detach()) == pytest.approx(float(0.05 * err.mean(dim=1).mean() + 0.01 * ce), rel=1e-5)
    assert terms["fit"] == pytest.approx(0.0, abs=1e-10)
    assert terms["regime_agree"] == pytest.approx(float((torch.argmax(logits, 1) == 1).float().mean()))


def _bimodal(n, seed, *, visible):
    """Labels +0.2 or −0.2 rad of Δφ, half each; ``visible``: the sign is in the input (channel 0)."""
    ds = make_dataset(n=n, seed=seed)
    sign = np.where(np.arange(n) % 2 == 0, 1.0, -1.0).astype(np.float32)
    ds.X[:, :6] = 0.0
    ds.X[:, 6:] = 1.0
    if visible:
        ds.X[:, 0] = sign[:, None, None]
    ds.U[:] = 0.0
    ds.U[:, 1] = 0.2 * sign[:, None]
    ds.context["scene_id"] = (np.arange(n) // 2) % 8  # both regimes in every scene
    return ds, sign


TC = TrainConfig(epochs=40, batch_size=40, lr=1e-2, patience=40, lambda_r=0.0, dropout_pressure_p=0.0,
                 dropout_inertial_p=0.0, val_fraction=0.25, lambda_regime=0.1)


def test_a_regime_head_commits_to_a_label_regime_where_regression_blends_them(tmp_path):
    """Indistinguishable windows whose labels are +0.2 or −0.2 rad: the regression student
    learns their mean, 0 (no label asked for it), the two-regime student's candidates the
    two regimes, and it commits to one of them; where the sign is in the window, it commits
    to the right one."""
    ds, _ = _bimodal(160, 5, visible=False)
    plain = train_operator(ds, CFG, seed=0, out_dir=tmp_path / "plain", train=TC)
    head = train_operator(ds, dataclasses.replace(CFG, regimes=2), seed=0, out_dir=tmp_path / "head", train=TC)
    x = torch.from_numpy(ds.X[:8])
    train = ~np.isin(ds.context["scene_id"], plain.val_groups)
    blend = float(ds.U[train, 1].mean())  # the training labels' mean: what regression learns
    assert abs(blend) < 0.02  # a blend, far from both regimes
    with torch.no_grad():
        assert float(plain.model(x)[:, 1].mean()) == pytest.approx(blend, abs=0.02)
        cand = head.model.regime_outputs(x)[0][:, :, 1].mean(dim=(0, 2))  # each candidate's Δφ
        assert sorted(float(v) for v in cand) == pytest.approx([-0.2, 0.2], abs=0.04)
        assert float(head.model(x)[:, 1].abs().mean()) == pytest.approx(0.2, abs=0.04)
    ds, sign = _bimodal(160, 6, visible=True)
    head = train_operator(ds, dataclasses.replace(CFG, regimes=2), seed=0, out_dir=tmp_path / "seen", train=TC)
    with torch.no_grad():
        u = head.model(torch.from_numpy(ds.X))[:, 1].mean(dim=1).numpy()
    assert np.mean(np.sign(u) == sign) > 0.95 and np.mean(np.abs(np.abs(u) - 0.2)) < 0.03
    assert head.history[head.best_epoch - 1]["val_regime_agree"] > 0.95


def test_the_recurrent_baseline_gets_the_same_head(tmp_path):
    ds, sign = _bimodal(160, 7, visible=True)
    cfg = RecurrentConfig(n_channels=ds.X.shape[1], n_s=ds.X.shape[2], window=ds.X.shape[3], n_joints=15,
                          hidden=16, regimes=2)
    res = train_recurrent(ds, cfg, seed=0, out_dir=tmp_path, train=TC)
    with torch.no_grad():
        u = res.model(torch.from_numpy(ds.X))[:, 1].mean(dim=1).numpy()
        u_all, logits = res.model.regime_outputs(torch.from_numpy(ds.X[:4]))
    assert u_all.shape == (4, 2, 3, 15)
    assert np.mean(np.sign(u) == sign) > 0.95
    assert torch.count_nonzero(RecurrentPolicy(cfg)(torch.from_numpy(ds.X[:4]))) == 0  # untrained: the pure serpenoid


def test_train_cli_refuses_a_bad_regime_count_in_one_line_before_any_work(tmp_path, capsys):
    from snakeop.cli import main

    out = tmp_path / "out"
    assert main(["train", "--data", str(tmp_path / "missing"), "--out", str(out), "--regimes", "0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "regimes=0" in err
    assert not out.exists()  # refused before the output folder or the calibration


def test_train_cli_refuses_a_patience_below_one_epoch_in_one_line_before_any_work(tmp_path, capsys):
    from snakeop.cli import main

    out = tmp_path / "out"
    assert main(["train", "--data", str(tmp_path / "missing"), "--out", str(out), "--patience", "0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--patience" in err and "got 0" in err
    assert not out.exists()
