"""Checkpoints: tensors in safetensors, everything else in JSON (no pickle).

A checkpoint is a directory with two files:

- ``weights.safetensors``: the model's state dict (float32 tensors);
- ``config.json``: the model kind ("operator", "recurrent" or "clearance"), its architecture
  config, the field channel list, the normalisation constants, the joint names, the
  spec hash, the code version, the tensor shapes and the weights' SHA-256.

Loading rebuilds the model from the config and checks every tensor name and shape,
the channel list and (if given) the spec and an expected config; any mismatch or a
corrupt file raises `CheckpointError` naming what is wrong.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from snakeop.core.provenance import code_version, sha256_file
from snakeop.core.spec import SnakeSpec
from snakeop.operator.clearance import ClearanceConfig, ClearanceNet
from snakeop.operator.fields import CHANNELS, normalisation_constants
from snakeop.operator.model import GaitOperator, OperatorConfig
from snakeop.operator.recurrent import RecurrentConfig, RecurrentPolicy

__all__ = ["CheckpointError", "Checkpoint", "save_checkpoint", "load_checkpoint", "code_version", "build_model",
           "WEIGHTS_FILE", "CONFIG_FILE"]

FORMAT = "snakeop.operator.checkpoint"
FORMAT_VERSION = 1
WEIGHTS_FILE = "weights.safetensors"
CONFIG_FILE = "config.json"
_KINDS = {"operator": (GaitOperator, OperatorConfig), "recurrent": (RecurrentPolicy, RecurrentConfig),
          "clearance": (ClearanceNet, ClearanceConfig)}


class CheckpointError(ValueError):
    """A checkpoint is missing, corrupt or does not match what the caller expects."""


def build_model(kind: str, config: OperatorConfig | RecurrentConfig) -> nn.Module:
    """A fresh model of ``kind`` ("operator" / "recurrent") from its config."""
    if kind not in _KINDS:
        raise CheckpointError(f"unknown model kind {kind!r} (valid: {', '.join(_KINDS)})")
    cls, cfg_cls = _KINDS[kind]
    if not isinstance(config, cfg_cls):
        raise CheckpointError(f"kind {kind!r} needs a {cfg_cls.__name__}, got {type(config).__name__}")
    return cls(config)


def _kind_of(model: nn.Module) -> str:
    for kind, (cls, _) in _KINDS.items():
        if isinstance(model, cls):
            return kind
    raise CheckpointError(f"cannot checkpoint a {type(model).__name__}: expected GaitOperator, RecurrentPolicy or "
                          f"ClearanceNet")


@dataclass
class Checkpoint:
    """A loaded checkpoint.

    Attributes:
        model: the rebuilt model (eval mode, float32, CPU).
        kind: "operator", "recurrent" or "clearance".
        config: its architecture config.
        channels: the field channel names the model was trained on.
        normalisation: the field normalisation constants (units in the keys).
        joint_names: the robot's joint names.
        spec_hash: `SnakeSpec.hash()` of the robot.
        meta: the whole JSON document (code version, extra, ...).
    """

    model: nn.Module
    kind: str
    config: Any
    channels: tuple[str, ...]
    normalisation: dict[str, float]
    joint_names: tuple[str, ...]
    spec_hash: str
    meta: dict[str, Any] = field(default_factory=dict)


def save_checkpoint(
    model: nn.Module,
    path: str | Path,
    *,
    spec: SnakeSpec,
    channels: tuple[str, ...] = CHANNELS,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write ``model`` to the checkpoint directory ``path`` (created if needed).

    Args:
        model: a `GaitOperator`, `RecurrentPolicy` or `ClearanceNet`.
        path: checkpoint directory.
        spec: the robot (joint names, normalisation constants and hash are stored).
        channels: the field channel list of the model's input.
        extra: JSON-serialisable extra information (training summary, ...).

    Returns:
        The checkpoint directory.
    """
    from safetensors.torch import save_file

    kind = _kind_of(model)
    if len(channels) != model.config.n_channels:
        raise CheckpointError(f"{len(channels)} channel names given, the model has n_channels={model.config.n_channels}")
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().to("cpu", torch.float32).contiguous() for k, v in model.state_dict().items()}
    wpath = path / WEIGHTS_FILE
    save_file(tensors, str(wpath), metadata={"format": FORMAT, "kind": kind})
    doc = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "kind": kind,
        "config": model.config.to_dict(),
        "channels": list(channels),
        "normalisation": normalisation_constants(spec),
        "joint_names": list(spec.joint_names),
        "spec_hash": spec.hash(),
        "code_version": code_version(),
        "tensors": {k: list(v.shape) for k, v in tensors.items()},
        "weights_sha256": sha256_file(wpath),
        "extra": extra or {},
    }
    try:
        text = json.dumps(doc, indent=2, sort_keys=True)
    except TypeError as exc:
        raise CheckpointError(f"extra must be JSON-serialisable: {exc}") from exc
    (path / CONFIG_FILE).write_text(text)
    return path


