"""Closed-loop simulation speed per fixture: prints one JSON object (see snakeop.experiments.bench.bench_sim).

    OMP_NUM_THREADS=1 python benchmarks/sim.py [DURATION_S] [--repeats 3] [--save]
"""

import argparse

from snakeop.experiments.bench import bench_sim, emit, machine_info

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("duration", nargs="?", type=float, default=20.0, help="simulated seconds per fixture")
    ap.add_argument("--repeats", type=int, default=3, help="runs per measurement; the fastest counts")
    ap.add_argument("--save", action="store_true", help="also write docs/bench/sim.json")
    a = ap.parse_args()
    machine = machine_info()
    emit("sim", bench_sim(duration_s=a.duration, repeats=a.repeats), machine=machine, save=a.save)
