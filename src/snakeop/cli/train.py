"""``snakeop train``: the operator (and the recurrent baseline) from teacher datasets.

    snakeop train --data DATA [DATA ...] --out OUT [--width 48] [--epochs 60] [--recurrent] [--regimes R]
                  [--patience 8] [--amplitude joint|envelope] [--phase joint|lag]

Writes ``OUT/operator/`` (safetensors + config.json + calibration.json), optionally
``OUT/recurrent/``, the CSV training logs and ``OUT/train_summary.json``. Validation
holds out whole passage geometries (fixture × clearance band), never a random split.
Defaults are those of `OperatorConfig` and `TrainConfig`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from snakeop.cli._common import check_temporal, writable_dir
from snakeop.operator.model import OperatorConfig
from snakeop.operator.policies import ABLATIONS, AMPLITUDE_COORDINATES, PHASE_COORDINATES
from snakeop.operator.regimes import check_regimes
from snakeop.operator.train import FIT_LOSSES, TrainConfig
from snakeop.operator.workflow import PATIENCE, train_from_datasets

__all__ = ["add_arguments", "run"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = TrainConfig()
    p.add_argument("--data", nargs="+", required=True, help="dataset directories from `snakeop targets`")
    p.add_argument("--out", required=True)
    p.add_argument("--width", type=int, default=OperatorConfig().width, choices=[24, 48, 64])
    p.add_argument("--temporal-width", type=int, default=OperatorConfig().temporal_width,
                   help="the operator's temporal encoder: features per body point (default %(default)s)")
    p.add_argument("--temporal-kernel", type=int, default=OperatorConfig().temporal_kernel,
                   help="its causal kernel size; the dilations double until the window is spanned (default %(default)s)")
    p.add_argument("--epochs", type=int, default=d.epochs)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--recurrent", action="store_true", help="also train the recurrent baseline (same budget)")
    p.add_argument("--recurrent-only", action="store_true", help="train the recurrent baseline alone")
    p.add_argument("--lambda-r", type=float, default=d.lambda_r, help="Eq. 4 roughness weight λ_r")
    p.add_argument("--weight-decay", type=float, default=d.weight_decay)
    p.add_argument("--ablation", default="none", choices=list(ABLATIONS),
                   help="train without these input channels (the paper's ablation, retrained)")
    p.add_argument("--fit-loss", default=d.fit_loss, choices=list(FIT_LOSSES),
                   help="imitation penalty: mse (conditional mean of the labels) or l1 (conditional median)")
    p.add_argument("--regimes", type=int, default=1,
                   help="candidate fields of a regime head that commits to one (1: none; both networks)")
    p.add_argument("--patience", type=int, default=PATIENCE,
                   help="epochs without a validation improvement before stopping (≥ --epochs: the whole schedule)")
    p.add_argument("--amplitude", default="joint", choices=list(AMPLITUDE_COORDINATES),
                   help="the amplitude output: joint (Eq. 3's ΔA) or envelope (the amplitude that keeps the "
                        "wave's width when the phase correction changes the lag)")
    p.add_argument("--phase", default="joint", choices=list(PHASE_COORDINATES),
                   help="the phase output: joint (Eq. 3's Δφ, multiplied by the joint index) or lag (the local "
                        "lag between neighbouring joints, whose noise does not grow along the body)")
    p.add_argument("--clearance-head", action="store_true",
                   help="give the operator a clearance head (κ̂ from the body field, read by the correction head), "
                        "trained on the scene clearance of every stored window")
    p.add_argument("--quiet", action="store_true")


def run(args: argparse.Namespace) -> int:
    check_regimes(args.regimes)  # before any calibration or loading
    if args.patience < 1:
        raise ValueError(f"--patience must be a whole number of epochs ≥ 1, got {args.patience}")
    check_temporal(args)
    for dd in args.data:
        if not Path(dd).is_dir():
            raise ValueError(f"--data {dd} is not a dataset directory")
    writable_dir(args.out, "--out")
    res = train_from_datasets(args.data, args.out, width=args.width, epochs=args.epochs, seed=args.seed,
                              recurrent=args.recurrent or args.recurrent_only, operator=not args.recurrent_only,
                              progress=None if args.quiet else "tqdm",
                              lambda_r=args.lambda_r, weight_decay=args.weight_decay, ablation=args.ablation,
                              fit_loss=args.fit_loss, regimes=args.regimes, patience=args.patience,
                              amplitude=args.amplitude, phase=args.phase, clearance_head=args.clearance_head,
                              temporal_width=args.temporal_width, temporal_kernel=args.temporal_kernel)
    print(json.dumps(res, indent=2))
    return 0
