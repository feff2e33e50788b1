"""``snakeop limit``: the physical-limit speed per fixture × clearance, into a results store."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from snakeop.cli._common import backend_arguments, csv, floats, progress, writable_dir
from snakeop.experiments.campaign import LimitConfig, run_physical_limit


def add_arguments(p: argparse.ArgumentParser) -> None:

    d = LimitConfig()
    p.add_argument("--fixtures", default=None, help=f"comma-separated fixtures (default: {','.join(d.fixtures)})")
    p.add_argument("--clearances", default=None,
                   help=f"comma-separated clearance ratios (default: {','.join(f'{c:g}' for c in d.clearances)})")
    p.add_argument("--friction", type=float, default=d.friction, help="liner friction of every cell")
    p.add_argument("--population", type=int, default=d.population, help="CEM rollouts per iteration")
    p.add_argument("--iterations", type=int, default=d.iterations, help="CEM iterations")
    p.add_argument("--horizon", type=float, default=d.horizon_s, help="rollout horizon (s)")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--out", default="runs/limit", help="folder for physical_limit.json")
    p.add_argument("--store", default=None, help="results store (default: OUT/results.sqlite)")
    backend_arguments(p)


def run(args: argparse.Namespace) -> int:

    kw: dict[str, Any] = dict(friction=args.friction, population=args.population, iterations=args.iterations,
                              horizon_s=args.horizon, seed=args.seed)
    if args.fixtures:
        kw["fixtures"] = tuple(csv(args.fixtures) or ())
    if args.clearances:
        kw["clearances"] = tuple(floats("clearances", args.clearances) or ())
    cfg = LimitConfig(**kw)
    writable_dir(args.out, "--out")
    store = args.store or str(Path(args.out) / "results.sqlite")
    cells = run_physical_limit(cfg, store_path=store, out_dir=args.out, backend=args.backend,
                               workers=args.workers, address=args.address, progress=progress(args, "limit"))
    for c in cells:
        if c["ok"]:
            note = "" if c["stored"] else "  [not stored: ≤ 0]"
            print(f"{c['fixture']:>8} κ={c['clearance']:.2f}: best {100 * c['best_speed_m_s']:+.2f} cm/s "
                  f"(nominal gait {100 * c['nominal_speed_m_s']:+.2f} cm/s){note}")
        else:
            print(f"{c['fixture']:>8} κ={c['clearance']:.2f}: failed: {c['error']}")
    print(f"store {store}; {Path(args.out) / 'physical_limit.json'}")
    return 0 if all(c["ok"] for c in cells) else 1
