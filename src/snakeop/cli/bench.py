"""``snakeop bench``: benchmarks that print JSON (``--save`` keeps it in ``docs/bench/``)."""

from __future__ import annotations

import argparse
import inspect

from snakeop.core.errors import check_int, check_positive
from snakeop.experiments.bench import bench_sim, emit, machine_info


def _default(name: str):
    return inspect.signature(bench_sim).parameters[name].default


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("what", choices=["sim"])
    p.add_argument("--json", action="store_true", help="one-line JSON")
    p.add_argument("--duration", type=float, default=_default("duration_s"), help="simulated seconds per fixture")
    p.add_argument("--repeats", type=int, default=_default("repeats"),
                   help="runs per measurement; the fastest counts")
    p.add_argument("--save", action="store_true",
                   help="also keep the result (with the machine and load) as docs/bench/sim.json")


def run(args: argparse.Namespace) -> int:
    check_positive("--duration", args.duration)
    check_int("--repeats", args.repeats, 1, 100)
    machine = machine_info()  # at the start: the load average the run started under
    res = bench_sim(duration_s=args.duration, repeats=args.repeats)
    emit("sim", res, machine=machine, save=args.save, indent=None if args.json else 2)
    return 0
