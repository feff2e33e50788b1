"""What the CasADi OCP stage adds to the labels at scale: grid, OCP, OCP + polish, grid + OCP, per state.

    PYTHONPATH=src python scripts/ocp_stage.py --out runs/ocp_stage --episodes 100 --seed 20261224 \
        --workers 2 [--summary docs/analysis/ocp_stage.json]

The labels-at-scale path (`snakeop targets --preset scale`, the same seed: the same scenes,
behaviour and solve states, following the grid teacher's labels) labels every solve state
four ways, each checked on the same continuation (`snakeop.experiments.ocp_stage`). Writes
one JSON per episode in ``--out`` (a rerun resumes) and ``summary.json`` there (and at
``--summary``); prints the per-stage summary. Bad arguments get one line before any work.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys

from snakeop.cli._common import UserError, writable_dir, writable_file
from snakeop.experiments.ocp_stage import run_ocp_stage


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="directory of the per-episode files (resumed if it exists)")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=20261224)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--summary", default=None, help="also copy summary.json here")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    try:
        if args.episodes < 1:
            raise UserError(f"--episodes must be >= 1, got {args.episodes}")
        if not 1 <= args.workers <= 64:
            raise UserError(f"--workers must be in [1, 64], got {args.workers}")
        out = writable_dir(args.out, "--out")
        summary_path = writable_file(args.summary, "--summary") if args.summary else None
        summary = run_ocp_stage(out, episodes=args.episodes, seed=args.seed, workers=args.workers,
                                progress=None if args.no_progress else "tqdm")
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if summary_path is not None:
        shutil.copyfile(out / "summary.json", summary_path)
    print(json.dumps(summary["stages"], indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
