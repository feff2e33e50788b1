"""Closed-loop simulation speed per fixture: prints one JSON object (see snakeop.experiments.bench.bench_sim)."""

import json
import sys

from snakeop.experiments.bench import bench_sim

if __name__ == "__main__":
    dur = float(sys.argv[1]) if len(sys.argv) > 1 else 20.0
    print(json.dumps(bench_sim(duration_s=dur)))
