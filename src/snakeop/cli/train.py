"""``snakeop train``: the operator (and the recurrent baseline) from teacher datasets.

    snakeop train --data DATA [DATA ...] --out OUT [--width 48] [--epochs 60] [--recurrent]

Writes ``OUT/operator/`` (safetensors + config.json + calibration.json), optionally
``OUT/recurrent/``, the CSV training logs and ``OUT/train_summary.json``. Validation
holds out whole passage geometries (fixture × clearance band), never a random split.
Defaults are those of `OperatorConfig` and `TrainConfig`.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from snakeop.cli._common import writable_dir

__all__ = ["add_arguments", "run", "train_from_datasets"]


def train_from_datasets(data: list[str], out: str | Path, *, width: int | None = None, epochs: int | None = None,
                        seed: int = 0, recurrent: bool = False, progress=None, batch_size: int | None = None,
                        lambda_r: float | None = None, weight_decay: float | None = None) -> dict:
    """Train from dataset directories into ``out``; None arguments take the config classes' defaults."""
    import numpy as np

    from snakeop.core.bounds import CorrectionBounds
    from snakeop.core.spec import SnakeSpec
    from snakeop.operator.from_targets import GEOMETRY_GROUP, calibration_routine, load_training_set
    from snakeop.operator.model import OperatorConfig
    from snakeop.operator.recurrent import RecurrentConfig
    from snakeop.operator.train import TrainConfig, train_operator, train_recurrent

    d = TrainConfig()
    width = OperatorConfig().width if width is None else width
    epochs = d.epochs if epochs is None else epochs
    batch_size = d.batch_size if batch_size is None else batch_size
    lambda_r = d.lambda_r if lambda_r is None else lambda_r
    weight_decay = d.weight_decay if weight_decay is None else weight_decay

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    spec = SnakeSpec()
    cal = calibration_routine(spec, seed=seed)
    cal.save(out / "calibration.json")
    ds = load_training_set(data, spec, cal)
    b = CorrectionBounds()
    bounds = dict(max_delta_amplitude_rad=b.amp_rad, max_delta_phase_rad=b.phase_rad, max_delta_impedance=1.0)
    groups = np.unique(ds.context[GEOMETRY_GROUP])
    tc = TrainConfig(epochs=epochs, batch_size=batch_size, split_by=(GEOMETRY_GROUP,), val_fraction=0.25, patience=8,
                     lambda_r=lambda_r, weight_decay=weight_decay)
    summary = {"n_samples": int(len(ds.U)), "n_geometry_groups": int(len(groups)), "datasets": list(map(str, data))}
    res = train_operator(ds, OperatorConfig(width=width, **bounds), seed=seed, out_dir=out, train=tc, spec=spec,
                         progress=progress)
    shutil.copy(out / "calibration.json", res.checkpoint_dir / "calibration.json")
    summary["operator"] = {"checkpoint": str(res.checkpoint_dir), "best_epoch": res.best_epoch,
                           "best_val": res.best_val, "val_groups": [str(g) for g in res.val_groups]}
    if recurrent:
        rr = train_recurrent(ds, RecurrentConfig(**bounds), seed=seed, out_dir=out, train=tc, spec=spec,
                             progress=progress)
        shutil.copy(out / "calibration.json", rr.checkpoint_dir / "calibration.json")
        summary["recurrent"] = {"checkpoint": str(rr.checkpoint_dir), "best_epoch": rr.best_epoch,
                                "best_val": rr.best_val}
    (out / "train_summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def add_arguments(p: argparse.ArgumentParser) -> None:
    from snakeop.operator.model import OperatorConfig
    from snakeop.operator.train import TrainConfig

    d = TrainConfig()
    p.add_argument("--data", nargs="+", required=True, help="dataset directories from `snakeop targets`")
    p.add_argument("--out", required=True)
    p.add_argument("--width", type=int, default=OperatorConfig().width, choices=[24, 48, 64])
    p.add_argument("--epochs", type=int, default=d.epochs)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--recurrent", action="store_true", help="also train the recurrent baseline (same budget)")
    p.add_argument("--lambda-r", type=float, default=d.lambda_r, help="Eq. 4 roughness weight λ_r")
    p.add_argument("--weight-decay", type=float, default=d.weight_decay)
    p.add_argument("--quiet", action="store_true")


def run(args: argparse.Namespace) -> int:
    for dd in args.data:
        if not Path(dd).is_dir():
            raise ValueError(f"--data {dd} is not a dataset directory")
    writable_dir(args.out, "--out")
    res = train_from_datasets(args.data, args.out, width=args.width, epochs=args.epochs, seed=args.seed,
                              recurrent=args.recurrent, progress=None if args.quiet else "tqdm",
                              lambda_r=args.lambda_r, weight_decay=args.weight_decay)
    print(json.dumps(res, indent=2))
    return 0
