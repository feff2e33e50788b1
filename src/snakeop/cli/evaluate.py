"""``snakeop evaluate``: an evaluation campaign (paired, resumable) into a results store."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from snakeop.cli._common import UserError, backend_arguments, csv, load_gait_arg, progress
from snakeop.experiments.campaign import PRESETS
from snakeop.experiments.campaign import preset
from snakeop.experiments.campaign import run_campaign
from snakeop.analysis.report import write_report

# shown in --help; tests check that it is accepted as is
CONTROLLER_KWARGS_EXAMPLE = '{"mpc_proprio": {"horizon_s": 1.5, "population": 6}, "gano": {"backend": "torch"}}'


def add_arguments(p: argparse.ArgumentParser) -> None:

    p.add_argument("--preset", default=PRESETS[0], choices=PRESETS)
    p.add_argument("--controllers", default=None, help="comma-separated controller names (default: all registered)")
    p.add_argument("--scenarios", type=int, default=None, help="number of scenarios (default: the preset's)")
    p.add_argument("--seed", type=int, default=None, help="design seed (default: the preset's)")
    p.add_argument("--name", default=None, help="campaign name (default: the preset's name)")
    p.add_argument("--time-limit", type=float, default=None, help="trial time limit (s; default: the preset's)")
    p.add_argument("--time-per-m", type=float, default=None,
                   help="each scenario's time limit in seconds per metre of its exit distance, instead of "
                        "--time-limit (the paper preset's 60 s for its 1 m exits: 60)")
    p.add_argument("--length", type=float, default=None, help="centreline distance to the exit (m)")
    p.add_argument("--gait", default=None,
                   help="gait TOML (amplitude_rad, omega_rad_s or frequency_hz, phase_lag_rad[, offsets_rad]): "
                        "the nominal gait of every controller")
    p.add_argument("--controller-kwargs", default=None,
                   help=f"JSON: per-controller arguments, e.g. '{CONTROLLER_KWARGS_EXAMPLE}' "
                        "(a GANO checkpoint: {\"gano\": {\"checkpoint\": \"runs/train/operator\"}})")
    p.add_argument("--store", default=None, help="results store (default: OUT/results.sqlite)")
    p.add_argument("--out", default=None, help="output folder (default: runs/PRESET)")
    p.add_argument("--no-traces", action="store_true", help="do not save correction-field traces")
    p.add_argument("--subset", type=int, default=None,
                   help="run only a stratified subset of N scenarios of the design (every fixture × κ first), "
                        "e.g. the MPC references; pairs with the full campaign of the same name")
    p.add_argument("--report", action="store_true", help="write the report into OUT/report afterwards")
    backend_arguments(p)


def config_from(args: argparse.Namespace):
    """The `CampaignConfig` of the parsed arguments (the preset's values unless given)."""
    out = Path(args.out) if args.out else Path("runs") / (args.name or args.preset)
    if args.time_limit is not None and args.time_per_m is not None:
        raise UserError("give --time-limit or --time-per-m, not both")
    kw: dict[str, Any] = dict(out_dir=str(out), store_path=str(args.store or out / "results.sqlite"),
                              backend=args.backend, address=args.address)
    if args.workers is not None:
        kw["workers"] = args.workers
    if args.controllers is not None:
        kw["controllers"] = tuple(csv(args.controllers) or ())
    for opt, key in (("scenarios", "n_scenarios"), ("seed", "seed"), ("name", "name"),
                     ("time_limit", "time_limit_s"), ("time_per_m", "time_per_m_s"), ("length", "length_m")):
        if getattr(args, opt) is not None:
            kw[key] = getattr(args, opt)
    if args.controller_kwargs:
        try:
            kw["controller_kwargs"] = json.loads(args.controller_kwargs)
        except json.JSONDecodeError as exc:
            raise UserError(f"--controller-kwargs is not valid JSON: {exc}") from None
    gait = load_gait_arg(args.gait)
    if gait is not None:
        kw["nominal"] = gait.to_dict()
    if args.subset is not None:
        kw["subset"] = args.subset
    if args.no_traces:
        kw["traces"] = False
    return preset(args.preset, **kw)


def run(args: argparse.Namespace) -> int:

    cfg = config_from(args)
    limit = (f"{cfg.time_limit_s:g} s" if cfg.time_per_m_s is None
             else f"{cfg.time_per_m_s:g} s per metre of each exit")
    print(f"campaign {cfg.name!r}: {cfg.n_scenarios} scenarios × {len(cfg.controllers)} controllers "
          f"({', '.join(cfg.controllers)}), time limit {limit}, store {cfg.store_path}",
          file=sys.stderr)
    res = run_campaign(cfg, progress=progress(args, cfg.name))
    print(json.dumps(res.to_dict(), indent=1))
    for key, err in res.errors[:5]:
        print(f"trial {key} failed:\n{err}", file=sys.stderr)
    if res.n_claimed_elsewhere:
        print(f"snakeop evaluate: {res.n_claimed_elsewhere} trials are being run by another process "
              f"({', '.join(res.claim_owners)}); rerun when it has finished", file=sys.stderr)
    if args.report and res.n_skipped + res.n_new > 0:
        rep = write_report(cfg.store_path, Path(cfg.out_dir) / "report", campaign=cfg.name)
        print(f"report: {rep.report_md}")
    return 0 if res.complete else 1
