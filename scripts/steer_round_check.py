"""Closed-loop check of steering students on 12 paper-like elbows (no disturbance): which round to ship.

    PYTHONPATH=src python scripts/steer_round_check.py --checkpoints data/steer/train0/operator \
        data/steer/train1/operator data/steer/train2/operator --out docs/analysis/steer_rounds.json

The elbows are the paper design's passable elbow cells (κ 1.6, 1.8 × μ 0.32, 0.68 × radius
0.4, 0.5, 0.7 m, length as in the campaign), one scene each with seeds 900-911, which no
campaign, tuning or training run uses; 60 s each. The privileged expert over gano_boundary
(`gano_steering_privileged`) runs the same scenes as the reference.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.control.registry import make_controller
from snakeop.core.provenance import code_version, write_json_atomic
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.experiments.scenarios import elbow_length_m

CELLS = [(k, mu, r) for k in (1.6, 1.8) for mu in (0.32, 0.68) for r in (0.4, 0.5, 0.7)]


def check(controller_factory) -> dict:
    rows = []
    for i, (k, mu, r) in enumerate(CELLS):
        p = SceneParams(fixture="elbow", clearance=k, friction=mu, bend_radius_m=r,
                        length_m=elbow_length_m(1.0, r, 0.15), seed=900 + i)
        tr = run_traversal(Rig(build_scene(p), seed=p.seed), controller_factory(),
                           config=LoopConfig(time_limit_s=60.0, log_sensors=False), seed=p.seed)
        rows.append({"clearance": k, "friction": mu, "bend_radius_m": r, "seed": p.seed, "outcome": tr.meta["outcome"],
                     "max_progress_m": float(tr.log["head_s"].max()), "t_s": float(tr.log["t"][-1])})
    return {"successes": sum(r["outcome"] == "success" for r in rows), "n": len(rows), "trials": rows}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoints", nargs="+", required=True, help="steering operator checkpoints")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    res = {"code_version": code_version(), "cells": CELLS, "time_limit_s": 60.0,
           "expert": check(lambda: make_controller("gano_steering_privileged"))}
    for ck in args.checkpoints:
        key = "/".join(Path(ck).parts[-3:-1])  # e.g. steer/train1 for data/steer/train1/operator
        res[key] = check(lambda ck=ck: make_controller("gano_steer", checkpoint=ck))
        print(key, res[key]["successes"], flush=True)
    write_json_atomic(Path(args.out), res)
    print(json.dumps({k: v["successes"] for k, v in res.items() if isinstance(v, dict)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
