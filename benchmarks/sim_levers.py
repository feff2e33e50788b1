"""Solver/collision options on bare physics, speed and trajectory change: prints one JSON object.

See snakeop.experiments.bench.bench_sim_levers; docs/performance.md discusses the result.

    OMP_NUM_THREADS=1 python benchmarks/sim_levers.py [DURATION_S] [--save]
"""

import argparse

from snakeop.experiments.bench import bench_sim_levers, emit, machine_info

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("duration", nargs="?", type=float, default=6.0, help="simulated seconds per fixture")
    ap.add_argument("--save", action="store_true", help="also write docs/bench/sim_levers.json")
    a = ap.parse_args()
    machine = machine_info()
    emit("sim_levers", bench_sim_levers(duration_s=a.duration), machine=machine, save=a.save)
