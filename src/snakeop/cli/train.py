"""``snakeop train``: the operator (and the recurrent baseline) from teacher datasets.

    snakeop train --data DATA [DATA ...] --out OUT [--width 48] [--epochs 40] [--recurrent]

Writes ``OUT/operator/`` (safetensors + config.json + calibration.json), optionally
``OUT/recurrent/``, the CSV training logs and ``OUT/train_summary.json``. Validation
holds out whole passage geometries (fixture × clearance band), never a random split.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from snakeop.core.bounds import CorrectionBounds
from snakeop.core.spec import SnakeSpec
from snakeop.operator.from_targets import GEOMETRY_GROUP, calibration_routine, load_training_set
from snakeop.operator.model import OperatorConfig
from snakeop.operator.recurrent import RecurrentConfig
from snakeop.operator.train import TrainConfig, train_operator, train_recurrent

__all__ = ["register", "train_from_datasets"]


def train_from_datasets(data: list[str], out: str | Path, *, width: int = 48, epochs: int = 40, seed: int = 0,
                        recurrent: bool = False, progress=None, batch_size: int = 64, lambda_r: float = 1e-3,
                        weight_decay: float = 0.0) -> dict:
    import numpy as np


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


def cmd_train(args) -> int:
    res = train_from_datasets(args.data, args.out, width=args.width, epochs=args.epochs, seed=args.seed,
                              recurrent=args.recurrent, progress=None if args.quiet else "tqdm",
                              lambda_r=args.lambda_r, weight_decay=args.weight_decay)
    print(json.dumps(res, indent=2))
    return 0


def register(sub) -> None:
    p = sub.add_parser("train", help="train the operator (and the recurrent baseline) on teacher datasets")
    p.add_argument("--data", nargs="+", required=True, help="dataset directories from `snakeop targets`")
    p.add_argument("--out", required=True)
    p.add_argument("--width", type=int, default=48, choices=[24, 48, 64])
    p.add_argument("--epochs", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--recurrent", action="store_true", help="also train the recurrent baseline (same budget)")
    p.add_argument("--lambda-r", type=float, default=1e-3, help="Eq. 4 roughness weight λ_r")
    p.add_argument("--weight-decay", type=float, default=0.0)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(fn=cmd_train)
