"""From teacher datasets to shipped checkpoints: the training workflow as one function.

    train_from_datasets(["data/targets"], "data/train", width=48, recurrent=True)

Writes ``OUT/operator/`` (safetensors + config.json + calibration.json), optionally
``OUT/recurrent/``, the CSV training logs and ``OUT/train_summary.json``. Validation
holds out whole passage geometries (fixture × clearance band), never a random split.
The output scaling of both networks is the one `CorrectionBounds`.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Sequence

import numpy as np

from snakeop.core.bounds import CorrectionBounds
from snakeop.core.spec import SnakeSpec
from snakeop.operator.from_targets import GEOMETRY_GROUP, calibration_routine, load_training_set
from snakeop.operator.model import OperatorConfig
from snakeop.operator.recurrent import RecurrentConfig
from snakeop.operator.train import TrainConfig, train_operator, train_recurrent

__all__ = ["train_from_datasets"]


def train_from_datasets(data: Sequence[str | Path], out: str | Path, *, spec: SnakeSpec | None = None,
                        width: int | None = None, epochs: int | None = None, seed: int = 0, recurrent: bool = False,
                        progress=None, batch_size: int | None = None, lambda_r: float | None = None,
                        weight_decay: float | None = None, bounds: CorrectionBounds | None = None,
                        min_scenes_per_group: int = 2) -> dict:
    """Calibrate, load the datasets, train the operator (and optionally the GRU), save checkpoints.

    Args:
        data: dataset directories written by `snakeop.experiments.targets.generate_targets`.
        out: output directory (created).
        spec: the robot (default `SnakeSpec()`); the datasets must have been made with it.
        width, epochs, seed, batch_size, lambda_r, weight_decay: training settings; None takes the
            defaults of `OperatorConfig` and `TrainConfig`.
        recurrent: also train the recurrent baseline on the same data and budget.
        progress: None, ``"tqdm"`` or a callable (see `train_operator`).
        bounds: output scaling of both networks (default `CorrectionBounds()`).
        min_scenes_per_group: a held-out geometry group must hold this many scenes.

    The summary holds, beside each model's validation fit, the trivial predictors (zero,
    constant training mean, nearest-κ training scene) on the same validation windows.

    Returns:
        The summary also written to ``out/train_summary.json`` (paths relative to ``out``).
    """
    d = TrainConfig()
    width = OperatorConfig().width if width is None else width
    epochs = d.epochs if epochs is None else epochs
    batch_size = d.batch_size if batch_size is None else batch_size
    lambda_r = d.lambda_r if lambda_r is None else lambda_r
    weight_decay = d.weight_decay if weight_decay is None else weight_decay
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    spec = spec or SnakeSpec()
    b = bounds or CorrectionBounds()
    cal = calibration_routine(spec, seed=seed)
    cal.save(out / "calibration.json")
    ds = load_training_set([str(d) for d in data], spec, cal)
    scaling = dict(max_delta_amplitude_rad=b.amp_rad, max_delta_phase_rad=b.phase_rad,
                   max_delta_impedance=b.impedance)
    groups = np.unique(ds.context[GEOMETRY_GROUP])
    tc = TrainConfig(epochs=epochs, batch_size=batch_size, split_by=(GEOMETRY_GROUP,), val_fraction=0.25, patience=8,
                     lambda_r=lambda_r, weight_decay=weight_decay, min_scenes_per_group=min_scenes_per_group)
    summary = {"n_samples": int(len(ds.U)), "n_geometry_groups": int(len(groups)),
               "datasets": [Path(d).name for d in data]}
    res = train_operator(ds, OperatorConfig(width=width, **scaling), seed=seed, out_dir=out, train=tc, spec=spec,
                         progress=progress)
    shutil.copy(out / "calibration.json", res.checkpoint_dir / "calibration.json")
    summary["operator"] = {"checkpoint": _rel(res.checkpoint_dir, out), "best_epoch": res.best_epoch,
                           "best_val": res.best_val, "val_groups": [str(g) for g in res.val_groups],
                           "val_fit": res.history[res.best_epoch - 1]["val_fit"], "val_baselines": res.val_baselines}
    if recurrent:
        rr = train_recurrent(ds, RecurrentConfig(**scaling), seed=seed, out_dir=out, train=tc, spec=spec,
                             progress=progress)
        shutil.copy(out / "calibration.json", rr.checkpoint_dir / "calibration.json")
        summary["recurrent"] = {"checkpoint": _rel(rr.checkpoint_dir, out), "best_epoch": rr.best_epoch,
                                "best_val": rr.best_val, "val_fit": rr.history[rr.best_epoch - 1]["val_fit"],
                                "val_baselines": rr.val_baselines}
    (out / "train_summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _rel(path: Path, root: Path) -> str:
    try:
        return str(Path(path).resolve().relative_to(root.resolve()))
    except ValueError:
        return Path(path).name
