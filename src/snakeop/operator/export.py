"""ONNX export of the operator (and the recurrent baseline), verified against torch.

The default exported graph is the full-window forward: input ``field`` (B, C, S, T)
float32, output ``correction`` (B, K, S) for the operator or (B, K, n_joints) for the
recurrent baseline (K = 3, or 4 with the steering channel). ``streaming=True`` (operator only) exports one tick instead:
inputs ``column`` (1, C, S) and the temporal state ``state0..`` (see
`GaitOperator.init_state`), outputs ``correction`` and ``state0_out..``.

The model's joint names, channel list, normalisation constants, config and spec hash
travel in the ONNX ``metadata_props`` (all values JSON strings).

onnx / onnxruntime are optional dependencies (``pip install snakeop[onnx]``).
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from snakeop.operator.checkpoint import Checkpoint, CheckpointError, code_version

__all__ = ["ExportError", "export_onnx", "verify_onnx", "verify_onnx_streaming", "read_onnx_metadata",
           "INPUT_NAME", "OUTPUT_NAME", "COLUMN_NAME"]

INPUT_NAME = "field"
OUTPUT_NAME = "correction"
COLUMN_NAME = "column"
DEFAULT_OPSET = 17


class ExportError(RuntimeError):
    """The ONNX export failed or does not reproduce the torch model."""


class _Step(nn.Module):
    """One streaming tick of a `GaitOperator` as a stateless graph (state in, state out)."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, column: torch.Tensor, *state: torch.Tensor):
        u, new_state = self.model.step(column, list(state))
        return (u, *new_state)


def _metadata(ckpt: Checkpoint, streaming: bool = False) -> dict[str, str]:
    return {
        "snakeop.streaming": json.dumps(streaming),
        "snakeop.kind": ckpt.kind,
        "snakeop.config": json.dumps(ckpt.config.to_dict(), sort_keys=True),
        "snakeop.channels": json.dumps(list(ckpt.channels)),
        "snakeop.normalisation": json.dumps(ckpt.normalisation, sort_keys=True),
        "snakeop.joint_names": json.dumps(list(ckpt.joint_names)),
        "snakeop.spec_hash": ckpt.spec_hash,
        "snakeop.code_version": code_version(),
    }


