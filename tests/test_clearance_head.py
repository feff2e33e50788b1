"""The operator's clearance head: κ̂ from the body field, read by the correction head, trained on every window."""

import numpy as np
import pytest
import torch

from snakeop.core.errors import SpecError
from snakeop.core.spec import SnakeSpec
from snakeop.operator.checkpoint import load_checkpoint, save_checkpoint
from snakeop.operator.fields import Calibration
from snakeop.operator.from_targets import load_training_set
from snakeop.operator.model import KAPPA_CENTRE, KAPPA_SCALE, GaitOperator, OperatorConfig
from snakeop.operator.runtime import FastOperator, OperatorRuntime
from snakeop.operator.train import OperatorDataset, TrainConfig, _initial_state, train_operator

torch.set_num_threads(1)
SMALL = dict(n_s=16, window=8, width=8, n_modes=6, n_layers=2, temporal_width=8, temporal_dilations=(1, 2),
             projection_width=8)
HEAD = OperatorConfig(**SMALL, clearance_head=True)
PLAIN = OperatorConfig(**SMALL)


def _randomised(config: OperatorConfig, seed: int = 0) -> GaitOperator:
    """A model whose every weight is non-zero (the zero-initialised Q would hide the κ̂ path)."""
    torch.manual_seed(seed)
    m = GaitOperator(config)
    with torch.no_grad():
        for p in m.parameters():
            p.normal_(0.0, 0.4)
    return m.eval()


def test_an_untrained_head_model_is_the_pure_serpenoid_and_estimates_above_one():
    m = GaitOperator(HEAD)
    x = torch.randn(5, HEAD.n_channels, 16, 8)
    u, kappa = m.outputs(x)
    assert torch.equal(u, torch.zeros_like(u)) and torch.equal(m(x), u)
    assert kappa.shape == (5,) and bool(torch.all(kappa > 1.0))
    with pytest.raises(ValueError, match="no clearance head"):
        GaitOperator(PLAIN).clearance(x)


def test_the_correction_head_reads_the_estimate():
    m = _randomised(HEAD)
    x = torch.randn(3, HEAD.n_channels, 16, 8)
    u, kappa = m.outputs(x)
    # Q's pre-activation is affine in the standardised κ̂: moving the κ̂ weight column moves u
    base = m(x)
    with torch.no_grad():
        m.proj1.weight[:, -1] += 1.0
        assert float((m(x) - base).abs().max().detach()) > 1e-3
    # and u is exactly what the head's value, fed by hand, gives
    with torch.no_grad():
        h = m._trunk(m._features(x))
        k = ((kappa - KAPPA_CENTRE) / KAPPA_SCALE)[:, None, None].expand(-1, h.shape[1], 1)
        z = m.proj2(m.act(m.proj1(torch.cat([h, k], dim=2))))
    torch.testing.assert_close(m(x), torch.tanh(z.transpose(1, 2)) * m.bounds[None, :, None])


def test_correction_gradients_stop_at_the_estimate():
    m = _randomised(HEAD)
    x = torch.randn(4, HEAD.n_channels, 16, 8)
    m(x).sum().backward()
    assert m.kappa1.weight.grad is None and m.kappa2.weight.grad is None
    assert float(m.lift.weight.grad.abs().sum()) > 0
    m.zero_grad(set_to_none=True)
    m.clearance(x).sum().backward()
    assert float(m.kappa1.weight.grad.abs().sum()) > 0 and m.proj2.weight.grad is None


