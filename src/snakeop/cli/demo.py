"""``snakeop demo``: the whole pipeline, small: scenes, physical limit, the quick campaign, the report."""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from snakeop.cli._common import csv, meter, progress_kind, writable_dir
from snakeop.dynamics.render import save_scene_png
from snakeop.dynamics.scene import FIXTURES, SceneParams, build_scene
from snakeop.experiments.campaign import elbow_length_m
from snakeop.analysis.figures import plot_correction_contour
from snakeop.analysis.report import write_report
from snakeop.control.registry import CONTROLLERS
from snakeop.experiments.campaign import CampaignConfig, LimitConfig, ScenarioSpace, preset, run_campaign
from snakeop.experiments.campaign import run_physical_limit

__all__ = ["add_arguments", "run", "run_demo"]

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
                                progress=meter(progress, "physical limit"))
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
    res = run_campaign(cfg, progress=meter(progress, cfg.name))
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


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="demo_out", help="output folder")
    p.add_argument("--fast", action="store_true", help="a smoke version (~1 minute)")
    p.add_argument("--workers", type=int, default=None, help="local processes (default: all CPUs)")
    p.add_argument("--controllers", default=None, help="comma-separated controllers (default: all registered)")
    p.add_argument("--no-progress", action="store_true", help="no progress meter")


def run(args: argparse.Namespace) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    writable_dir(args.out, "--out")
    ctrls = tuple(csv(args.controllers) or ()) or None
    summary = run_demo(args.out, fast=args.fast, workers=args.workers, controllers=ctrls,
                       progress=progress_kind(args))
    return 0 if summary["campaign"]["complete"] else 1
