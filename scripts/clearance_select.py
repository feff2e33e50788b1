"""Choosing a clearance estimator on training scenes: each candidate in closed loop, GANO and the GRU alike.

    PYTHONPATH=src python scripts/clearance_select.py --estimators EST1,EST2 \
        [--controllers gano_width,recurrent_width] [--floor nominal] [--n 16] [--workers 2] \
        [--out docs/analysis/clearance_selection.json]

The scenes are the tuning's held-back training design (`TRAINING_DESIGN_SEEDS["verify"]`,
the paper preset's space, never its evaluation seed): the first ``--n`` non-elbow scenarios
at κ 1.4 and the first ``--n`` at κ above 1.4, each with its own trial seed. Every
``*_width`` controller runs with each candidate estimator; ``none`` runs the wrapped
checkpoint without a bound (``gano_width`` → ``gano_scale``, ``recurrent_width`` →
``recurrent_scale``, ``*_steer_width`` → ``*_steer_dart``). Prints, per controller ×
estimator × κ group, the successes and the mean speed of the successful trials; ``--out``
writes that and every row as JSON beside the code and package versions.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

from snakeop.cli._common import UserError, writable_file
from snakeop.core.provenance import code_version, package_versions, write_json_atomic
from snakeop.experiments.campaign import preset
from snakeop.experiments.scenarios import sample_design
from snakeop.experiments.trial import run_trials, trial_task
from snakeop.experiments.tuning import TRAINING_DESIGN_SEEDS

UNBOUNDED = {"gano_width": "gano_scale", "recurrent_width": "recurrent_scale",
             "gano_steer_width": "gano_steer_dart", "recurrent_steer_width": "recurrent_steer_dart"}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--estimators", required=True, help="comma-separated clearance checkpoints, or none")
    ap.add_argument("--controllers", default="gano_width,recurrent_width")
    ap.add_argument("--floor", default="nominal", choices=["nominal", "none"])
    ap.add_argument("--n", type=int, default=16, help="scenarios per κ group")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    ests = [e.strip() for e in args.estimators.split(",") if e.strip()]
    ctrls = [c.strip() for c in args.controllers.split(",") if c.strip()]
    bad = [c for c in ctrls if c not in UNBOUNDED]
    if bad or not ctrls or not ests:
        raise SystemExit(f"error: --controllers must name some of {', '.join(UNBOUNDED)} and --estimators one or more")
    if args.n < 1 or args.workers < 1:
        raise SystemExit("error: --n and --workers must be >= 1")
    if args.out:
        writable_file(args.out, "--out", create=False)
    for e in ests:
        if e != "none" and not (Path(e) / "config.json").is_file():
            raise SystemExit(f"error: --estimators {e}: no clearance checkpoint there")
    cfg = preset("paper")
    design = sample_design(cfg.space, cfg.n_scenarios, TRAINING_DESIGN_SEEDS["verify"])
    pool = [s for s in design if s["fixture"] != "elbow" and s["clearance"] >= 1.4]
    scenes = [s for s in pool if s["clearance"] == 1.4][:args.n] + [s for s in pool if s["clearance"] > 1.4][:args.n]
    tasks = []
    for c in ctrls:
        for e in ests:
            name = UNBOUNDED[c] if e == "none" else c
            kw = {} if e == "none" else {"clearance": e, "floor": args.floor}
            for sc in scenes:
                tasks.append(trial_task(f"{c}|{e}|{sc['scenario_id']}", "clearance_select", name, sc,
                                        loop=cfg.loop_for(sc), controller_kwargs=kw, code_version=code_version(),
                                        design_seed=TRAINING_DESIGN_SEEDS["verify"]))
    rows = []
    try:
        for r in run_trials(tasks, workers=args.workers):
            c, e, sid = r["trial_key"].split("|")
            rows.append({"controller": c, "estimator": e if e == "none" else Path(e).name, "scenario_id": sid,
                         "fixture": r["scenario"]["fixture"], "clearance": r["scenario"]["clearance"],
                         "success": bool(r["metrics"]["success"]), "speed_m_s": r["metrics"].get("speed_m_s")})
    except RuntimeError as exc:
        raise SystemExit(f"error: {exc}") from None
    groups: dict = defaultdict(list)
    for r in rows:
        groups[(r["controller"], r["estimator"], "k1.4" if r["clearance"] == 1.4 else "k>1.4")].append(r)
    summary = {}
    for (c, e, g), grp in sorted(groups.items()):
        ok = [r for r in grp if r["success"]]
        summary.setdefault(c, {}).setdefault(e, {})[g] = {
            "success": f"{len(ok)}/{len(grp)}",
            "mean_speed_cm_s": round(100 * sum(r["speed_m_s"] for r in ok) / len(ok), 2) if ok else None}
    print(json.dumps(summary, indent=1))
    if args.out:
        write_json_atomic(args.out, {"floor": args.floor, "summary": summary, "rows": sorted(
            rows, key=lambda r: (r["controller"], r["estimator"], r["scenario_id"])),
            "command": "python scripts/clearance_select.py " + " ".join(sys.argv[1:] if argv is None else argv),
            "estimators": [e if e == "none" else Path(e).name for e in ests],
            "code_version": code_version(), "package_versions": package_versions()})
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except UserError as exc:  # a bad argument: one line, before any trial
        sys.exit(f"error: {exc}")
