"""ONNX export of the operator (and the recurrent baseline), verified against torch.

The exported graph is the full-window forward: input ``field`` (B, C, S, T) float32,
output ``correction`` (B, 3, S) for the operator or (B, 3, n_joints) for the recurrent
baseline. The model's joint names, channel list, normalisation constants, config and
spec hash travel in the ONNX ``metadata_props`` (all values JSON strings).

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

__all__ = ["ExportError", "export_onnx", "verify_onnx", "read_onnx_metadata", "INPUT_NAME", "OUTPUT_NAME"]

INPUT_NAME = "field"
OUTPUT_NAME = "correction"
DEFAULT_OPSET = 17


class ExportError(RuntimeError):
    """The ONNX export failed or does not reproduce the torch model."""


def _metadata(ckpt: Checkpoint) -> dict[str, str]:
    return {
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
    verify: bool = True,
    atol: float = 1e-5,
) -> Path:
    """Export a loaded checkpoint's model to ONNX with its metadata.

    Args:
        ckpt: a `Checkpoint` (from `load_checkpoint`, or built in memory).
        path: output ``.onnx`` file.
        opset: ONNX opset (>= 17).
        n_s: body-grid size of the exported graph (the config's ``n_s`` by default).
        dynamic_batch: export the batch dimension as dynamic.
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
    dummy = torch.zeros(1, cfg.n_channels, n_s, cfg.window)
    dyn = {INPUT_NAME: {0: "batch"}, OUTPUT_NAME: {0: "batch"}} if dynamic_batch else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            # The TorchScript-based exporter: deterministic for this small static graph.
            torch.onnx.export(model, (dummy,), str(path), input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
                              opset_version=opset, dynamic_axes=dyn, dynamo=False, do_constant_folding=True)
        except Exception as exc:  # pragma: no cover - exporter failure
            raise ExportError(f"torch.onnx.export failed: {exc}") from exc
    proto = onnx.load(str(path))
    for k, v in _metadata(ckpt).items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.checker.check_model(proto)
    onnx.save(proto, str(path))
    if verify:
        err = verify_onnx(model, path, n_s=n_s, atol=atol, batch=3 if dynamic_batch else 1)
        if err > atol:  # pragma: no cover - verify_onnx raises first
            raise ExportError(f"ONNX output differs from torch by {err:.3g} > atol={atol}")
    return path


def verify_onnx(model: nn.Module, path: str | Path, *, n_s: int | None = None, n_trials: int = 4,
                batch: int = 3, seed: int = 0, atol: float = 1e-5) -> float:
    """Max |onnxruntime − torch| over random field windows; raises `ExportError` above atol.

    Inputs are N(0, 1) values with masks drawn from {0, 1}, like real windows.
    """
    import onnxruntime as ort

    cfg = model.config
    n_s = cfg.n_s if n_s is None else n_s
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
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
