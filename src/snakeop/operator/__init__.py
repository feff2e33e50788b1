"""The gait-adaptive neural operator: fields, network, training, checkpoints, export, runtime.

Data flow: `Observation` stream → `FieldBuilder` (calibrated, normalised, filtered,
ring-buffered fields x(s, τ)) → `GaitOperator` (Eq. 2) → bounded correction field
u(s) = (ΔA, Δφ, Δk), trained by `train_operator` (Eq. 4), saved by `save_checkpoint`,
exported by `export_onnx` and run in the 80 Hz loop by `OperatorRuntime`. The
recurrent-policy baseline (`RecurrentPolicy`) shares the data, training and output head.
"""

from snakeop.operator.checkpoint import Checkpoint, CheckpointError, load_checkpoint, save_checkpoint
from snakeop.operator.fields import (
    CHANNELS, INERTIAL_CHANNELS, N_CHANNELS, PRESSURE_CHANNELS, VALUE_CHANNELS, Calibration, FieldBuilder,
    body_grid, normalisation_constants,
)
from snakeop.operator.model import OUTPUT_CHANNELS, GaitOperator, OperatorConfig, SpectralConv, spectral_basis
from snakeop.operator.recurrent import RecurrentConfig, RecurrentPolicy, grid_to_joints
from snakeop.operator.runtime import FastOperator, OperatorRuntime
from snakeop.operator.train import (
    OperatorDataset, TrainConfig, TrainResult, composite_loss, merge_training_sets, split_by_fixture, train_operator,
    train_recurrent, training_set_from_arrays,
)

__all__ = [
    "CHANNELS", "VALUE_CHANNELS", "N_CHANNELS", "PRESSURE_CHANNELS", "INERTIAL_CHANNELS", "OUTPUT_CHANNELS",
    "Calibration", "FieldBuilder", "body_grid", "normalisation_constants",
    "OperatorConfig", "GaitOperator", "SpectralConv", "spectral_basis",
    "RecurrentConfig", "RecurrentPolicy", "grid_to_joints",
    "Checkpoint", "CheckpointError", "save_checkpoint", "load_checkpoint",
    "OperatorRuntime", "FastOperator",
    "OperatorDataset", "TrainConfig", "TrainResult", "composite_loss", "merge_training_sets", "split_by_fixture",
    "train_operator", "train_recurrent", "training_set_from_arrays",
    "export_onnx", "verify_onnx", "read_onnx_metadata",
]


def __getattr__(name):  # export needs onnx (optional): import it on first use
    if name in ("export_onnx", "verify_onnx", "read_onnx_metadata"):
        from snakeop.operator import export  # lazy: export needs onnx, an optional dependency

        return getattr(export, name)
    raise AttributeError(f"module 'snakeop.operator' has no attribute {name!r}")