@pytest.mark.parametrize("act", ["silu", "gelu"])  # the compiled head (SiLU) and the numpy one
def test_streaming_fast_and_torch_runtimes_equal_the_window_forward(act):
    m = _randomised(OperatorConfig(**SMALL, clearance_head=True, activation=act), seed=3)
    cols = torch.randn(12, m.config.n_channels, 16)
    window = cols[-m.config.window:].permute(1, 2, 0)[None]  # (1, C, S, T)
    ref_u, ref_k = m.outputs(window)
    state = m.init_state(1)
    fast = FastOperator(m)
    assert fast.last_clearance is None
    for c in cols:
        u, state = m.step(c[None], state)
        uf = fast.step(c.numpy())
    torch.testing.assert_close(u, ref_u, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(uf, ref_u[0].detach().numpy(), atol=2e-5)
    assert fast.last_clearance == pytest.approx(float(ref_k[0].detach()), rel=1e-5)
    np.testing.assert_allclose(fast.infer(window[0].numpy()), ref_u[0].detach().numpy(), atol=2e-5)
    fast.reset()
    assert fast.last_clearance is None


def test_checkpoint_round_trip_and_onnx_export(tmp_path):
    m = _randomised(HEAD, seed=4)
    d = save_checkpoint(m, tmp_path / "op", spec=SnakeSpec())
    ck = load_checkpoint(d)
    assert ck.config == HEAD
    x = torch.randn(2, HEAD.n_channels, 16, 8)
    torch.testing.assert_close(ck.model(x), m(x))
    rt = OperatorRuntime(ck, backend="fast")
    np.testing.assert_allclose(rt.infer(x[0].numpy()), m(x[:1])[0].detach().numpy(), atol=2e-5)
    pytest.importorskip("onnxruntime")
    from snakeop.operator.export import export_onnx, verify_onnx

    assert verify_onnx(ck.model, export_onnx(ck, tmp_path / "op.onnx"), atol=1e-5) <= 1e-5


def test_fine_tuning_a_plain_checkpoint_starts_from_its_corrections(tmp_path):
    plain = _randomised(PLAIN, seed=5)
    d = save_checkpoint(plain, tmp_path / "plain", spec=SnakeSpec())
    head = GaitOperator(HEAD)
    head.load_state_dict(_initial_state(head, d, spec=None))
    x = torch.randn(6, HEAD.n_channels, 16, 8)
    # exactly, but for the summation order of one more (zero-weighted) input: float32 rounding
    torch.testing.assert_close(head(x), plain(x), rtol=0, atol=1e-6)
    steer_head = GaitOperator(OperatorConfig(**SMALL, clearance_head=True, steer=True))
    steer_head.load_state_dict(_initial_state(steer_head, d, spec=None))
    torch.testing.assert_close(steer_head(x)[:, :3], plain(x), rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="another architecture"):  # the head is added, never dropped
        GaitOperator(PLAIN).load_state_dict(_initial_state(GaitOperator(PLAIN), save_checkpoint(
            _randomised(HEAD), tmp_path / "head", spec=SnakeSpec()), spec=None))


def test_config_validation():
    with pytest.raises(ValueError, match="not supported together"):
        OperatorConfig(clearance_head=True, regimes=2)
    for bad in (1.0, 0.5, float("nan"), True):
        with pytest.raises(ValueError, match="kappa_cap"):
            OperatorConfig(clearance_head=True, kappa_cap=bad)
    with pytest.raises(ValueError, match="clearance_head"):
        OperatorConfig(clearance_head="yes")
    with pytest.raises(SpecError, match="clearance_quantile"):
        TrainConfig(clearance_quantile=1.0)
    assert OperatorConfig.from_dict(PLAIN.to_dict()).clearance_head is False  # earlier checkpoints load unchanged


def _kappa_set(n=240, seed=0, garbage=0.0):
    """κ is written into the field (channel 3's level); a quarter of the windows are training pairs."""
    rng = np.random.default_rng(seed)
    kappa = rng.uniform(1.05, 2.0, n)
    X = rng.normal(0, 0.3, (n, HEAD.n_channels, 16, 8)).astype(np.float32)
    X[:, 3] += (kappa[:, None, None] - 1.4).astype(np.float32) * 2.0
    X[:, 6:] = 1.0
    U = np.zeros((n, 3, 16), np.float32)
    U[:, 0] = 0.2 * np.tanh(X[:, 0, :, -1])
    pair = np.arange(n) % 4 == 0
    U[~pair] = garbage  # what the unlabelled windows' targets hold must not matter
    ctx = {"scene_id": np.arange(n) % 12, "clearance": kappa, "fixture_id": np.zeros(n, int)}
    mask = np.repeat(pair.astype(np.float32)[:, None], 3, axis=1)
    return OperatorDataset(X, U, ctx, weights=pair.astype(np.float32), channel_mask=mask)


def test_the_head_learns_the_clearance_from_every_window_and_unlabelled_targets_do_not_matter(tmp_path):
    cfg = OperatorConfig(**(SMALL | {"width": 16, "projection_width": 16}), clearance_head=True)
    tc = TrainConfig(epochs=25, batch_size=32, lr=1e-2, patience=30)
    res = train_operator(_kappa_set(), cfg, seed=1, out_dir=tmp_path / "a", train=tc)
    best = res.history[res.best_epoch - 1]
    const = res.val_baselines["clearance_constant"]
    assert best["val_clearance_mae"] < 0.4 * const["mae"], (best["val_clearance_mae"], const)
    assert best["val_loss"] == pytest.approx(best["val_fit"] * tc.lambda_fit + best["val_rough"] * tc.lambda_r
                                             + tc.clearance_weight * best["val_clearance_pinball"], rel=1e-6)
    # the same run with other targets on the unlabelled windows trains the same weights
    res2 = train_operator(_kappa_set(garbage=0.7), cfg, seed=1, out_dir=tmp_path / "b", train=tc)
    for k, v in res.model.state_dict().items():
        torch.testing.assert_close(res2.model.state_dict()[k], v, rtol=0, atol=0)
    with pytest.raises(ValueError, match="no 'clearance'"):
        ds = _kappa_set()
        ds.context.pop("clearance")
        train_operator(ds, cfg, seed=1, out_dir=tmp_path / "c", train=tc)


def test_every_window_keeps_exactly_the_training_pairs_and_weighs_the_rest_zero(tmp_path):
    from test_dataset import make_samples, new_writer, small_schema

    schema = small_schema()
    w = new_writer(tmp_path / "ds", schema=schema)
    for c in range(3):
        smp = make_samples(schema, c, n=6)
        smp["ctx_clearance"] = np.linspace(1.1, 1.9, 6)
        smp["ctx_bend_radius_m"] = np.full(6, np.nan)
        w.write_chunk(c, smp)
    w.close()
    spec, cal = SnakeSpec(), Calibration.default(SnakeSpec())
    pairs = load_training_set([tmp_path / "ds"], spec, cal)
    every = load_training_set([tmp_path / "ds"], spec, cal, every_window=True)
    assert len(every) == 18 and 0 < len(pairs) < 18
    keep = every.weights > 0
    assert int(keep.sum()) == len(pairs)
    np.testing.assert_array_equal(every.X[keep], pairs.X)
    np.testing.assert_array_equal(every.U[keep], pairs.U)
    for k, v in pairs.context.items():
        np.testing.assert_array_equal(every.context[k][keep], v, err_msg=k)
    assert np.all(every.channel_mask[keep] == 1) and np.all(every.channel_mask[~keep] == 0)
    assert np.all(every.U[~keep] == 0)


def test_the_shipped_clearance_head_checkpoint_and_its_rows():
    import json

    from snakeop.control.registry import make_controller
    from snakeop.operator.policies import asset_checkpoint

    path = asset_checkpoint("gano_w48_ocp_kappa")
    ck, plain = load_checkpoint(path), load_checkpoint(asset_checkpoint("gano_w48_ocp"))
    # gano_w48_ocp's architecture, data, split and seed, plus the head
    assert ck.config.clearance_head and ck.config.to_dict() | {"clearance_head": False} == plain.config.to_dict()
    data = ck.meta["extra"]["data"]
    assert data["clearance_head"] == {"n_windows": 2680, "n_training_pairs": 833, "n_scenes": 200}
    assert data["n_labels"] == plain.meta["extra"]["data"]["n_labels"] == 833
    assert ck.meta["extra"]["val_groups"] == plain.meta["extra"]["val_groups"]
    val = json.loads((path.parent / "validation.json").read_text())["gano_w48_ocp_kappa"]
    assert val["data"] == data and val["val_baselines"] == ck.meta["extra"]["val_baselines"]
    # the estimate beats the best constant clearance on the held-out geometry groups
    assert val["val_clearance_mae"] < 0.8 * val["val_baselines"]["clearance_constant"]["mae"]
    assert (path / "calibration.json").read_bytes() == (asset_checkpoint("gano_w48_ocp") / "calibration.json").read_bytes()
    from snakeop.operator.width import WithClearanceEstimate

    assert isinstance(make_controller("gano_ocp_kappa_width").policy, WithClearanceEstimate)
    pol = make_controller("gano_ocp_kappa").policy
    assert not isinstance(pol, WithClearanceEstimate) and pol.runtime.config.clearance_head