def load_checkpoint(
    path: str | Path,
    *,
    spec: SnakeSpec | None = None,
    expect_config: OperatorConfig | RecurrentConfig | None = None,
    expect_kind: str | None = None,
    channels: tuple[str, ...] | None = CHANNELS,
) -> Checkpoint:
    """Load and verify a checkpoint directory written by `save_checkpoint`.

    Args:
        path: checkpoint directory.
        spec: if given, the checkpoint's spec hash must match it.
        expect_config: if given, the stored architecture config must equal it.
        expect_kind: if given, "operator", "recurrent" or "clearance".
        channels: the field channel list the caller will feed (None: do not check).

    Returns:
        The `Checkpoint`, its model in eval mode.

    Raises:
        CheckpointError: missing/corrupt files or any mismatch (named in the message).
    """
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    cpath, wpath = path / CONFIG_FILE, path / WEIGHTS_FILE
    for p in (cpath, wpath):
        if not p.is_file():
            raise CheckpointError(f"checkpoint {path}: missing file {p.name}")
    try:
        doc = json.loads(cpath.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"checkpoint {path}: corrupt {CONFIG_FILE}: {exc}") from exc
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path}: {CONFIG_FILE} is not a snakeop operator checkpoint")
    if doc.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {path}: format_version {doc.get('format_version')!r}, "
                              f"this code reads {FORMAT_VERSION}")
    required = ("kind", "config", "channels", "normalisation", "joint_names", "spec_hash", "tensors", "weights_sha256")
    missing = [k for k in required if k not in doc]
    if missing:
        raise CheckpointError(f"checkpoint {path}: {CONFIG_FILE} lacks {', '.join(missing)}")
    kind = doc["kind"]
    if kind not in _KINDS:
        raise CheckpointError(f"checkpoint {path}: unknown kind {kind!r}")
    if expect_kind is not None and kind != expect_kind:
        raise CheckpointError(f"checkpoint {path}: kind mismatch: stored {kind!r}, expected {expect_kind!r}")
    cfg_cls = _KINDS[kind][1]
    try:
        config = cfg_cls.from_dict(doc["config"])
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"checkpoint {path}: invalid config: {exc}") from exc
    if expect_config is not None and config != expect_config:
        want = expect_config.to_dict()
        got = config.to_dict()
        diff = [f"{k}: stored {got.get(k)!r}, expected {want.get(k)!r}" for k in sorted(set(want) | set(got))
                if got.get(k) != want.get(k)]
        raise CheckpointError(f"checkpoint {path}: config mismatch: " + "; ".join(diff or ["config type"]))
    if spec is not None and doc["spec_hash"] != spec.hash():
        raise CheckpointError(f"checkpoint {path}: spec mismatch: stored spec_hash {doc['spec_hash']}, "
                              f"given spec hashes to {spec.hash()}")
    if channels is not None and tuple(doc["channels"]) != tuple(channels):
        raise CheckpointError(f"checkpoint {path}: channel list mismatch: stored {doc['channels']}, "
                              f"expected {list(channels)}")
    if spec is not None and tuple(doc["joint_names"]) != spec.joint_names:
        raise CheckpointError(f"checkpoint {path}: joint names mismatch")
    try:
        tensors = load_file(str(wpath))
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"checkpoint {path}: corrupt {WEIGHTS_FILE}: {exc}") from exc

    model = build_model(kind, config)
    expected = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    missing_t = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    if missing_t or unexpected:
        raise CheckpointError(f"checkpoint {path}: tensor mismatch: missing {missing_t}, unexpected {unexpected}")
    for k, shp in expected.items():
        if tuple(tensors[k].shape) != shp:
            raise CheckpointError(f"checkpoint {path}: shape mismatch for tensor {k!r}: stored "
                                  f"{tuple(tensors[k].shape)}, the config needs {shp}")
    sha = sha256_file(wpath)
    if sha != doc["weights_sha256"]:
        raise CheckpointError(f"checkpoint {path}: {WEIGHTS_FILE} is corrupt (sha256 {sha[:12]}… differs from "
                              f"the recorded {str(doc['weights_sha256'])[:12]}…)")
    model.load_state_dict(tensors, strict=True)
    model.eval()
    return Checkpoint(
        model=model,
        kind=kind,
        config=config,
        channels=tuple(doc["channels"]),
        normalisation=dict(doc["normalisation"]),
        joint_names=tuple(doc["joint_names"]),
        spec_hash=doc["spec_hash"],
        meta=doc,
    )
