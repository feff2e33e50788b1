"""What the head senses before a bend: run elbow traversals, write the figure and its numbers.

Regenerate the committed outputs (one process, single thread, ~2–3 CPU-minutes)::

    OMP_NUM_THREADS=1 MPLBACKEND=Agg PYTHONPATH=src python scripts/bend_sensing.py

Scenes: 90° elbows of centreline radius 0.5 and 0.7 m at κ 1.6 and 1.8, liner μ 0.45,
each turning left and (mirrored: the same passage with the arc's sign flipped) right,
behind a 0.45 m approach straight so that the head has 0.3 m of straight before the
arc after one full gait period (the current window) has passed. Seeds (sensor noise,
strip offsets) 1–3 for the left elbows and 4–6 for the mirrored ones: with the same seed
the two runs are identical along the straight and their turn-signed cues would cancel
there exactly, hiding the straight section's real spread. Controllers: the tuned fixed gait (``make_controller("fixed")``) and
the steering baseline (``make_controller("steering")``), 60 s each, or until the head
passes the exit 0.15 m beyond the arc, or a jam (the loop's referee).

Writes ``docs/figures/bend_sensing.png`` (two panels: turn-signed head pressure
imbalance and current DC against the distance to the arc, one line per controller with
its IQR band) and ``docs/figures/bend_sensing.json`` (bins, means, quartiles, ticks per
bin, onset distances, per-direction means, every traversal's outcome, provenance).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from snakeop.analysis.bend_sensing import (CURRENT_CUE_SIGN, DEFAULT_EDGES_M, DEFAULT_N_HEAD_LINKS,
                                           DEFAULT_N_JOINTS, PRESSURE_CUE_SIGN, bin_by_distance, first_bend,
                                           onset_distance, period_ticks, pool_cues)
from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.control.nominal import shipped_nominal
from snakeop.control.registry import make_controller
from snakeop.core.provenance import code_version, package_versions
from snakeop.core.spec import SnakeSpec
from snakeop.dynamics.passage import Arc, PassageParams, Straight
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import build_scene

ROOT = Path(__file__).resolve().parents[1]
RADII_M = (0.5, 0.7)
CLEARANCES = (1.6, 1.8)
FRICTION = 0.45
TURNS = (1, -1)
SEEDS = {1: (1, 2, 3), -1: (4, 5, 6)}  # by turn (module docstring)
CONTROLLERS = ("fixed", "steering")
APPROACH_M = 0.45
EXIT_PAST_ARC_M = 0.15
TIME_LIMIT_S = 60.0
SIGNALS = (("pressure_cue_n", "head pressure imbalance, turn-signed (N)"),
           ("current_cue_a", "current DC, joints 0–2, turn-signed (A)"))


def elbow(radius_m: float, clearance: float, turn: int, seed: int, spec: SnakeSpec) -> PassageParams:
    """A 90° elbow (left: turn = +1) behind an approach straight; exit 0.15 m past the arc."""
    arc = Arc(turn * 0.5 * math.pi, radius_m, segments=48)  # the elbow fixture's chord count
    return PassageParams(pieces=(Straight(APPROACH_M), arc, Straight(spec.body_length_m + 0.3)),
                         clearance=clearance, friction=FRICTION, wall="continuous", run_out_m=0.0,
                         exit_m=APPROACH_M + arc.length_m + EXIT_PAST_ARC_M, name="elbow", seed=seed)


def straight_ahead_contact_m(radius_m: float, clearance: float, spec: SnakeSpec) -> float:
    """Distance into the arc at which a head that kept straight on along the centreline
    would touch the outer wall: sqrt((R + g)^2 - R^2), g = (κ - 1) d / 2 the side gap
    (the gait's lateral swing of the head makes the real contact come earlier)."""
    g = 0.5 * (clearance - 1.0) * spec.diameter_m
    return round(math.sqrt((radius_m + g) ** 2 - radius_m**2), 4)


def run(verbose: bool = True) -> tuple[dict, dict]:
    """Every traversal; returns the JSON summary and the pooled cues per controller."""
    spec = SnakeSpec()
    cfg = LoopConfig(time_limit_s=TIME_LIMIT_S, log_sensors=True)
    runs, pooled = [], {}
    t0 = time.process_time()
    for name in CONTROLLERS:
        pairs, by_turn = [], {1: [], -1: []}
        for R in RADII_M:
            for k in CLEARANCES:
                for turn in TURNS:
                    for seed in SEEDS[turn]:
                        passage = elbow(R, k, turn, seed, spec)
                        tr = run_traversal(Rig(build_scene(passage, spec), seed=seed), make_controller(name, spec),
                                           config=cfg, seed=seed)
                        bend = first_bend(passage)
                        log = {key: tr.log[key] for key in ("head_s", "obs_pressure", "obs_current")}
                        pairs.append((log, bend))
                        by_turn[turn].append((log, bend))
                        runs.append({"controller": name, "bend_radius_m": R, "clearance": k, "turn": turn,
                                     "seed": seed, "outcome": tr.meta["outcome"], "t_s": float(tr.log["t"][-1]),
                                     "final_distance_m": float(tr.log["head_s"][-1] - bend.start_m)})
                        if verbose:
                            r = runs[-1]
                            print(f"{name:8s} R={R} κ={k} turn={turn:+d} seed={seed}: {r['outcome']:8s} "
                                  f"d_end={r['final_distance_m']:+.3f} m  t={r['t_s']:.1f} s", flush=True)
        pooled[name] = (pool_cues(pairs, spec), {t: pool_cues(p, spec) for t, p in by_turn.items()})
    cpu_s = time.process_time() - t0
    out = {
        "what": "turn-signed head pressure imbalance and current DC against the head's distance to the arc",
        "command": "OMP_NUM_THREADS=1 MPLBACKEND=Agg PYTHONPATH=src python scripts/bend_sensing.py",
        "code_version": code_version(),
        "package_versions": package_versions(),
        "cpu_s": round(cpu_s, 1),
        "sign_convention": (f"turn-signed = turn (+1 left arc, -1 right) x cue sign x raw; cue signs: pressure "
                            f"{PRESSURE_CUE_SIGN:+d} (raw = mean(left) - mean(right) strips), current "
                            f"{CURRENT_CUE_SIGN:+d} (raw = one-period mean of the joint currents); positive = "
                            "the signal points into the bend ('turn left' in a left elbow)"),
        "settings": {"n_head_links": DEFAULT_N_HEAD_LINKS, "n_joints": DEFAULT_N_JOINTS,
                     "period_s": shipped_nominal().period_s,
                     "window_ticks": period_ticks(shipped_nominal().period_s, spec.control_period_s),
                     "edges_m": [float(e) for e in DEFAULT_EDGES_M],
                     "onset_rule": "first bin (lower edge >= -0.2 m) whose mean exceeds the median + 2 IQR of the "
                                   "ticks at d < -0.2 m"},
        "scenes": {"fixture": "90 deg elbow behind a straight (scripts/bend_sensing.py:elbow)",
                   "bend_radius_m": list(RADII_M), "clearance": list(CLEARANCES), "friction": FRICTION,
                   "turns": list(TURNS), "approach_m": APPROACH_M, "exit_past_arc_m": EXIT_PAST_ARC_M,
                   "time_limit_s": TIME_LIMIT_S, "seeds": {"left": list(SEEDS[1]), "right": list(SEEDS[-1])}},
        "straight_ahead_contact_m": {f"R{R}_k{k}": straight_ahead_contact_m(R, k, spec)
                                     for R in RADII_M for k in CLEARANCES},
        "controllers": {},
        "runs": runs,
    }
    for name, (cues, per_turn) in pooled.items():
        entry = {}
        for key, _ in SIGNALS:
            b = bin_by_distance(cues["distance_m"], cues[key])
            on = onset_distance(cues["distance_m"], cues[key], b)
            entry[key] = {"bins": b.to_dict(), "onset": on.to_dict(),
                          **{f"mean_{w}_by_turn": _turn_means(per_turn, key, lo, hi)
                             for w, (lo, hi) in WINDOWS_M.items()}}
        entry["success_rate"] = float(np.mean([r["outcome"] == "success" for r in runs if r["controller"] == name]))
        out["controllers"][name] = entry
    return out, pooled


#: distance windows of the per-direction means (m): the straight just before the arc, the arc's first 0.3 m
WINDOWS_M = {"before_arc_-0.2_to_0m": (-0.2, 0.0), "in_arc_0_to_0.3m": (0.0, 0.3)}
_RAW = {"pressure_cue_n": "pressure_imbalance_n", "current_cue_a": "current_dc_a"}


def _turn_means(per_turn: dict, key: str, lo: float, hi: float) -> dict:
    """Mean turn-signed cue and mean raw signal (the rig's signs) per turning direction in [lo, hi)."""
    out = {}
    for turn, c in per_turn.items():
        side = "left" if turn == 1 else "right"
        for name, k in (("turn_signed", key), ("raw", _RAW[key])):
            sel = (c["distance_m"] >= lo) & (c["distance_m"] < hi) & np.isfinite(c[k])
            out[f"{side}_{name}"] = round(float(np.mean(c[k][sel])), 5) if sel.any() else None
    return out


def plot(summary: dict, path: Path) -> None:
    fig = Figure(figsize=(9.0, 3.6), constrained_layout=True)
    axes = fig.subplots(1, 2, sharex=True)
    colours = {"fixed": "tab:blue", "steering": "tab:orange"}
    for ax, (key, label) in zip(axes, SIGNALS):
        for name, entry in summary["controllers"].items():
            b = entry[key]["bins"]
            x = np.array(b["centres_m"])
            f = lambda k: np.array([np.nan if v is None else v for v in b[k]])  # noqa: E731
            c = colours.get(name)
            ax.fill_between(x, f("q25"), f("q75"), color=c, alpha=0.2, linewidth=0)
            ax.plot(x, f("mean"), color=c, label=f"{name} (mean; band: IQR)")
            on = entry[key]["onset"]["distance_m"]
            if on is not None:
                ax.axvline(on, color=c, linestyle=":", linewidth=1)
        ax.axvline(0.0, color="k", linewidth=0.8)
        ax.axhline(0.0, color="0.5", linewidth=0.6)
        ax.set_xlabel("head distance to the arc's start (m)")
        ax.set_ylabel(label)
    axes[0].legend(fontsize=8, loc="upper left")
    fig.suptitle("What the head senses at an elbow (R 0.5/0.7 m, κ 1.6/1.8, μ 0.45, both turns; "
                 "dotted: onset)", fontsize=9)
    fig.savefig(path, dpi=120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out-dir", type=Path, default=ROOT / "docs" / "figures")
    args = ap.parse_args()
    args.out_dir.mkdir(parents=True, exist_ok=True)
    summary, _ = run()
    (args.out_dir / "bend_sensing.json").write_text(json.dumps(summary, indent=1, ensure_ascii=False) + "\n")
    plot(summary, args.out_dir / "bend_sensing.png")
    print(f"wrote {args.out_dir / 'bend_sensing.json'} and bend_sensing.png ({summary['cpu_s']} CPU s)")


if __name__ == "__main__":
    main()
