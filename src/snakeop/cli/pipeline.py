"""Pipeline subcommands of the `snakeop` CLI: evaluate, report, limit, demo.

`snakeop.cli` calls `register(sub)`, which runs every function in `SUBCOMMANDS`; each
adds one subcommand (its parser and its ``cmd_*`` handler). Later stages add theirs by
appending an ``add_<name>(sub)`` function to `SUBCOMMANDS` in this file.

Every handler validates through the same dataclasses the Python API uses
(`CampaignConfig`, `LimitConfig`, ...); a bad value prints ``snakeop: error: ...`` and
exits with status 2.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any
from snakeop.experiments.parallel import TaskError
from snakeop.experiments.campaign import preset
from snakeop.experiments.campaign import run_campaign
from snakeop.analysis.report import write_report
from snakeop.experiments.campaign import LimitConfig, run_physical_limit
from snakeop.experiments.campaign import elbow_length_m
from snakeop.dynamics.render import save_scene_png
from snakeop.dynamics.scene import FIXTURES, SceneParams, build_scene
from snakeop.analysis.figures import plot_correction_contour
from snakeop.experiments.campaign import (CampaignConfig, LimitConfig, ScenarioSpace, preset, run_campaign, run_physical_limit)
from snakeop.control.registry import CONTROLLERS

__all__ = ["register", "SUBCOMMANDS", "run_demo", "add_evaluate", "add_report", "add_limit", "add_demo"]


# --------------------------------------------------------------------------------------
# helpers


def _guard(fn: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """Turn configuration and task errors into one ``snakeop: error:`` line and status 2."""
    @functools.wraps(fn)
    def run(args: argparse.Namespace) -> int:

        try:
            return int(fn(args) or 0)
        except (ValueError, ImportError, TaskError) as exc:
            print(f"snakeop: error: {exc}", file=sys.stderr)
            return 2

    return run


def _csv(text: str | None) -> list[str] | None:
    if text is None:
        return None
    return [x.strip() for x in text.split(",") if x.strip()]


def _floats(name: str, text: str | None) -> list[float] | None:
    items = _csv(text)
    if items is None:
        return None
    try:
        return [float(x) for x in items]
    except ValueError:
        raise ValueError(f"--{name} must be comma-separated numbers, got {text!r}") from None


def _progress_kind(args: argparse.Namespace) -> str | None:
    """tqdm on a terminal, a text line with ETA otherwise, nothing with --no-progress."""
    if getattr(args, "no_progress", False):
        return None
    return "tqdm" if sys.stderr.isatty() else "text"


def _meter(kind: str | None, desc: str) -> Any:
    """A fresh `snakeop.experiments.parallel` progress argument of a kind (None, "tqdm", "text") for one stage."""
    if kind == "text":
        from snakeop.experiments.parallel import TextProgress

        return TextProgress(desc=desc, min_interval_s=5.0)
    if kind not in (None, "tqdm"):
        raise ValueError(f"progress must be None, 'tqdm' or 'text', got {kind!r}")
    return kind


def _progress(args: argparse.Namespace, desc: str) -> Any:
    return _meter(_progress_kind(args), desc)


def _backend_args(p: argparse.ArgumentParser, *, workers_default: int | None) -> None:
    p.add_argument("--workers", type=int, default=workers_default,
                   help="processes (local; 1 runs inline) or tasks in flight (ray); default: all CPUs")
    p.add_argument("--backend", default="local", help="local | ray")
    p.add_argument("--address", default=None, help="Ray cluster address (ray only)")
    p.add_argument("--no-progress", action="store_true", help="no progress meter")


# --------------------------------------------------------------------------------------
# evaluate


def add_evaluate(sub: Any) -> None:
    p = sub.add_parser("evaluate", help="run an evaluation campaign (paired, resumable) into a results store")
    p.add_argument("--preset", default="quick", help="quick | paper")
    p.add_argument("--controllers", default=None, help="comma-separated controller names (default: all registered)")
    p.add_argument("--scenarios", type=int, default=None, help="number of scenarios (default: the preset's)")
    p.add_argument("--seed", type=int, default=None, help="design seed (default 0)")
    p.add_argument("--name", default=None, help="campaign name (default: the preset's name)")
    p.add_argument("--time-limit", type=float, default=None, help="trial time limit (s)")
    p.add_argument("--length", type=float, default=None, help="centreline distance to the exit (m)")
    p.add_argument("--controller-kwargs", default=None,
                   help='JSON: per-controller arguments, e.g. \'{"gano": {"checkpoint": "ckpt.safetensors"}}\'')
    p.add_argument("--store", default=None, help="results store (default: OUT/results.sqlite)")
    p.add_argument("--out", default=None, help="output folder (default: runs/PRESET)")
    p.add_argument("--no-traces", action="store_true", help="do not save correction-field traces")
    p.add_argument("--report", action="store_true", help="write the report into OUT/report afterwards")
    _backend_args(p, workers_default=None)
    p.set_defaults(fn=cmd_evaluate)


def _evaluate_config(args: argparse.Namespace):

    out = Path(args.out) if args.out else Path("runs") / args.preset
    kw: dict[str, Any] = dict(out_dir=str(out), store_path=str(args.store or out / "results.sqlite"),
                              backend=args.backend, address=args.address)
    if args.workers is not None:
        kw["workers"] = args.workers
    if args.controllers is not None:
        kw["controllers"] = tuple(_csv(args.controllers) or ())
    for opt, key in (("scenarios", "n_scenarios"), ("seed", "seed"), ("name", "name"),
                     ("time_limit", "time_limit_s"), ("length", "length_m")):
        if getattr(args, opt) is not None:
            kw[key] = getattr(args, opt)
    if args.controller_kwargs:
        try:
            kw["controller_kwargs"] = json.loads(args.controller_kwargs)
        except json.JSONDecodeError as exc:
            raise ValueError(f"--controller-kwargs is not valid JSON: {exc}") from None
    if args.no_traces:
        kw["traces"] = False
    return preset(args.preset, **kw)


def _print_campaign(res: Any) -> None:
    d = res.to_dict()
    print(json.dumps(d, indent=1))
    for key, err in res.errors[:5]:
        print(f"trial {key} failed:\n{err}", file=sys.stderr)


@_guard
def cmd_evaluate(args: argparse.Namespace) -> int:

    cfg = _evaluate_config(args)
    print(f"campaign {cfg.name!r}: {cfg.n_scenarios} scenarios × {len(cfg.controllers)} controllers "
          f"({', '.join(cfg.controllers)}), time limit {cfg.time_limit_s:g} s, store {cfg.store_path}",
          file=sys.stderr)
    res = run_campaign(cfg, progress=_progress(args, cfg.name))
    _print_campaign(res)
    if args.report and res.n_skipped + res.n_new > 0:
        from snakeop.analysis.report import write_report

        rep = write_report(cfg.store_path, Path(cfg.out_dir) / "report", campaign=cfg.name)
        print(f"report: {rep.report_md}")
    return 0 if not res.errors else 1


# --------------------------------------------------------------------------------------
# report


def add_report(sub: Any) -> None:
    p = sub.add_parser("report", help="write Table 1, the figures and report.md from a results store")
    p.add_argument("--store", required=True, help="results store")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--campaign", default=None, help="only this campaign's rows (default: all)")
    p.add_argument("--focus", default=None, help="controller compared against the others (default: gano)")
    p.add_argument("--n-boot", type=int, default=2000, help="bootstrap resamples")
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed")
    p.add_argument("--no-paper", action="store_true", help="leave the paper's numbers out")
    p.set_defaults(fn=cmd_report)


@_guard
def cmd_report(args: argparse.Namespace) -> int:

    rep = write_report(args.store, args.out, paper_reference=not args.no_paper, campaign=args.campaign,
                       focus=args.focus, n_boot=args.n_boot, seed=args.seed)
    n_fig = sum(f.path is not None for f in rep.figures)
    print(f"report {rep.report_md}\ntable {rep.table_md} ({rep.table_csv})\nfigures {n_fig} in "
          f"{Path(args.out) / 'figures'}")
    return 0


# --------------------------------------------------------------------------------------
# limit


def add_limit(sub: Any) -> None:
    p = sub.add_parser("limit", help="search the physical-limit speed per fixture × clearance into a store")
    p.add_argument("--fixtures", default=None, help="comma-separated fixtures (default: all four)")
    p.add_argument("--clearances", default=None, help="comma-separated clearance ratios (default: the six levels)")
    p.add_argument("--friction", type=float, default=0.45, help="liner friction of every cell")
    p.add_argument("--population", type=int, default=16, help="CEM rollouts per iteration")
    p.add_argument("--iterations", type=int, default=4, help="CEM iterations")
    p.add_argument("--horizon", type=float, default=8.0, help="rollout horizon (s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/limit", help="folder for physical_limit.json")
    p.add_argument("--store", default=None, help="results store (default: OUT/results.sqlite)")
    _backend_args(p, workers_default=None)
    p.set_defaults(fn=cmd_limit)


@_guard
def cmd_limit(args: argparse.Namespace) -> int:

    kw: dict[str, Any] = dict(friction=args.friction, population=args.population, iterations=args.iterations,
                              horizon_s=args.horizon, seed=args.seed)
    if args.fixtures:
        kw["fixtures"] = tuple(_csv(args.fixtures) or ())
    if args.clearances:
        kw["clearances"] = tuple(_floats("clearances", args.clearances) or ())
    cfg = LimitConfig(**kw)
    store = args.store or str(Path(args.out) / "results.sqlite")
    cells = run_physical_limit(cfg, store_path=store, out_dir=args.out, backend=args.backend,
                               workers=args.workers, address=args.address, progress=_progress(args, "limit"))
    for c in cells:
        if c["ok"]:
            note = "" if c["stored"] else "  [not stored: ≤ 0]"
            print(f"{c['fixture']:>8} κ={c['clearance']:.2f}: best {100 * c['best_speed_m_s']:+.2f} cm/s "
                  f"(nominal gait {100 * c['nominal_speed_m_s']:+.2f} cm/s){note}")
        else:
            print(f"{c['fixture']:>8} κ={c['clearance']:.2f}: failed: {c['error']}")
    print(f"store {store}; {Path(args.out) / 'physical_limit.json'}")
    return 0 if all(c["ok"] for c in cells) else 1


# --------------------------------------------------------------------------------------
# demo

_DEMO_CLEARANCE = 1.4


def _demo_scenes(out: Path) -> list[str]:

    out.mkdir(parents=True, exist_ok=True)
    written = []
    for fx in FIXTURES:
        length = elbow_length_m(0.6, 0.5, 0.15) if fx == "elbow" else 0.6
        scene = build_scene(SceneParams(fixture=fx, clearance=_DEMO_CLEARANCE, length_m=length))
        xml = out / f"{fx}.xml"
        xml.write_text(scene.xml)
        written += [str(xml), str(save_scene_png(scene, out / f"{fx}.png"))]
    return written


def _contours(traces: list[str], fig_dir: Path) -> list[str]:
    """Fig. 6a per controller from the saved elbow traces (all-zero corrections skipped)."""
    import numpy as np


    out = []
    for tp in sorted(traces):
        with np.load(tp) as z:
            t, s, a = z["t"], z["joint_s"], z["amp_corr"]
        if a.size == 0 or not np.any(a) or t.size < 2:
            continue
        ctrl = Path(tp).name.split("__")[1]
        fr = plot_correction_contour(t, s, a, fig_dir / f"correction_contour_{ctrl}.png")
        if fr.path is not None:
            out.append(str(fr.path))
    return out


_DEMO_MPC = {"replan_s": 3.0, "horizon_s": 1.5, "population": 6, "iterations": 1}


def run_demo(out: str | Path = "demo_out", *, fast: bool = False, workers: int | None = None,
             controllers: tuple[str, ...] | None = None, progress: str | None = None,
             log: Callable[[str], None] = print) -> dict[str, Any]:
    """The whole pipeline, small: scenes, physical limit, the quick campaign, the report.

    Args:
        out: output folder.
        fast: a smoke version (2 scenarios, 2 s trials, one physical-limit cell).
        workers: local processes (default: all CPUs).
        controllers: the campaign's controllers (default: every registered one).
        progress: None (quiet), ``"tqdm"`` or ``"text"`` (a line with an ETA), per stage.
        log: where progress lines go.

    Returns:
        Paths and counts: ``scenes``, ``limits``, ``campaign`` (`CampaignResult.to_dict`),
        ``report``, ``contours``, ``wall_s``.
    """

    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    store = str(out / "results.sqlite")
    log(f"[1/4] scenes -> {out / 'scenes'}")
    scenes = _demo_scenes(out / "scenes")

    if fast:
        lim = LimitConfig(fixtures=("straight",), clearances=(_DEMO_CLEARANCE,), length_m=0.6, population=4,
                          iterations=1, horizon_s=3.0)
    else:
        lim = LimitConfig(clearances=(1.2, 1.6), length_m=0.6, population=8, iterations=2, horizon_s=6.0)
    log(f"[2/4] physical limit: {len(lim.cells())} cells (CEM {lim.population} × {lim.iterations}, "
        f"{lim.horizon_s:g} s rollouts)")
    limits = run_physical_limit(lim, store_path=store, out_dir=out, workers=workers,
                                progress=_meter(progress, "physical limit"))
    for c in limits:
        log(f"      {c['fixture']} κ={c['clearance']:g}: " + (f"{100 * c['best_speed_m_s']:+.2f} cm/s" if c["ok"]
                                                             else f"failed: {c['error']}"))

    ctrls = tuple(controllers) if controllers else tuple(CONTROLLERS())
    # the MPC references re-plan online with a MuJoCo teacher: a smaller budget keeps the demo short
    mpc_kw = {c: dict(_DEMO_MPC) for c in ctrls if c.startswith("mpc_")}
    common = dict(controllers=ctrls, store_path=store, out_dir=str(out / "campaign"), workers=workers,
                  controller_kwargs=mpc_kw)
    if fast:
        cfg = CampaignConfig(name="demo_fast", n_scenarios=2, time_limit_s=2.0, space=ScenarioSpace(length_m=0.6),
                             **common)
    else:
        cfg = preset("quick", **common)
    log(f"[3/4] campaign {cfg.name!r}: {cfg.n_scenarios} scenarios × {len(ctrls)} controllers "
        f"({', '.join(ctrls)}), time limit {cfg.time_limit_s:g} s")
    res = run_campaign(cfg, progress=_meter(progress, cfg.name))
    log(f"      {res.n_new} new rows, {res.n_skipped} already done, {len(res.errors)} errors, {res.wall_s:.0f} s")
    for key, err in res.errors[:3]:
        log(f"      trial {key} failed: {err.splitlines()[0]}")

    log(f"[4/4] report -> {out / 'report'}")
    rep = write_report(store, out / "report", campaign=cfg.name, n_boot=200 if fast else 2000)
    traces = sorted(str(p) for p in (Path(cfg.out_dir) / "traces").glob(f"{cfg.name}__*.npz"))
    contours = _contours(traces, out / "report" / "figures")
    summary = {
        "out": str(out), "scenes": scenes, "store": store, "limits": str(out / "physical_limit.json"),
        "campaign": res.to_dict(), "report": str(rep.report_md), "table1": str(rep.table_md),
        "figures": [str(f.path) for f in rep.figures if f.path is not None], "contours": contours,
        "traces": traces, "wall_s": time.perf_counter() - t0,
    }
    log("")
    log(f"scenes (MJCF + PNG): {out / 'scenes'}")
    log(f"results store:       {store}")
    log(f"physical limits:     {summary['limits']}")
    log(f"Table 1:             {rep.table_md}")
    log(f"report:              {rep.report_md} ({len(summary['figures'])} figures, {len(contours)} contours)")
    log(f"done in {summary['wall_s']:.0f} s")
    return summary


def add_demo(sub: Any) -> None:
    p = sub.add_parser("demo", help="scenes, physical limit, the quick campaign and the report, end to end")
    p.add_argument("--out", default="demo_out", help="output folder")
    p.add_argument("--fast", action="store_true", help="a smoke version (~1 minute)")
    p.add_argument("--workers", type=int, default=None, help="local processes (default: all CPUs)")
    p.add_argument("--controllers", default=None, help="comma-separated controllers (default: all registered)")
    p.add_argument("--no-progress", action="store_true", help="no progress meter")
    p.set_defaults(fn=cmd_demo)


@_guard
def cmd_demo(args: argparse.Namespace) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    ctrls = tuple(_csv(args.controllers) or ()) or None
    summary = run_demo(args.out, fast=args.fast, workers=args.workers, controllers=ctrls,
                       progress=_progress_kind(args))
    return 0 if not summary["campaign"]["errors"] else 1


# --------------------------------------------------------------------------------------

SUBCOMMANDS: list[Callable[[Any], None]] = [add_evaluate, add_report, add_limit, add_demo]


def register(sub: Any) -> None:
    """Add every pipeline subcommand to the `snakeop` parser's subparsers ``sub``."""
    for add in SUBCOMMANDS:
        add(sub)
