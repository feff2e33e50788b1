"""Closed-loop check of steering students on scenes no campaign uses (no disturbance): which round to ship.

    PYTHONPATH=src python scripts/steer_round_check.py --checkpoints data/steer/train0/operator \
        data/steer/train1/operator data/steer/train2/operator --out docs/analysis/steer_rounds.json \
        [--low-kappa] [--turns] [--block-turns] [--references steering_privileged] [--workers 2]

Up to four sets, 60 s each:

* elbows: the paper design's passable elbow cells (κ 1.6, 1.8 × μ 0.32, 0.68 × radius
  0.4, 0.5, 0.7 m, length as in the campaign), one scene each with seeds 900-911;
* low-κ straights (``--low-kappa``): straight, rubble and tray at κ 1.4 × μ 0.32, 0.68,
  two scenes each with seeds 920-931 (where a bend that fires without a bend costs most);
* turns both ways (``--turns``): a 90° right-hand arc (radius 0.5, 0.7 m) and an S-bend
  (50° then 100° the other way, radii 0.5 and 0.6 m, starting left and starting right),
  each at κ 1.6 and 1.8, μ 0.45, continuous walls, seeds 940-947. The campaign's elbows all
  turn left; these measure the right turn and the reversal without the held-out passages'
  shapes (60°, 135°, or an S-bend of 60° then 135°);
* the same turns walled with blocks (``--block-turns``): the rubble slot's blocks, 30 %
  loose, seeds 950-957. The held-out 135° bend is the only held-out passage with such
  walls; these measure a bend whose walls have gaps and give way, without its shape.

Each checkpoint's `self_read_gain` (how much of its own executed bend it reads back as a
bend) is recorded beside its counts.

No campaign, tuning or training run uses these seeds. The privileged expert over
gano_boundary (`gano_steering_privileged`) runs the same scenes as the reference, and
``--references`` adds registry rows (e.g. fixed, steering_privileged).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

from snakeop.cli._common import UserError, writable_file
from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.control.registry import make_controller
from snakeop.core.provenance import code_version, write_json_atomic
from snakeop.dynamics.passage import Arc, PassageParams, Straight
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.experiments.parallel import make_backend
from snakeop.experiments.scenarios import elbow_length_m
from snakeop.experiments.steer_dagger import self_read_gain

CELLS = [(k, mu, r) for k in (1.6, 1.8) for mu in (0.32, 0.68) for r in (0.4, 0.5, 0.7)]
LOW_KAPPA = [(fx, 1.4, mu) for fx in ("straight", "rubble", "tray") for mu in (0.32, 0.68) for _ in range(2)]
#: (name, κ, arcs as (degrees, radius m); + turns left) of ``--turns``.
TURNS = [(name, k, arcs) for k in (1.6, 1.8) for name, arcs in
         (("right_90_r05", ((-90.0, 0.5),)), ("right_90_r07", ((-90.0, 0.7),)),
          ("s_left_right", ((50.0, 0.5), (-100.0, 0.6))), ("s_right_left", ((-50.0, 0.5), (100.0, 0.6))))]


def turn_scenes() -> list[PassageParams]:
    return [PassageParams(pieces=(Straight(0.2), *(Arc(math.radians(a), r) for a, r in arcs), Straight(0.3)),
                          clearance=k, friction=0.45, wall="continuous", name=name, seed=940 + i)
            for i, (name, k, arcs) in enumerate(TURNS)]


def block_turn_scenes() -> list[PassageParams]:
    """`turn_scenes`' shapes walled with blocks (30 % loose), seeds 950-957."""
    return [dataclasses.replace(p, wall="blocks", loose_fraction=0.3, name="blocks_" + p.name, seed=950 + i)
            for i, p in enumerate(turn_scenes())]


def scenes(low_kappa: bool, turns: bool = False, block_turns: bool = False) -> list[SceneParams | PassageParams]:
    out: list[SceneParams | PassageParams] = [
        SceneParams(fixture="elbow", clearance=k, friction=mu, bend_radius_m=r, length_m=elbow_length_m(1.0, r, 0.15),
                    seed=900 + i) for i, (k, mu, r) in enumerate(CELLS)]
    if low_kappa:
        out += [SceneParams(fixture=fx, clearance=k, friction=mu, length_m=1.0, seed=920 + i)
                for i, (fx, k, mu) in enumerate(LOW_KAPPA)]
    return out + (turn_scenes() if turns else []) + (block_turn_scenes() if block_turns else [])


#: each check set's result keys: (successes, scenes)
SET_KEYS = {"elbows": ("successes", "n"), "low_kappa": ("low_kappa_successes", "low_kappa_n"),
            "turns": ("turn_successes", "turn_n"), "block_turns": ("block_turn_successes", "block_turn_n")}