def export_onnx(
    ckpt: Checkpoint,
    path: str | Path,
    *,
    opset: int = DEFAULT_OPSET,
    n_s: int | None = None,
    dynamic_batch: bool = True,
    streaming: bool = False,
    verify: bool = True,
    atol: float = 1e-5,
) -> Path:
    """Export a loaded checkpoint's model to ONNX with its metadata.

    Args:
        ckpt: a `Checkpoint` (from `load_checkpoint`, or built in memory).
        path: output ``.onnx`` file.
        opset: ONNX opset (>= 17).
        n_s: body-grid size of the exported graph (the config's ``n_s`` by default).
        dynamic_batch: export the batch dimension as dynamic (window graph only).
        streaming: export one streaming tick (batch 1) instead of the window forward.
        verify: run `verify_onnx` (needs onnxruntime) and raise on a mismatch.
        atol: absolute tolerance of the verification.

    Returns:
        The written path.
    """
    if opset < 17:
        raise ValueError(f"opset={opset} must be >= 17")
    import onnx

    model: nn.Module = ckpt.model.eval()
    cfg = ckpt.config
    n_s = cfg.n_s if n_s is None else n_s
    if ckpt.kind == "recurrent" and n_s != cfg.n_s:
        raise ValueError(f"the recurrent baseline has a fixed grid: n_s must be {cfg.n_s}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if streaming:
        if ckpt.kind != "operator":
            raise ValueError("streaming export supports the operator only (kind='operator')")
        state = model.init_state(1, n_s)
        module: nn.Module = _Step(model)
        args: tuple = (torch.zeros(1, cfg.n_channels, n_s), *state)
        names_in = [COLUMN_NAME] + [f"state{i}" for i in range(len(state))]
        names_out = [OUTPUT_NAME] + [f"state{i}_out" for i in range(len(state))]
        dyn = None
    else:
        module = model
        args = (torch.zeros(1, cfg.n_channels, n_s, cfg.window),)
        names_in, names_out = [INPUT_NAME], [OUTPUT_NAME]
        dyn = {INPUT_NAME: {0: "batch"}, OUTPUT_NAME: {0: "batch"}} if dynamic_batch else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            # The TorchScript-based exporter: deterministic for this small static graph.
            torch.onnx.export(module, args, str(path), input_names=names_in, output_names=names_out,
                              opset_version=opset, dynamic_axes=dyn, dynamo=False, do_constant_folding=True)
        except Exception as exc:  # pragma: no cover - exporter failure
            raise ExportError(f"torch.onnx.export failed: {exc}") from exc
    proto = onnx.load(str(path))
    for k, v in _metadata(ckpt, streaming).items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.checker.check_model(proto)
    onnx.save(proto, str(path))
    if verify and streaming:
        verify_onnx_streaming(model, path, n_s=n_s, atol=atol)
    elif verify:
        err = verify_onnx(model, path, n_s=n_s, atol=atol, batch=3 if dynamic_batch else 1)
        if err > atol:  # pragma: no cover - verify_onnx raises first
            raise ExportError(f"ONNX output differs from torch by {err:.3g} > atol={atol}")
    return path


def verify_onnx(model: nn.Module, path: str | Path, *, n_s: int | None = None, n_trials: int = 4,
                batch: int = 3, seed: int = 0, atol: float = 1e-5) -> float:
    """Max |onnxruntime − torch| over random field windows; raises `ExportError` above atol.

    Inputs are N(0, 1) values with masks drawn from {0, 1}, like real windows.
    """
    cfg = model.config
    n_s = cfg.n_s if n_s is None else n_s
    sess = onnx_session(path)
    rng = np.random.default_rng(seed)
    worst = 0.0
    half = cfg.n_channels // 2
    for _ in range(n_trials):
        x = rng.normal(size=(batch, cfg.n_channels, n_s, cfg.window)).astype(np.float32)
        x[:, half:] = rng.integers(0, 2, size=x[:, half:].shape)
        with torch.inference_mode():
            ref = model(torch.from_numpy(x)).numpy()
        got = sess.run([OUTPUT_NAME], {INPUT_NAME: x})[0]
        if got.shape != ref.shape:
            raise ExportError(f"ONNX output shape {got.shape} differs from torch {ref.shape}")
        worst = max(worst, float(np.abs(got - ref).max()))
    if worst > atol:
        raise ExportError(f"ONNX output differs from torch by {worst:.3g} > atol={atol}")
    return worst


def onnx_session(path: str | Path, *, n_threads: int = 1):
    """A single-threaded, sequential onnxruntime CPU session."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = n_threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def verify_onnx_streaming(model: nn.Module, path: str | Path, *, n_s: int | None = None, n_ticks: int = 30,
                          seed: int = 0, atol: float = 1e-5) -> float:
    """Max |onnxruntime − torch| of a streaming export over ``n_ticks`` random columns."""
    cfg = model.config
    n_s = cfg.n_s if n_s is None else n_s
    sess = onnx_session(path)
    rng = np.random.default_rng(seed)
    state = model.init_state(1, n_s)
    ort_state = [s.numpy().copy() for s in state]
    names = [i.name for i in sess.get_inputs()]
    worst = 0.0
    half = cfg.n_channels // 2
    for _ in range(n_ticks):
        x = rng.normal(size=(1, cfg.n_channels, n_s)).astype(np.float32)
        x[:, half:] = rng.integers(0, 2, size=x[:, half:].shape)
        with torch.inference_mode():
            ref, state = model.step(torch.from_numpy(x), state)
        out = sess.run(None, dict(zip(names, [x, *ort_state])))
        ort_state = out[1:]
        worst = max(worst, float(np.abs(out[0] - ref.numpy()).max()))
    if worst > atol:
        raise ExportError(f"streaming ONNX output differs from torch by {worst:.3g} > atol={atol}")
    return worst


def read_onnx_metadata(path: str | Path) -> dict[str, Any]:
    """The snakeop metadata of an exported model, JSON values decoded."""
    import onnx

    try:
        proto = onnx.load(str(path), load_external_data=False)
    except Exception as exc:
        raise CheckpointError(f"cannot read ONNX file {path}: {exc}") from exc
    out: dict[str, Any] = {}
    for p in proto.metadata_props:
        if p.key.startswith("snakeop."):
            key = p.key[len("snakeop."):]
            try:
                out[key] = json.loads(p.value)
            except json.JSONDecodeError:
                out[key] = p.value
    return out
