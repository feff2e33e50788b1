"""``snakeop clearance``: the clearance estimator from free supervision (no teacher).

    snakeop clearance --data DATA --out CKPT [--episodes 800] [--workers 2] [--epochs 30] [--quantile 0.05]
                      [--extra-data DIR ...] [--estimator CKPT] [--capped-prob P] [--estimator-prob P]

Collects (or resumes) ``--episodes`` driven rollouts with the true width under the body
into ``--data`` (one file an episode, `snakeop.experiments.clearance`), then trains the
estimator on every episode under ``--data`` (and any ``--extra-data``) and writes its
checkpoint to ``--out`` with the validation table (held-out episodes) in its config and
the data's card (``DATA_CARD.md``: samples per scene kind × κ band, drivers, cost).
``--episodes 0`` only trains. Prints the validation summary as JSON.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from snakeop.cli._common import backend_arguments, progress, writable_dir
from snakeop.experiments.clearance import (ClearanceDataConfig, clearance_card, collect_clearance_data,
                                           load_clearance_data)
from snakeop.operator.clearance import ClearanceConfig
from snakeop.operator.clearance_train import ClearanceTrainConfig, train_clearance

__all__ = ["add_arguments", "run"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="episode directory (collected into, resumable)")
    p.add_argument("--extra-data", nargs="*", default=[], help="more episode directories to train on")
    p.add_argument("--out", required=True, help="checkpoint directory to write")
    p.add_argument("--episodes", type=int, default=800, help="episodes to have in --data (0: train only)")
    p.add_argument("--seed", type=int, default=11, help="scene seed of the collected episodes")
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--quantile", type=float, default=0.05,
                   help="τ: the estimate is exceeded by the true clearance with probability 1 − τ")
    p.add_argument("--train-seed", type=int, default=0)
    p.add_argument("--estimator", default=None,
                   help="a clearance checkpoint whose own estimate bounds the wave in a share of the collected "
                        "episodes (DAgger for the estimator)")
    p.add_argument("--capped-prob", type=float, default=None,
                   help="share of episodes with a width bound (default 0.5, 0.8 with --estimator)")
    p.add_argument("--estimator-prob", type=float, default=0.7,
                   help="with --estimator: share of the bounded episodes bounded by its estimate")
    backend_arguments(p, workers_default=1)


def run(args: argparse.Namespace) -> int:
    if args.backend != "local":
        raise ValueError("snakeop clearance runs on the local pool (--backend local)")
    cfg = ClearanceConfig(quantile=args.quantile)  # every value checked before any work
    capped = args.capped_prob if args.capped_prob is not None else (0.8 if args.estimator else 0.5)
    data_cfg = ClearanceDataConfig(n_episodes=args.episodes, seed=args.seed, features=cfg, capped_prob=capped,
                                   estimator=args.estimator, estimator_prob=args.estimator_prob)
    train_cfg = ClearanceTrainConfig(epochs=args.epochs, seed=args.train_seed)
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    writable_dir(args.out, "--out")
    writable_dir(args.data, "--data")
    if args.episodes:
        counts = collect_clearance_data(args.data, data_cfg, workers=args.workers or 1,
                                        progress=progress(args, "clearance episodes"))
        print(json.dumps(counts))
    data = load_clearance_data([args.data, *args.extra_data])
    summary = train_clearance(data, args.out, config=cfg, train=train_cfg, log=None)
    (Path(args.out) / "DATA_CARD.md").write_text(clearance_card(data))
    print(json.dumps({k: summary[k] for k in ("n_episodes", "n_train", "n_val", "best_epoch", "val",
                                              "val_constant_quantile")}, indent=1))
    return 0