def check_set(p: SceneParams | PassageParams) -> str:
    """The check set a scene of `scenes` belongs to (a `SET_KEYS` key)."""
    if isinstance(p, PassageParams):
        return "block_turns" if p.wall == "blocks" else "turns"
    return "elbows" if p.fixture == "elbow" else "low_kappa"


def trial(task: dict) -> dict:
    """Worker: one registry controller (``factory``, ``kwargs``) on one check scene → its row."""
    p = task["scene"]
    passage = isinstance(p, PassageParams)
    tr = run_traversal(Rig(build_scene(p), seed=p.seed), make_controller(task["factory"], **task["kwargs"]),
                       config=LoopConfig(time_limit_s=60.0, log_sensors=False), seed=p.seed)
    elbow = not passage and p.fixture == "elbow"
    return {"fixture": "turn:" + p.name if passage else p.fixture, "set": check_set(p), "clearance": p.clearance,
            "friction": p.friction, "bend_radius_m": p.bend_radius_m if elbow else None,
            "seed": p.seed, "outcome": tr.meta["outcome"], "max_progress_m": float(tr.log["head_s"].max()),
            "t_s": float(tr.log["t"][-1])}


def check(backend, factory: str, kwargs: dict | None = None, low_kappa: bool = False, turns: bool = False,
          block_turns: bool = False) -> dict:
    tasks = [{"scene": p, "factory": factory, "kwargs": dict(kwargs or {})}
             for p in scenes(low_kappa, turns, block_turns)]
    rows = sorted(backend.map_unordered(trial, tasks), key=lambda r: r["seed"])
    res: dict = {"trials": rows}
    for name, (k_success, k_n) in SET_KEYS.items():
        mine = [r for r in rows if r["set"] == name]
        if mine or name == "elbows":  # the elbows always run; another set only when asked for
            res[k_success] = sum(r["outcome"] == "success" for r in mine)
            res[k_n] = len(mine)
    return res


def _counts(r: dict) -> list:
    return [r["successes"], r.get("low_kappa_successes"), r.get("turn_successes"), r.get("block_turn_successes")]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoints", nargs="+", required=True, help="steering operator checkpoints")
    ap.add_argument("--low-kappa", action="store_true", help="also the 12 low-κ straight scenes")
    ap.add_argument("--turns", action="store_true", help="also the 8 right turns and S-bends")
    ap.add_argument("--block-turns", action="store_true", help="also the 8 turns walled with blocks")
    ap.add_argument("--no-expert", action="store_true", help="skip the gano_steering_privileged reference")
    ap.add_argument("--workers", type=int, default=1, help="local worker processes (default 1)")
    ap.add_argument("--references", default="", help="comma-separated registry rows run beside the expert")
    ap.add_argument("--deadband", type=float, default=0.0, help="the students' b_0 soft threshold (rad)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    if args.workers < 1:
        raise SystemExit(f"steer_round_check.py: error: --workers must be >= 1, got {args.workers}")
    for ck in args.checkpoints:
        if not (Path(ck) / "config.json").is_file():
            raise SystemExit(f"steer_round_check.py: error: --checkpoints: no checkpoint at {ck}")
    try:
        writable_file(args.out, "--out", create=False)
    except UserError as exc:
        raise SystemExit(f"steer_round_check.py: error: {exc}") from None
    sets = {"low_kappa": args.low_kappa, "turns": args.turns, "block_turns": args.block_turns}
    res = {"command": "python scripts/steer_round_check.py " + " ".join(sys.argv[1:]),
           "code_version": code_version(), "cells": CELLS, "time_limit_s": 60.0, "deadband_rad": args.deadband,
           "low_kappa_cells": LOW_KAPPA if args.low_kappa else [], "turn_cells": TURNS if args.turns else [],
           "block_turn_cells": TURNS if args.block_turns else []}
    backend = make_backend("local", workers=args.workers)
    try:
        if not args.no_expert:
            res["expert"] = check(backend, "gano_steering_privileged", **sets)
        for name in filter(None, args.references.split(",")):
            res[name] = check(backend, name, **sets)
            print(name, *_counts(res[name]), flush=True)
        for ck in args.checkpoints:
            key = "/".join(Path(ck).parts[-3:-1])  # e.g. steer/train1 for data/steer/train1/operator
            if args.deadband:
                key += f"@deadband{args.deadband:g}"
            res[key] = check(backend, "gano_steer", {"checkpoint": str(ck), "deadband_rad": args.deadband}, **sets)
            res[key]["self_read_gain"] = self_read_gain(ck)["gain"]
            print(key, *_counts(res[key]), flush=True)
    finally:
        backend.close()
    write_json_atomic(Path(args.out), res)
    print(json.dumps({k: _counts(v) for k, v in res.items() if isinstance(v, dict)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
