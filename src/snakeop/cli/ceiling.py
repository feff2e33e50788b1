"""``snakeop ceiling``: the reachable ceiling per scene cell (resumable CSV, one row per cell)."""

from __future__ import annotations

import argparse
import math

from snakeop.cli._common import backend_arguments, csv, floats, progress, writable_file
from snakeop.experiments.ceiling import CeilingConfig, run_ceiling


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = CeilingConfig()
    g = lambda xs: ",".join(f"{x:g}" for x in xs)  # noqa: E731
    p.add_argument("--fixtures", default=None,
                   help=f"comma-separated fixtures, shipped passages as passage:<name> (default: {','.join(d.fixtures)})")
    p.add_argument("--clearances", default=None, help=f"comma-separated κ levels (default: {g(d.clearances)})")
    p.add_argument("--frictions", default=None, help=f"comma-separated μ levels (default: {g(d.frictions)})")
    p.add_argument("--bend-radii", default=None, help=f"elbow radii, m (default: {g(d.bend_radii_m)})")
    p.add_argument("--length", type=float, default=d.length_m, help="exit distance along the centreline (m)")
    p.add_argument("--time-limit", type=float, default=d.time_limit_s, help="verification time limit (s)")
    p.add_argument("--population", type=int, default=d.population, help="screen: CEM candidates per iteration")
    p.add_argument("--iterations", type=int, default=d.iterations, help="screen: CEM iterations")
    p.add_argument("--horizon", type=float, default=d.horizon_s, help="screen: horizon per candidate (s)")
    p.add_argument("--verify-top", type=int, default=d.verify_top, help="full-length runs of the best candidates")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--supervised", action="store_true",
                   help="verify each candidate under the safety supervisor every controller runs with (a cell is "
                        "then passable only inside the robot's current and skin-load limits); the table must be "
                        "verified one way throughout")
    p.add_argument("--seed-table", default=None,
                   help="another ceiling table: where it passed a cell, its gait is that cell's first warm start "
                        "(e.g. the open-loop table for a --supervised search, so the gait that passed open loop is "
                        "verified under the supervisor too)")
    p.add_argument("--out", default="runs/ceiling/ceiling.csv",
                   help="the table (appended; cells already in it are skipped); its JSON goes beside it")
    backend_arguments(p, workers_default=1)


def run(args: argparse.Namespace) -> int:
    kw = dict(length_m=args.length, time_limit_s=args.time_limit, population=args.population,
              iterations=args.iterations, horizon_s=args.horizon, verify_top=args.verify_top, seed=args.seed,
              supervised=args.supervised, seed_table=args.seed_table)
    if args.fixtures:
        kw["fixtures"] = tuple(csv(args.fixtures) or ())
    for flag, key in (("clearances", "clearances"), ("frictions", "frictions"), ("bend_radii", "bend_radii_m")):
        text = getattr(args, flag)
        if text:
            kw[key] = tuple(floats(flag.replace("_", "-"), text) or ())
    cfg = CeilingConfig(**kw)
    writable_file(args.out, "--out")
    res = run_ceiling(cfg, csv_path=args.out, backend=args.backend, workers=args.workers, address=args.address,
                      progress=progress(args, "ceiling"), command=args.command_line)
    for r in res.rows:
        if r.status != "ok":
            print(f"{r.cell_id}: {r.status}: {r.note}")
            continue
        verdict = f"passes in {r.time_to_exit_s:.1f} s" if r.passable else (
            f"{r.outcome} at head_s {r.progress_m:.3f} m")
        bends = not math.isnan(r.bend_radius_m) or r.fixture.startswith("passage:")
        steer = f" g={r.steer_gain:.2f}" if bends else ""
        if args.supervised:
            verdict += " under the supervisor"
        print(f"{r.cell_id}: {verdict} (screen {100 * r.screen_speed_m_s:+.2f} cm/s; A={r.amplitude_rad:.2f} "
              f"φ={r.phase_lag_rad:.2f} f={r.frequency_hz:.2f} m={r.modulation:+.2f} "
              f"k={math.exp(r.log_stiffness):.1f}{steer})")
    print(f"{res.n_new} new cells, {res.n_skipped} already in {res.csv_path} ({res.wall_s:.0f} s)")
    return 0 if all(r.status != "error" for r in res.rows) else 1
