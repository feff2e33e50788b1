"""``snakeop bench``: benchmarks that print JSON."""

from __future__ import annotations

import argparse
import inspect
import json
from snakeop.experiments.bench import bench_sim


def _default_duration() -> float:

    return inspect.signature(bench_sim).parameters["duration_s"].default


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("what", choices=["sim"])
    p.add_argument("--json", action="store_true", help="one-line JSON")
    p.add_argument("--duration", type=float, default=_default_duration(), help="simulated seconds per fixture")


def run(args: argparse.Namespace) -> int:

    res = bench_sim(duration_s=args.duration)
    print(json.dumps(res, indent=None if args.json else 2))
    return 0
