"""How the tuned nominal's progress changes with a constant phase (and amplitude) offset, per κ.

    PYTHONPATH=src python scripts/phase_map.py --out docs/analysis/phase_map.json \
        [--clearances 1.3,1.35,1.4,1.45,1.5,1.6,1.8] [--dphi -0.3,-0.2,-0.1,0,0.1,0.2,0.3] \
        [--damp 0] [--keep-envelope] [--time-limit 30] [--workers 2]

A fixed gait (the `fixed` controller, the shipped nominal with its stiffness) runs from
the start of a straight passage (friction 0.45, seed 0) with its phase lag moved by Δφ
and its amplitude by ΔA, for every κ × Δφ × ΔA of the grid; with ``--keep-envelope`` also
at the amplitude that keeps the nominal's lateral width at the moved lag
(`snakeop.serpenoid.envelope_keeping_amplitude`, the envelope coordinates' ΔW = 0). Per
cell: the outcome, the head's progress at 2, 4 and 8 s (None past the traversal's end)
and at the end, the mean speed, the passage width and the gait's `envelope_width`. This
is the map the teacher's labels and a student's corrections act on: how far from the
nominal a constant correction can go before the snake stops or backs up. Prints one JSON
object (written with ``--out``, beside the code and package versions).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.control.nominal import shipped_nominal
from snakeop.control.registry import make_controller
from snakeop.core.provenance import code_version, package_versions, write_json_atomic
from snakeop.core.spec import SnakeSpec
from snakeop.dynamics import Rig, SceneParams, build_scene
from snakeop.serpenoid import envelope_keeping_amplitude, envelope_width

PROBE_TIMES_S = (2.0, 4.0, 8.0)


def _floats(text: str, flag: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise SystemExit(f"error: {flag} must be comma-separated numbers, got {text!r}") from None
    if not vals or not all(np.isfinite(vals)):
        raise SystemExit(f"error: {flag} must hold finite numbers, got {text!r}")
    return vals


def run_cell(task: tuple[float, float, float | None, float, float]) -> dict:
    """One κ × Δφ × ΔA cell (ΔA None: the envelope-keeping amplitude) from the passage's start."""
    kappa, dphi, damp, friction, time_limit = task
    nom = shipped_nominal()
    keep = damp is None
    if keep:
        a_kept = envelope_keeping_amplitude(nom.amplitude_rad, nom.phase_lag_rad + dphi, nom.phase_lag_rad)
        damp = a_kept - nom.amplitude_rad
    gait = dataclasses.replace(nom, phase_lag_rad=nom.phase_lag_rad + dphi, amplitude_rad=nom.amplitude_rad + damp)
    scene = build_scene(SceneParams(fixture="straight", clearance=kappa, friction=friction))
    tr = run_traversal(Rig(scene, seed=0), make_controller("fixed", nominal=gait),
                       config=LoopConfig(time_limit_s=time_limit))
    t, s = np.asarray(tr.log["t"]), np.asarray(tr.log["head_s"])
    # the head's progress at each probe time the traversal reached (None: it ended before)
    at = {f"head_s_{p:g}s": float(s[np.searchsorted(t, p)]) if p <= t[-1] else None for p in PROBE_TIMES_S}
    return {"clearance": kappa, "dphi_rad": dphi, "damp_rad": float(damp), "envelope_kept": keep,
            "envelope_width_m": envelope_width(gait, SnakeSpec()), "width_m": scene.width_m,
            "outcome": tr.meta["outcome"],
            "elapsed_s": float(t[-1]), "head_s_end": float(s[-1]), "speed_m_s": float(s[-1] / max(t[-1], 1e-9)), **at}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", help="JSON file (its folder must exist)")
    ap.add_argument("--clearances", default="1.3,1.35,1.4,1.45,1.5,1.6,1.8")
    ap.add_argument("--dphi", default="-0.3,-0.2,-0.1,0,0.1,0.2,0.3", help="phase-lag offsets (rad)")
    ap.add_argument("--damp", default="0", help="amplitude offsets (rad)")
    ap.add_argument("--keep-envelope", action="store_true",
                    help="also run each Δφ at the amplitude that keeps the nominal's lateral width")
    ap.add_argument("--friction", type=float, default=0.45)
    ap.add_argument("--time-limit", type=float, default=30.0)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    kappas, dphis, damps = (_floats(args.clearances, "--clearances"), _floats(args.dphi, "--dphi"),
                            _floats(args.damp, "--damp"))
    if min(kappas) <= 1.0:
        raise SystemExit("error: --clearances must be above 1 (κ = width / body diameter)")
    if not (args.time_limit > 0 and args.friction > 0 and args.workers >= 1):
        raise SystemExit("error: --time-limit and --friction must be positive and --workers ≥ 1")
    if args.out and not Path(args.out).resolve().parent.is_dir():
        raise SystemExit(f"error: --out {args.out}: its folder does not exist")
    nom = shipped_nominal()
    if min(nom.amplitude_rad + d for d in damps) <= 0:
        raise SystemExit(f"error: --damp takes the amplitude ({nom.amplitude_rad} rad) to zero or below")
    amps: list[float | None] = list(damps) + ([None] if args.keep_envelope else [])
    tasks = [(k, p, a, args.friction, args.time_limit) for k in kappas for p in dphis for a in amps]
    if args.workers == 1:
        cells = [run_cell(t) for t in tasks]
    else:
        with ProcessPoolExecutor(args.workers) as pool:
            cells = list(pool.map(run_cell, tasks))
    out = {"nominal": dataclasses.asdict(nom), "friction": args.friction, "time_limit_s": args.time_limit,
           "seed": 0, "fixture": "straight", "cells": cells, "code_version": code_version(),
           "package_versions": package_versions()}
    text = json.dumps(out, indent=1)
    if args.out:
        write_json_atomic(args.out, out)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
