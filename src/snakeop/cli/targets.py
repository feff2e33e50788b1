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
from snakeop.cli._common import backend_arguments, csv, writable_dir
from snakeop.experiments.dagger import default_trainer, run_dagger
from snakeop.experiments.targets import TEACHERS, TargetsConfig, generate_targets, scale_config
from snakeop.core.errors import SpecError
from snakeop.operator.dataset import DatasetReader


def add_arguments(p: argparse.ArgumentParser) -> None:

    d = TargetsConfig()
    p.add_argument("--out", required=True, help="dataset directory (resumed if it exists)")
    p.add_argument("--preset", choices=["search", "scale"], default="search",
                   help="search: the CEM teacher (restarts, polish; ~15 s a label); scale: the grid teacher, "
                        "5 solves a scene, 96-tick windows (~3 s a label; see GRID_TEACHER)")
    p.add_argument("--episodes", type=int, default=d.n_episodes)
    p.add_argument("--solves", type=int, default=None, help="teacher solves per episode (preset's default)")
    p.add_argument("--teacher", default=d.teacher, choices=list(TEACHERS),
                   help="shooting: MuJoCo alone (the preset's CEM or grid); ocp: the CasADi OCP alone, checked in "
                        "MuJoCo; grid+ocp: the OCP proposes, the MuJoCo grid chooses among its proposal and its "
                        "own candidates and checks (docs/design.md, 'Teacher labels and DAgger')")
    p.add_argument("--horizon", type=float, default=None, help="teacher horizon (s) (preset's default)")
    p.add_argument("--population", type=int, default=None)
    p.add_argument("--iterations", type=int, default=None)
    p.add_argument("--follow-prob", type=float, default=None)
    p.add_argument("--stride", type=int, default=d.window_stride_ticks,
                   help="ticks between labelled windows on a followed horizon")
    p.add_argument("--dagger-round", type=int, default=d.dagger_round,
                   help="the round number stored with every sample; the scenes and sensor seeds are those of --seed, "
                        "so a round run this way replays round 0's scenes with --policy driving (give another --seed "
                        "for new scenes; --rounds offsets each round's seeds itself)")
    p.add_argument("--policy", default=d.policy_checkpoint, help="operator checkpoint driving the behaviour (DAgger)")
    p.add_argument("--dagger-beta", type=float, default=d.dagger_beta,
                   help="with --policy: probability that the teacher's label drives after a solve")
    p.add_argument("--restarts", type=int, default=None, help="teacher CEM restarts per solve")
    p.add_argument("--near-opt-tol", type=float, default=None,
                   help="teacher: objective tolerance (m/s) of the near-optimal set the smallest-norm label is "
                        "picked from")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--rounds", type=int, default=0, help="DAgger rounds (0: one dataset, no training)")
    p.add_argument("--train-epochs", type=int, default=None, help="with --rounds: training epochs per round")
    p.add_argument("--train-seed", type=int, default=0, help="with --rounds: round r trains with seed TRAIN_SEED + r")
    p.add_argument("--clearance-range", default=None, metavar="LO,HI",
                   help="sample each scene's clearance ratio κ uniformly in [LO, HI] (default: the preset's)")
    p.add_argument("--round-episodes", default=None,
                   help="with --rounds: scenes per round, comma-separated (default: --episodes each)")
    backend_arguments(p, workers_default=2)
    p.add_argument("--quiet", action="store_true", help="no progress meter (same as --no-progress)")


def given(value, default):
    """A flag's value, or the preset's when the flag was not given."""
    return default if value is None else value


def run(args: argparse.Namespace) -> int:
    d = scale_config() if args.preset == "scale" else TargetsConfig()
    t = d.teacher_config
    horizon = given(args.horizon, t.horizon_s)
    tc = replace(t, horizon_s=horizon, skip_s=min(t.skip_s, 0.3 * horizon) if args.horizon is not None else t.skip_s,
                 population=given(args.population, t.population), iterations=given(args.iterations, t.iterations),
                 # the grid teacher draws no random number: its seed stays the preset's
                 seed=args.seed if args.preset == "search" else t.seed, n_restarts=given(args.restarts, t.n_restarts),
                 near_opt_tol_m_s=given(args.near_opt_tol, t.near_opt_tol_m_s))
    cfg = replace(d, n_episodes=args.episodes, seed=args.seed, solves_per_episode=given(args.solves, d.solves_per_episode),
                  teacher=args.teacher, teacher_config=tc, follow_prob=given(args.follow_prob, d.follow_prob),
                  window_stride_ticks=args.stride, dagger_round=args.dagger_round, policy_checkpoint=args.policy,
                  dagger_beta=args.dagger_beta)
    if args.clearance_range is not None:
        lo_hi = [float(x) for x in csv(args.clearance_range)]
        if len(lo_hi) != 2:
            raise SpecError(f"--clearance-range needs LO,HI, got {args.clearance_range!r}")
        cfg = replace(cfg, clearance_range=(lo_hi[0], lo_hi[1]))
    writable_dir(args.out, "--out")
    progress = None if (args.quiet or args.no_progress) else "tqdm"
    if args.rounds:
        if args.policy:
            raise SpecError("--rounds trains its own students: drop --policy")
        per_round = None if args.round_episodes is None else [int(x) for x in csv(args.round_episodes)]
        res = run_dagger(args.out, cfg, rounds=args.rounds, trainer=default_trainer(epochs=args.train_epochs),
                         seed=args.train_seed, backend=args.backend, workers=args.workers, address=args.address,
                         progress=progress, round_episodes=per_round)
        print(json.dumps(res, indent=2))
        return 0
    res = generate_targets(args.out, cfg, backend=args.backend, workers=args.workers, address=args.address,
                           progress=progress)
    rd = DatasetReader(args.out)
    # windows and labels counted apart: a followed label contributes many windows
    res.update(total_windows=rd.n_samples, accepted_windows=rd.n_accepted, acceptance=dataset_acceptance(args.out))
    print(json.dumps(res, indent=2))
    return 0
