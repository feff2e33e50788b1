"""CLI of the learning stages: ``snakeop targets`` (teacher datasets) and ``snakeop train``."""

from __future__ import annotations

import json
from pathlib import Path
from snakeop.experiments.targets import TargetsConfig, generate_targets
from snakeop.mpc_baselines.teacher import TeacherConfig
from snakeop.operator.dataset import DatasetReader

__all__ = ["register"]


def cmd_targets(args) -> int:

    tc = TeacherConfig(horizon_s=args.horizon, skip_s=min(1.0, 0.3 * args.horizon), population=args.population,
                       iterations=args.iterations, seed=args.seed)
    cfg = TargetsConfig(n_episodes=args.episodes, seed=args.seed, solves_per_episode=args.solves,
                        teacher=args.teacher, teacher_config=tc, follow_prob=args.follow_prob,
                        window_stride_ticks=args.stride, dagger_round=args.dagger_round,
                        policy_checkpoint=args.policy)
    progress = "tqdm" if not args.quiet else None
    res = generate_targets(args.out, cfg, backend=args.backend, workers=args.workers, address=args.address,
                           progress=progress)

    rd = DatasetReader(args.out)
    res.update(total_samples=rd.n_samples, accepted_samples=rd.n_accepted)
    print(json.dumps(res, indent=2))
    return 0


def register(sub) -> None:
    p = sub.add_parser("targets", help="generate (or resume) a teacher-labelled target-field dataset")
    p.add_argument("--out", required=True, help="dataset directory (resumed if it exists)")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--solves", type=int, default=2, help="teacher solves per episode")
    p.add_argument("--teacher", default="shooting", choices=["shooting", "ocp"])
    p.add_argument("--horizon", type=float, default=3.0, help="teacher horizon (s)")
    p.add_argument("--population", type=int, default=10)
    p.add_argument("--iterations", type=int, default=3)
    p.add_argument("--follow-prob", type=float, default=0.75)
    p.add_argument("--stride", type=int, default=2, help="ticks between labelled windows on a followed horizon")
    p.add_argument("--dagger-round", type=int, default=0)
    p.add_argument("--policy", default=None, help="operator checkpoint driving the behaviour (DAgger)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--backend", default="local", choices=["local", "ray"])
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--address", default=None, help="Ray cluster address")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(fn=cmd_targets)
    try:
        from snakeop.cli import train as cli_train
    except ImportError:
        return
    cli_train.register(sub)
