"""``snakeop tune``: tune the nominal gait (A, φ, f, stiffness) on the training scenes.

Writes ``OUT/nominal_gait.toml`` (a `NominalGait` gait file, what ``--gait`` reads and
what ships as ``snakeop/assets/nominal_gait.toml``) and ``OUT/nominal_gait.json`` (the
procedure, budget, scores, scenes and provenance). The procedure is
`snakeop.experiments.tuning.tune_nominal`; one process, CEM iterations and verification
traversals checkpointed to ``--checkpoint`` (rerun the same command to resume).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from snakeop.cli._common import writable_dir, writable_file
from snakeop.experiments.tuning import NominalTuningConfig, tune_nominal, write_nominal


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = NominalTuningConfig()
    p.add_argument("--search-scenes", type=int, default=d.n_search_scenes, help="training scenes per CEM candidate")
    p.add_argument("--verify-scenes", type=int, default=d.n_verify_scenes, help="held-back training scenes")
    p.add_argument("--population", type=int, default=d.population, help="CEM candidates per iteration")
    p.add_argument("--iterations", type=int, default=d.iterations, help="CEM iterations")
    p.add_argument("--horizon", type=float, default=d.horizon_s, help="open-loop rollout horizon (s)")
    p.add_argument("--verify", type=int, default=d.n_verify, help="search candidates verified closed-loop")
    p.add_argument("--time-limit", type=float, default=d.time_limit_s, help="traversal time limit (s)")
    p.add_argument("--length", type=float, default=d.length_m, help="centreline distance to the exit (m)")
    p.add_argument("--seed", type=int, default=d.cem_seed, help="CEM seed")
    p.add_argument("--out", default="runs/tune", help="folder for nominal_gait.toml and nominal_gait.json")
    p.add_argument("--checkpoint", default=None,
                   help="JSON checkpoint of the search (default: OUT/tune_checkpoint.json); resumed if present")
    p.add_argument("--no-progress", action="store_true", help="no progress lines")


def run(args: argparse.Namespace) -> int:
    cfg = NominalTuningConfig(n_search_scenes=args.search_scenes, n_verify_scenes=args.verify_scenes,
                              population=args.population, iterations=args.iterations, horizon_s=args.horizon,
                              n_verify=args.verify, time_limit_s=args.time_limit, length_m=args.length,
                              cem_seed=args.seed)
    out = writable_dir(args.out, "--out")
    ck = writable_file(args.checkpoint or Path(out) / "tune_checkpoint.json", "--checkpoint")
    b = cfg.budget()
    print(f"budget: {b['rollouts']} rollouts × {cfg.horizon_s:g} s, ≤ {b['traversals']} traversals × "
          f"{cfg.time_limit_s:g} s", flush=True)
    say = None if args.no_progress else (lambda msg: print(msg, flush=True))
    res = tune_nominal(cfg, checkpoint=ck, progress=say)
    toml, side = write_nominal(res, out)
    for row in res["verification"]:
        g = row["gait"]
        print(f"{row['candidate']:>18}: A {g['amplitude_rad']:.2f} rad, φ {g['phase_lag_rad']:+.2f} rad, "
              f"f {g['frequency_hz']:.2f} Hz, k {g['stiffness_nm_per_rad']:.1f} N m/rad: success "
              f"{row['success_rate']:.2f}, mean progress {row['mean_progress_m']:+.3f} m")
    print(f"nominal gait {res['best']['candidate']}: {toml}; {side}")
    return 0
