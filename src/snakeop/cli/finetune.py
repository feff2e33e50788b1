"""``snakeop finetune``: Eq. 4 in closed loop — RWR pairs from the student, then fine-tuning.

    snakeop finetune --checkpoint data/train/operator --data data/dagger/round*/data \\
                     --out data/ft --episodes 100 --workers 2

Collects (or resumes) ``OUT/rwr`` (`snakeop.experiments.finetune.collect_rwr`: paired
perturbed branches from states the student visits, their return-weighted target), then
continues training the checkpoint on ``--data`` plus those pairs into ``OUT/train``.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

from snakeop.cli._common import backend_arguments, writable_dir
from snakeop.experiments.finetune import FinetuneConfig, collect_rwr, finetune

__all__ = ["add_arguments", "run"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = FinetuneConfig()
    p.add_argument("--checkpoint", required=True, help="the imitation operator checkpoint (the student)")
    p.add_argument("--data", nargs="+", required=True, help="the imitation datasets trained on alongside")
    p.add_argument("--out", required=True)
    p.add_argument("--episodes", type=int, default=d.n_episodes)
    p.add_argument("--probes", type=int, default=d.probes_per_episode, help="probes per episode")
    p.add_argument("--perturb", type=int, default=d.n_perturb, help="perturbed branches per probe")
    p.add_argument("--segment", type=float, default=d.segment_s, help="branch length (s)")
    p.add_argument("--beta", type=float, default=d.beta_m, help="RWR temperature (m of return)")
    p.add_argument("--epochs", type=int, default=20)
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--seed", type=int, default=1)
    backend_arguments(p, workers_default=2)
    p.add_argument("--quiet", action="store_true")


def run(args: argparse.Namespace) -> int:
    if not (Path(args.checkpoint) / "config.json").exists():
        raise ValueError(f"--checkpoint {args.checkpoint} is not an operator checkpoint")
    for dd in args.data:
        if not Path(dd).is_dir():
            raise ValueError(f"--data {dd} is not a dataset directory")
    out = writable_dir(args.out, "--out")
    cfg = replace(FinetuneConfig(), n_episodes=args.episodes, probes_per_episode=args.probes, n_perturb=args.perturb,
                  segment_s=args.segment, beta_m=args.beta, seed=args.seed)
    progress = None if (args.quiet or args.no_progress) else "tqdm"
    col = collect_rwr(out / "rwr", cfg, checkpoint=args.checkpoint, backend=args.backend, workers=args.workers,
                      address=args.address, progress=progress)
    res = finetune(args.checkpoint, [*args.data, out / "rwr"], out / "train", epochs=args.epochs, lr=args.lr,
                   progress=progress)
    print(json.dumps({"collection": col, "train": res}, indent=2, default=str))
    return 0
