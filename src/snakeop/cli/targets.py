"""``snakeop targets``: generate (or resume) a teacher-labelled target-field dataset.

With ``--rounds N`` it runs (or resumes) N DAgger rounds instead (`snakeop.experiments.dagger`):
``OUT/round<r>/data`` collected with round r-1's student driving, ``OUT/round<r>/train``
trained on rounds 0..r, ``OUT/dagger.json`` the per-round on-policy fraction and progress.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace

from snakeop.analysis.report import dataset_acceptance
from snakeop.cli._common import backend_arguments, writable_dir
from snakeop.experiments.dagger import default_trainer, run_dagger
from snakeop.experiments.targets import TargetsConfig, generate_targets
from snakeop.core.errors import SpecError
from snakeop.operator.dataset import DatasetReader


def add_arguments(p: argparse.ArgumentParser) -> None:

    d = TargetsConfig()
    tc = d.teacher_config
    p.add_argument("--out", required=True, help="dataset directory (resumed if it exists)")
    p.add_argument("--episodes", type=int, default=d.n_episodes)
    p.add_argument("--solves", type=int, default=d.solves_per_episode, help="teacher solves per episode")
    p.add_argument("--teacher", default=d.teacher, choices=["shooting", "ocp"])
    p.add_argument("--horizon", type=float, default=tc.horizon_s, help="teacher horizon (s)")
    p.add_argument("--population", type=int, default=tc.population)
    p.add_argument("--iterations", type=int, default=tc.iterations)
    p.add_argument("--follow-prob", type=float, default=d.follow_prob)
    p.add_argument("--stride", type=int, default=d.window_stride_ticks,
                   help="ticks between labelled windows on a followed horizon")
    p.add_argument("--dagger-round", type=int, default=d.dagger_round)
    p.add_argument("--policy", default=d.policy_checkpoint, help="operator checkpoint driving the behaviour (DAgger)")
    p.add_argument("--dagger-beta", type=float, default=d.dagger_beta,
                   help="with --policy: probability that the teacher's label drives after a solve")
    p.add_argument("--restarts", type=int, default=tc.n_restarts, help="teacher CEM restarts per solve")
    p.add_argument("--near-opt-tol", type=float, default=tc.near_opt_tol_m_s,
                   help="teacher: objective tolerance (m/s) of the near-optimal set the smallest-norm label is "
                        "picked from")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--rounds", type=int, default=0, help="DAgger rounds (0: one dataset, no training)")
    p.add_argument("--train-epochs", type=int, default=None, help="with --rounds: training epochs per round")
    backend_arguments(p, workers_default=2)
    p.add_argument("--quiet", action="store_true", help="no progress meter (same as --no-progress)")


def run(args: argparse.Namespace) -> int:
    d = TargetsConfig()
    tc = replace(d.teacher_config, horizon_s=args.horizon, skip_s=min(d.teacher_config.skip_s, 0.3 * args.horizon),
                 population=args.population, iterations=args.iterations, seed=args.seed, n_restarts=args.restarts,
                 near_opt_tol_m_s=args.near_opt_tol)
    cfg = replace(d, n_episodes=args.episodes, seed=args.seed, solves_per_episode=args.solves, teacher=args.teacher,
                  teacher_config=tc, follow_prob=args.follow_prob, window_stride_ticks=args.stride,
                  dagger_round=args.dagger_round, policy_checkpoint=args.policy, dagger_beta=args.dagger_beta)
    writable_dir(args.out, "--out")
    progress = None if (args.quiet or args.no_progress) else "tqdm"
    if args.rounds:
        if args.policy:
            raise SpecError("--rounds trains its own students: drop --policy")
        res = run_dagger(args.out, cfg, rounds=args.rounds, trainer=default_trainer(epochs=args.train_epochs),
                         seed=args.seed, backend=args.backend, workers=args.workers, address=args.address,
                         progress=progress)
        print(json.dumps(res, indent=2))
        return 0
    res = generate_targets(args.out, cfg, backend=args.backend, workers=args.workers, address=args.address,
                           progress=progress)
    rd = DatasetReader(args.out)
    # windows and labels counted apart: a followed label contributes many windows
    res.update(total_windows=rd.n_samples, accepted_windows=rd.n_accepted, acceptance=dataset_acceptance(args.out))
    print(json.dumps(res, indent=2))
    return 0
