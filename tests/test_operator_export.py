"""Checkpoints (safetensors + JSON), ONNX export and the runtime backends."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from snakeop.core.spec import SnakeSpec
from snakeop.operator.checkpoint import (
    CONFIG_FILE, WEIGHTS_FILE, Checkpoint, CheckpointError, load_checkpoint, save_checkpoint,
)
from snakeop.operator.fields import CHANNELS, normalisation_constants
from snakeop.operator.model import GaitOperator, OperatorConfig
from snakeop.operator.recurrent import RecurrentConfig, RecurrentPolicy
from snakeop.operator.runtime import FastOperator, OperatorRuntime

torch.set_num_threads(1)
SPEC = SnakeSpec()


def _trained_like(cfg, seed=0):
    torch.manual_seed(seed)
    m = GaitOperator(cfg)
    with torch.no_grad():
        m.proj1.weight.normal_(0, 0.3)  # Q's hidden layer starts at zero: make it a generic net
        m.proj1.bias.normal_(0, 0.1)
        m.proj2.weight.normal_(0, 0.5)
        m.proj2.bias.normal_(0, 0.1)
    return m.eval()


def _window(rng, cfg, n=None):
    x = rng.normal(size=(cfg.n_channels, cfg.n_s, cfg.window if n is None else n)).astype(np.float32)
    x[cfg.n_channels // 2:] = rng.integers(0, 2, size=x[cfg.n_channels // 2:].shape)
    return x


@pytest.fixture(scope="module")
def ckpt_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("ck")
    save_checkpoint(_trained_like(OperatorConfig(width=24)), d / "op", spec=SPEC, extra={"note": "test"})
    return d / "op"


def test_checkpoint_round_trip(ckpt_dir):
    ck = load_checkpoint(ckpt_dir, spec=SPEC, expect_config=OperatorConfig(width=24), expect_kind="operator")
    ref = _trained_like(OperatorConfig(width=24))
    x = torch.randn(2, 12, 32, 20)
    torch.testing.assert_close(ck.model(x), ref(x), rtol=0, atol=0)
    assert ck.channels == CHANNELS
    assert ck.joint_names == SPEC.joint_names
    assert ck.normalisation == normalisation_constants(SPEC)
    assert ck.meta["extra"] == {"note": "test"}
    doc = json.loads((ckpt_dir / CONFIG_FILE).read_text())
    assert doc["config"]["width"] == 24 and doc["spec_hash"] == SPEC.hash()
    assert b"pickle" not in (ckpt_dir / WEIGHTS_FILE).read_bytes()[:200]


def test_checkpoint_mismatches_are_named(ckpt_dir, tmp_path):
    with pytest.raises(CheckpointError, match="config mismatch: width: stored 24, expected 48"):
        load_checkpoint(ckpt_dir, expect_config=OperatorConfig(width=48))
    with pytest.raises(CheckpointError, match="spec mismatch"):
        load_checkpoint(ckpt_dir, spec=SnakeSpec(link_length_m=0.075))
    with pytest.raises(CheckpointError, match="kind mismatch"):
        load_checkpoint(ckpt_dir, expect_kind="recurrent")
    with pytest.raises(CheckpointError, match="channel list mismatch"):
        load_checkpoint(ckpt_dir, channels=CHANNELS[::-1])
    # config edited so its shapes no longer fit the stored tensors
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / WEIGHTS_FILE).write_bytes((ckpt_dir / WEIGHTS_FILE).read_bytes())
    doc = json.loads((ckpt_dir / CONFIG_FILE).read_text())
    doc["config"]["width"] = 32
    (bad / CONFIG_FILE).write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match=r"shape mismatch for tensor 'lift.weight'.*\(24, 16\).*\(32, 16\)"):
        load_checkpoint(bad)
    doc["config"]["width"] = 24
    doc["config"]["n_layers"] = OperatorConfig().n_layers - 1
    (bad / CONFIG_FILE).write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match=rf"unexpected.*spectral.{OperatorConfig().n_layers - 1}"):
        load_checkpoint(bad)
    doc["config"]["bogus"] = 1
    (bad / CONFIG_FILE).write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="invalid config: unknown key"):
        load_checkpoint(bad)


def test_corrupt_files_raise_clear_errors(ckpt_dir, tmp_path):
    raw = (ckpt_dir / WEIGHTS_FILE).read_bytes()
    cfg = (ckpt_dir / CONFIG_FILE).read_text()
    d = tmp_path / "c"
    d.mkdir()
    (d / CONFIG_FILE).write_text(cfg)
    (d / WEIGHTS_FILE).write_bytes(raw[: len(raw) // 2])  # truncated
    with pytest.raises(CheckpointError, match="corrupt weights.safetensors"):
        load_checkpoint(d)
    flipped = bytearray(raw)
    flipped[-5] ^= 0xFF  # one flipped bit inside a tensor: parses, but the hash catches it
    (d / WEIGHTS_FILE).write_bytes(bytes(flipped))
    with pytest.raises(CheckpointError, match="is corrupt"):
        load_checkpoint(d)
    (d / WEIGHTS_FILE).write_bytes(raw)
    (d / CONFIG_FILE).write_text(cfg[:40])
    with pytest.raises(CheckpointError, match="corrupt config.json"):
        load_checkpoint(d)
    with pytest.raises(CheckpointError, match="missing file"):
        load_checkpoint(tmp_path / "nothing")


def test_recurrent_checkpoint_round_trip(tmp_path):
    torch.manual_seed(1)
    m = RecurrentPolicy(RecurrentConfig(hidden=16))
    save_checkpoint(m, tmp_path / "rec", spec=SPEC)
    ck = load_checkpoint(tmp_path / "rec", spec=SPEC)
    assert ck.kind == "recurrent" and isinstance(ck.model, RecurrentPolicy)
    x = torch.randn(2, 12, 32, 20)
    torch.testing.assert_close(ck.model(x), m(x))


def test_onnx_export_matches_torch_and_carries_metadata(ckpt_dir, tmp_path):
    pytest.importorskip("onnxruntime")
    from snakeop.operator.export import export_onnx, read_onnx_metadata, verify_onnx

    ck = load_checkpoint(ckpt_dir)
    path = export_onnx(ck, tmp_path / "op.onnx")
    assert verify_onnx(ck.model, path, atol=1e-5) <= 1e-5
    meta = read_onnx_metadata(path)
    assert meta["joint_names"] == list(SPEC.joint_names)
    assert meta["channels"] == list(CHANNELS)
    assert meta["normalisation"] == normalisation_constants(SPEC)
    assert OperatorConfig.from_dict(meta["config"]) == ck.config
    assert meta["kind"] == "operator"
    import onnx

    proto = onnx.load(str(path))
    assert max(o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")) >= 17
    assert not [n.op_type for n in proto.graph.node if "DFT" in n.op_type or "FFT" in n.op_type]


def test_onnx_export_on_a_finer_grid(ckpt_dir, tmp_path):
    pytest.importorskip("onnxruntime")
    from snakeop.operator.export import export_onnx, verify_onnx

    ck = load_checkpoint(ckpt_dir)
    path = export_onnx(ck, tmp_path / "op64.onnx", n_s=64)  # basis for S = 64 built at export
    assert verify_onnx(ck.model, path, n_s=64) <= 1e-5


def test_onnx_streaming_export_matches_torch_step(ckpt_dir, tmp_path):
    pytest.importorskip("onnxruntime")
    from snakeop.operator.export import export_onnx, read_onnx_metadata, verify_onnx_streaming

    ck = load_checkpoint(ckpt_dir)
    path = export_onnx(ck, tmp_path / "step.onnx", streaming=True)
    assert verify_onnx_streaming(ck.model, path, n_ticks=25, seed=3) <= 1e-5
    assert read_onnx_metadata(path)["streaming"] is True


def test_onnx_recurrent_export(tmp_path):
    pytest.importorskip("onnxruntime")
    from snakeop.operator.export import export_onnx

    torch.manual_seed(2)
    m = RecurrentPolicy(RecurrentConfig(hidden=8))
    with torch.no_grad():
        m.head.weight.normal_(0, 0.3)
    ck = Checkpoint(m.eval(), "recurrent", m.config, CHANNELS, normalisation_constants(SPEC), SPEC.joint_names,
                    SPEC.hash())
    export_onnx(ck, tmp_path / "rec.onnx")  # verify=True raises on a mismatch


@pytest.mark.parametrize("width,n_layers", [(24, 3), (64, 2), (16, 1), (16, 0)])
def test_fast_path_equals_torch(width, n_layers):
    cfg = OperatorConfig(width=width, n_layers=n_layers, activation="gelu" if width == 64 else "silu")
    m = _trained_like(cfg, seed=width)
    fast = FastOperator(m)
    rng = np.random.default_rng(0)
    seq = _window(rng, cfg, n=45)
    state = m.init_state(1)
    with torch.inference_mode():
        for t in range(45):
            u_fast = fast.step(seq[:, :, t])
            u_t, state = m.step(torch.from_numpy(seq[None, :, :, t]), state)
            np.testing.assert_allclose(u_fast, u_t[0].numpy(), atol=2e-5)
            if t + 1 >= cfg.window:
                win = seq[:, :, t + 1 - cfg.window:t + 1]
                ref = m(torch.from_numpy(win[None]))[0].numpy()
                np.testing.assert_allclose(fast.infer(win), ref, atol=2e-5)
                np.testing.assert_allclose(u_fast, ref, atol=2e-5)


@pytest.mark.parametrize("backend", ["torch", "fast", "onnx"])
def test_runtime_backends_agree(ckpt_dir, backend):
    if backend == "onnx":
        pytest.importorskip("onnxruntime")
    rt = OperatorRuntime(ckpt_dir, backend=backend)
    ref_model = load_checkpoint(ckpt_dir).model
    rng = np.random.default_rng(7)
    cfg = rt.config
    seq = _window(rng, cfg, n=30)
    for t in range(30):
        u = rt.step(seq[:, :, t]).copy()
    win = seq[:, :, -cfg.window:]
    with torch.inference_mode():
        ref = ref_model(torch.from_numpy(win[None]))[0].numpy()
    np.testing.assert_allclose(u, ref, atol=2e-5)
    np.testing.assert_allclose(rt.infer(win), ref, atol=2e-5)
    uj = rt.at_joints(ref)
    assert uj.shape == (3, SPEC.n_joints)
    for c in range(3):
        np.testing.assert_allclose(uj[c], np.interp(SPEC.joint_s, np.linspace(0, 1, 32), ref[c]), atol=1e-6)
    rt.reset()
    # after reset the streaming state is the all-missing history again
    u0 = rt.step(seq[:, :, 0]).copy()
    pad = np.zeros_like(win)
    pad[:, :, -1] = seq[:, :, 0]
    with torch.inference_mode():
        np.testing.assert_allclose(u0, ref_model(torch.from_numpy(pad[None]))[0].numpy(), atol=2e-5)


def test_runtime_rejects_unknown_backend(ckpt_dir):
    with pytest.raises(ValueError, match="backend"):
        OperatorRuntime(ckpt_dir, backend="cuda")


@pytest.mark.parametrize("backend", ["torch", "fast"])
def test_field_builder_to_runtime_streaming_matches_windows(ckpt_dir, backend):
    from snakeop.core.contract import Observation
    from snakeop.operator.fields import FieldBuilder

    rng = np.random.default_rng(11)
    fb = FieldBuilder(SPEC)
    rt = OperatorRuntime(ckpt_dir, backend=backend)
    ref = OperatorRuntime(ckpt_dir, backend="torch")
    for k in range(30):
        o = Observation(k / 80, rng.normal(0, 0.4, 15), rng.normal(0, 1, 15), rng.normal(0, 0.5, 15),
                        rng.normal(0, 3, (16, 3)) + [0, 0, 9.8], rng.uniform(0, 8, 16), np.ones(16, bool))
        if k == 12:
            o.pressure[:] = np.nan
        win = fb.update(o)
        u = rt.step(fb.latest)  # a strided view straight from the ring buffer
        np.testing.assert_allclose(u, ref.infer(win), atol=2e-5)


# ---- the shipped checkpoints (not random networks) ----------------------------------------

SHIPPED = Path(__file__).resolve().parents[1] / "src" / "snakeop" / "assets" / "checkpoints"


@pytest.fixture(scope="module")
def real_windows():
    """Proprioceptive field windows of a real traversal (fixed gait, κ 1.4 pipe, noisy sensors)."""
    from snakeop.core.contract import Observation
    from snakeop.control.fixed import fixed_serpenoid
    from snakeop.control.loop import LoopConfig, run_traversal
    from snakeop.dynamics.rig import Rig
    from snakeop.dynamics.scene import SceneParams, build_scene
    from snakeop.operator.fields import FieldBuilder

    rig = Rig(build_scene(SceneParams(clearance=1.4, length_m=1.0), SPEC), seed=3)
    tr = run_traversal(rig, fixed_serpenoid(), config=LoopConfig(time_limit_s=1.5), seed=3)
    log = tr.log
    fb = FieldBuilder(SPEC, window=load_checkpoint(SHIPPED / "gano_w48", spec=SPEC).config.window)  # 96 ticks
    wins = []
    for k in range(len(log["t"])):
        o = Observation(log["t"][k], log["obs_q"][k], log["obs_qd"][k], log["obs_current"][k],
                        log["obs_accel"][k], log["obs_pressure"][k], np.ones(SPEC.n_links, bool))
        w = fb.update(o)
        if k in (5, 40, 100, 119):  # partly filled histories and full windows
            wins.append(np.array(w, dtype=np.float32))
    return np.stack(wins)


@pytest.mark.parametrize("name", ["gano_w24", "gano_w48", "recurrent", "gano_w48_steer", "recurrent_steer",
                                  "gano_w48_steer_dart", "gano_w48_steer_bend"])
def test_onnx_parity_of_the_shipped_checkpoints(name, real_windows, tmp_path):
    pytest.importorskip("onnxruntime")
    import onnxruntime as ort

    from snakeop.operator.export import export_onnx

    ck = load_checkpoint(SHIPPED / name, spec=SPEC)
    assert ck.kind == ("recurrent" if name.startswith("recurrent") else "operator")
    path = export_onnx(ck, tmp_path / f"{name}.onnx")
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (inp,) = sess.get_inputs()
    got = sess.run(None, {inp.name: real_windows})[0]
    with torch.inference_mode():
        ref = ck.model.eval()(torch.from_numpy(real_windows)).numpy()
    # the operator outputs fields on its grid, the recurrent baseline per joint
    n_out = SPEC.n_joints if ck.kind == "recurrent" else ck.config.n_s
    assert got.shape == ref.shape == (len(real_windows), 4 if "steer" in name else 3, n_out)
    assert np.abs(ref).max() > 1e-3  # a trained net's corrections, not a dead output
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-5)


@pytest.mark.parametrize("name", ["gano_w24", "gano_w48", "gano_w48_steer"])
def test_onnx_streaming_parity_of_the_shipped_operators(name, real_windows, tmp_path):
    pytest.importorskip("onnxruntime")
    import onnxruntime as ort

    from snakeop.operator.export import export_onnx

    ck = load_checkpoint(SHIPPED / name, spec=SPEC)
    path = export_onnx(ck, tmp_path / f"{name}_step.onnx", streaming=True)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    names = [i.name for i in sess.get_inputs()]
    model = ck.model.eval()
    state = model.init_state(1)
    ort_state = [s.numpy().copy() for s in state]
    cols = real_windows[-1]  # the last full window, fed column by column
    for t in range(cols.shape[-1]):
        x = np.ascontiguousarray(cols[None, :, :, t])
        with torch.inference_mode():
            ref, state = model.step(torch.from_numpy(x), state)
        out = sess.run(None, dict(zip(names, [x, *ort_state])))
        ort_state = out[1:]
        np.testing.assert_allclose(out[0], ref.numpy(), rtol=0, atol=1e-5)
    # after a full window of columns the stream equals the window forward of the same data
    with torch.inference_mode():
        np.testing.assert_allclose(out[0], model(torch.from_numpy(cols[None])).numpy(), atol=2e-5)
