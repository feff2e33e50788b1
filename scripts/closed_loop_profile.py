"""What controllers command in closed loop on campaign scenarios: signed corrections, wall load, b_0 by progress.

    PYTHONPATH=src python scripts/closed_loop_profile.py --preset paper --clearances 1.4 \
        --fixtures straight,rubble,tray --controllers recurrent_ocp,gano_ocp,fixed \
        --out docs/analysis/k14_profile.json [--workers 2]
    PYTHONPATH=src python scripts/closed_loop_profile.py --preset heldout --fixtures passage:s_bend,passage:bend_135 \
        --controllers gano_ocp_steer,steering_privileged --out docs/analysis/heldout_b0.json
    # a checkpoint that is not a registry row, under its own name
    PYTHONPATH=src python scripts/closed_loop_profile.py --preset heldout \
        --controllers gano_ocp_steer,gano_ocp_steer_mirror=gano:runs/r15_steer_mirror/train1/operator --out FILE

The success counts of a campaign say where a controller fails; this says what it did
there. Each chosen scenario of the preset (its own trial seed, disturbances and time
limit, through the deployed pipeline, as `snakeop evaluate` runs it) is run once per
controller (a registered name, or NAME=FACTORY:CHECKPOINT: a registered factory given
another checkpoint), and per traversal the file records:

* the outcome, the head's final centreline progress (m), the time and the time limit
  (``--time-per-m`` gives each scenario a limit in proportion to its exit distance:
  `snakeop.experiments.campaign.CampaignConfig.time_per_m_s`);
* the signed mean of ΔA, Δφ (as Eq. 3 applies it, clipped) and Δk (log stiffness ratio)
  over the first 5 s and over the run, and their means per joint over the first 5 s;
* the total wall normal force (N), mean over the first 5 s and over the run;
* the supervisor's share of ticks over the first 5 s and over the run, and its
  interventions by cause;
* the most loaded skin strip's true load (N): its 90th percentile over the ticks, and the
  share of ticks on which it is above the supervisor's pressure enter level (0.9 × the
  max safe skin load: what engages the ``pressure`` cause);
* the head offset b_0 the pipeline applied (rad), mean per 5 cm bin of head progress
  (the curvature channel's decision where the passage turns).

Bad arguments get one line before any traversal runs.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from typing import Any

import numpy as np

from snakeop.cli._common import UserError, checkpoint_candidate, listed, writable_file
from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.control.registry import REGISTRY, make_controller
from snakeop.control.supervisor import SupervisorConfig
from snakeop.core.provenance import code_version, package_versions, write_json_atomic
from snakeop.dynamics.disturbances import disturbance_from_dict
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import build_scene
from snakeop.experiments.campaign import PRESETS, preset
from snakeop.experiments.parallel import TextProgress, make_backend
from snakeop.experiments.scenarios import sample_design, scene_params

BIN_M = 0.05
FIRST_S = 5.0


def _mean(a: np.ndarray) -> float | None:
    return float(np.mean(a)) if a.size else None


def profile(task: dict[str, Any]) -> dict[str, Any]:
    """Worker: one controller on one scenario → the record described in the module."""
    sc, name = task["scenario"], task["controller"]
    scene = build_scene(scene_params(sc))
    rig = Rig(scene, seed=int(sc["seed"]), disturbances=[disturbance_from_dict(d) for d in sc["disturbances"]])
    ctrl = make_controller(task["factory"], scene.snake, **task["kwargs"])
    tr = run_traversal(rig, ctrl, config=LoopConfig(**task["loop"]), seed=int(sc["seed"]))
    log, t = tr.log, tr.log["t"]
    first = t < FIRST_S
    wall = np.asarray(log["wall_force"], dtype=float)
    wall = wall.sum(axis=tuple(range(1, wall.ndim))) if wall.ndim > 1 else wall
    sup = np.asarray(log["supervisor_active"], dtype=float)
    top = np.max(np.asarray(log["pressure"], dtype=float), axis=1)
    sup_cfg = getattr(getattr(ctrl, "supervisor", None), "config", None) or SupervisorConfig()  # the one that ran
    enter_n = sup_cfg.pressure_enter * scene.snake.sensors.max_safe_skin_load_n
    causes = Counter(e["cause"] for e in tr.events if e.get("action") == "intervene")
    rec: dict[str, Any] = {"scenario_id": sc["scenario_id"], "fixture": sc["fixture"], "clearance": sc["clearance"],
                           "seed": int(sc["seed"]), "controller": name, "outcome": tr.meta["outcome"],
                           "head_s_end_m": float(log["head_s"][-1]), "t_end_s": float(t[-1]),
                           "time_limit_s": float(task["loop"]["time_limit_s"]),
                           "wall_force_first_n": _mean(wall[first]), "wall_force_n": _mean(wall),
                           "supervisor_first": _mean(sup[first]), "supervisor": _mean(sup),
                           "supervisor_interventions": dict(causes),
                           "strip_load_p90_n": float(np.percentile(top, 90)) if top.size else None,
                           "strip_over_enter_share": _mean((top > enter_n).astype(float))}
    for key in ("amp_corr", "phase_corr", "stiff_corr"):
        a = np.asarray(log[key], dtype=float)
        rec[f"{key}_first"] = _mean(a[first])
        rec[key] = _mean(a)
        rec[f"{key}_first_per_joint"] = np.mean(a[first], axis=0).round(4).tolist() if first.any() else []
    b0 = np.asarray(log["head_offset"], dtype=float)
    s = np.asarray(log["head_s"], dtype=float)
    k = np.floor(np.maximum(s, 0.0) / BIN_M).astype(int)
    rec["b0_by_head_s"] = {f"{BIN_M * i:.2f}": round(float(b0[k == i].mean()), 4) for i in np.unique(k)}
    rec["b0_abs_max"] = float(np.max(np.abs(b0))) if b0.size else 0.0
    return rec


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="paper", help=f"a campaign preset ({', '.join(PRESETS)})")
    ap.add_argument("--controllers", required=True,
                    help="comma-separated registered controllers or NAME=FACTORY:CHECKPOINT candidates")
    ap.add_argument("--clearances", default="", help="comma-separated κ values (default: all)")
    ap.add_argument("--fixtures", default="", help="comma-separated fixtures (default: all)")
    ap.add_argument("--scenarios", default="", help="comma-separated scenario ids (default: all chosen)")
    ap.add_argument("--time-limit", type=float, default=None, help="override the preset's time limit (s)")
    ap.add_argument("--time-per-m", type=float, default=None,
                    help="each scenario's time limit is this many seconds per metre of its exit distance "
                         "(the paper preset's 60 s for 1 m is 60)")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    try:
        if a.preset not in PRESETS:
            raise UserError(f"--preset {a.preset!r}: known presets are {', '.join(PRESETS)}")
        ctrls, runs = [], {}
        for c in listed(a.controllers, "--controllers"):
            if "=" in c:
                name, factory, ckpt = checkpoint_candidate(c, "--controllers")
                runs[name] = (factory, {"checkpoint": ckpt})
            elif c in REGISTRY:
                name, runs[c] = c, (c, {})
            else:
                raise UserError(f"--controllers: {c} not registered (or give NAME=FACTORY:CHECKPOINT)")
            ctrls.append(name)
        if len(set(ctrls)) != len(ctrls):
            raise UserError(f"--controllers: names must differ, got {', '.join(ctrls)}")
        if a.workers < 1:
            raise UserError(f"--workers must be >= 1, got {a.workers}")
        if a.time_limit is not None and not (np.isfinite(a.time_limit) and a.time_limit > 0):
            raise UserError(f"--time-limit must be a finite number of seconds > 0, got {a.time_limit!r}")
        if a.time_per_m is not None and not (np.isfinite(a.time_per_m) and 0 < a.time_per_m <= 600):
            raise UserError(f"--time-per-m must be a finite number of seconds in (0, 600], got {a.time_per_m!r}")
        if a.time_limit is not None and a.time_per_m is not None:
            raise UserError("give --time-limit or --time-per-m, not both")
        kappas = {round(x, 4) for x in listed(a.clearances, "--clearances", float)} if a.clearances else None
        fixtures = set(listed(a.fixtures, "--fixtures")) if a.fixtures else None
        ids = set(listed(a.scenarios, "--scenarios")) if a.scenarios else None
        writable_file(a.out, "--out", create=False)
        cfg = preset(a.preset) if a.time_per_m is None else preset(a.preset, time_per_m_s=float(a.time_per_m))
        design = sample_design(cfg.space, cfg.n_scenarios, cfg.seed)
        chosen = [s for s in design if (kappas is None or round(s["clearance"], 4) in kappas)
                  and (fixtures is None or s["fixture"] in fixtures) and (ids is None or s["scenario_id"] in ids)]
        if not chosen:
            raise UserError(f"no {a.preset}-preset scenario matches (fixtures {sorted({s['fixture'] for s in design})})")
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    def loop(sc: dict[str, Any]) -> dict[str, float]:
        lp = cfg.loop_for(sc)
        if a.time_limit is not None:
            lp["time_limit_s"] = float(a.time_limit)
        return lp

    tasks = [{"scenario": sc, "controller": c, "factory": runs[c][0], "kwargs": runs[c][1], "loop": loop(sc)}
             for sc in chosen for c in ctrls]
    backend = make_backend("local", workers=a.workers)
    try:
        rows = list(backend.map_unordered(profile, tasks, progress=TextProgress(desc="profile", min_interval_s=10.0)))
    finally:
        backend.close()
    rows.sort(key=lambda r: (r["controller"], r["scenario_id"]))
    summary = {}
    for c in ctrls:
        mine = [r for r in rows if r["controller"] == c]
        summary[c] = {"n": len(mine), "success": sum(r["outcome"] == "success" for r in mine),
                      **{k: float(np.mean([r[k] for r in mine if r[k] is not None]))
                         for k in ("amp_corr_first", "phase_corr_first", "stiff_corr_first", "amp_corr", "phase_corr",
                                   "stiff_corr", "wall_force_first_n", "wall_force_n", "supervisor",
                                   "strip_load_p90_n", "strip_over_enter_share")}}
    doc = {"preset": a.preset, "controllers": ctrls, "time_per_m_s": a.time_per_m,
           "checkpoints": {c: runs[c][1]["checkpoint"] for c in ctrls if runs[c][1]}, "n_scenarios": len(chosen), "summary": summary, "rows": rows,
           "command": "python scripts/closed_loop_profile.py " + " ".join(sys.argv[1:] if argv is None else argv),
           "code_version": code_version(), "package_versions": package_versions()}
    write_json_atomic(a.out, doc)
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
