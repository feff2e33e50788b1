"""``snakeop crossval``: the students cross-validated over geometry groups, against the trivial predictors.

    snakeop crossval --data DATA [DATA ...] --out OUT [--folds 5] [--width 48] [--epochs 30]
                     [--patience 30] [--lr 2e-3[,5e-4,...]] [--no-recurrent] [--workers 2]

Every geometry group (fixture × clearance band) is a test group once; each fold trains on
the other folds' groups alone, early stopping on an inner split of them, and scores its
test windows beside the zero, constant-mean and nearest-κ predictors
(`snakeop.experiments.crossval`). Writes ``OUT/folds.json``, ``OUT/fold_<i>/`` and
``OUT/crossval.json``; a killed run resumes from the folds that finished.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from snakeop.cli._common import check_temporal, listed, writable_dir
from snakeop.operator.model import OperatorConfig
from snakeop.operator.train import TrainConfig

__all__ = ["add_arguments", "run"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", nargs="+", required=True, help="dataset directories from `snakeop targets`")
    p.add_argument("--out", required=True, help="run directory (resumed if it holds the same plan)")
    p.add_argument("--folds", type=int, default=5, help="folds over the geometry groups (default 5)")
    p.add_argument("--width", type=int, default=OperatorConfig().width, choices=[24, 48, 64])
    p.add_argument("--temporal-width", type=int, default=OperatorConfig().temporal_width,
                   help="the operator's temporal encoder: features per body point (default %(default)s)")
    p.add_argument("--temporal-kernel", type=int, default=OperatorConfig().temporal_kernel,
                   help="its causal kernel size; the dilations double until the window is spanned (default %(default)s)")
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--patience", type=int, default=30, help="epochs without an inner-validation gain (default: "
                                                            "the whole schedule, as the shipped students)")
    p.add_argument("--seed", type=int, default=2, help="the fold deal and every fold's training seed")
    p.add_argument("--lr", default=None, help="Adam learning rate, or several comma-separated: each fold trains "
                                              "each and keeps, per student, the best on its inner validation")
    p.add_argument("--weight-decay", type=float, default=TrainConfig().weight_decay)
    p.add_argument("--clearance-head", action="store_true", help="the operator with the clearance head")
    p.add_argument("--no-recurrent", action="store_true", help="cross-validate the operator alone")
    p.add_argument("--recurrent-only", action="store_true", help="cross-validate the recurrent baseline alone")
    p.add_argument("--workers", type=int, default=1, help="folds trained at once (local process pool)")
    p.add_argument("--n-boot", type=int, default=2000, help="bootstrap resamples of the summary's intervals")


def run(args: argparse.Namespace) -> int:
    if args.no_recurrent and args.recurrent_only:
        raise ValueError("--no-recurrent and --recurrent-only leave nothing to cross-validate")
    for name in ("folds", "epochs", "patience", "workers", "n_boot"):
        lo = 2 if name == "folds" else 1
        if getattr(args, name) < lo:
            raise ValueError(f"--{name.replace('_', '-')} must be ≥ {lo}, got {getattr(args, name)}")
    if args.seed < 0:
        raise ValueError(f"--seed must be ≥ 0, got {args.seed}")
    if not 0.0 <= args.weight_decay <= 10.0:
        raise ValueError(f"--weight-decay must be in [0, 10], got {args.weight_decay}")
    check_temporal(args)
    lrs = None if args.lr is None else listed(args.lr, "--lr", float)
    if lrs and any(not 0.0 < x <= 10.0 for x in lrs):
        raise ValueError(f"--lr {args.lr!r}: learning rates must lie in (0, 10]")
    for d in args.data:
        if not Path(d).is_dir():
            raise ValueError(f"--data {d} is not a dataset directory")
    writable_dir(args.out, "--out")
    from snakeop.experiments.crossval import cross_validate  # after the checks: torch and MuJoCo load here

    summary = cross_validate(args.data, args.out, folds=args.folds, seed=args.seed, width=args.width,
                             epochs=args.epochs, patience=args.patience, operator=not args.recurrent_only,
                             recurrent=not args.no_recurrent, weight_decay=args.weight_decay,
                             clearance_head=args.clearance_head, lrs=lrs, temporal_width=args.temporal_width,
                             temporal_kernel=args.temporal_kernel, workers=args.workers, n_boot=args.n_boot,
                             command=args.command_line)
    brief = {k: v for k, v in summary.items() if k in ("n_labels", "n_scenes", "n_test_windows", "n_test_groups")}
    for kind in ("operator", "recurrent"):
        if kind in summary:
            s = summary[kind]
            brief[kind] = {"fit": s["fit"], "vs_nearest_kappa_by_group": s["paired"]["nearest_kappa"]["geometry_groups"]}
    print(json.dumps(brief, indent=2))
    return 0
