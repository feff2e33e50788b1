"""What a perfect width estimate buys: the privileged width references on the paper preset's cells.

    PYTHONPATH=src python scripts/width_oracle.py --out docs/analysis/width_oracle.json \
        [--controllers gano_width_oracle,recurrent_width_oracle] [--margins 0] [--bound envelope] \
        [--clearances 1.4] [--fixtures straight,rubble,tray] [--workers 2]

Runs each privileged width reference (`snakeop.operator.width.WithTrueWidth`: the scene's
narrowest width minus ``margin`` bounding the wave) on the paper preset's scenarios of the
chosen κ and fixtures, with each scenario's own trial seed, exactly as the campaign runs
them (`snakeop.experiments.trial.run_trial`). A negative margin overstates the width (an
estimate that errs wide). ``--bound rows`` hands the width to the projection's clearance
rows instead of the envelope cap. Prints one JSON object (written with ``--out``): per
margin the successes per fixture and every row (scenario, success, completion time,
progress), beside the code and package versions.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict

from snakeop.cli._common import UserError, listed, writable_file
from snakeop.core.provenance import code_version, package_versions, write_json_atomic
from snakeop.experiments.campaign import preset
from snakeop.experiments.scenarios import sample_design
from snakeop.experiments.trial import run_trials, trial_task
from snakeop.operator.width import WithTrueWidth



def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None)
    ap.add_argument("--controllers", default="gano_width_oracle,recurrent_width_oracle")
    ap.add_argument("--margins", default="0", help="margins (m) subtracted from the true width")
    ap.add_argument("--bound", default="envelope", choices=WithTrueWidth.BOUNDS)
    ap.add_argument("--clearances", default="1.4")
    ap.add_argument("--fixtures", default="straight,rubble,tray")
    ap.add_argument("--workers", type=int, default=1)
    args = ap.parse_args(argv)
    controllers = listed(args.controllers, "--controllers")
    margins = listed(args.margins, "--margins", float)
    kappas = listed(args.clearances, "--clearances", float)
    fixtures = listed(args.fixtures, "--fixtures")
    if args.workers < 1:
        raise SystemExit(f"error: --workers must be >= 1, got {args.workers}")
    for c in controllers:
        if not c.endswith("_width_oracle"):
            raise SystemExit(f"error: {c} is not a width reference (gano_width_oracle, recurrent_width_oracle)")
    for m in margins:
        if not -0.1 <= m <= 0.1:
            raise SystemExit(f"error: margin {m} m is outside [-0.1, 0.1]")
    if args.out:
        writable_file(args.out, "--out", create=False)
    cfg = preset("paper", controllers=tuple(controllers))
    design = sample_design(cfg.space, cfg.n_scenarios, cfg.seed)
    scenarios = [s for s in design if s["fixture"] in fixtures and round(s["clearance"], 4) in kappas]
    tasks = []
    for m in margins:
        for c in controllers:
            for sc in scenarios:
                tasks.append(trial_task(f"{c}/{m}/{sc['scenario_id']}", "width_oracle", c, sc, loop=cfg.loop_for(sc),
                                        controller_kwargs={"margin_m": m, "bound": args.bound},
                                        code_version=code_version(), design_seed=cfg.seed))
    rows = []
    try:
        for r in run_trials(tasks, workers=args.workers):
            c, m, _ = r["trial_key"].split("/")
            mt = r["metrics"]
            rows.append({"controller": c, "margin_m": float(m), "scenario_id": r["scenario_id"],
                         "fixture": r["scenario"]["fixture"], "clearance": r["scenario"]["clearance"],
                         "success": bool(mt["success"]), "completion_time_s": mt.get("completion_time_s"),
                         "progress_frac": mt.get("progress_frac")})
    except RuntimeError as exc:
        raise SystemExit(f"error: {exc}") from None
    rows.sort(key=lambda r: (r["controller"], r["margin_m"], r["scenario_id"]))
    summary: dict = defaultdict(dict)
    for c in controllers:
        for m in margins:
            sel = [r for r in rows if r["controller"] == c and r["margin_m"] == m]
            summary[c][f"{m:g}"] = {f: f"{sum(r['success'] for r in sel if r['fixture'] == f)}/"
                                       f"{sum(r['fixture'] == f for r in sel)}" for f in fixtures}
    doc = {"bound": args.bound, "clearances": kappas, "fixtures": fixtures, "summary": summary, "rows": rows,
           "command": "python scripts/width_oracle.py " + " ".join(sys.argv[1:] if argv is None else argv),
           "code_version": code_version(), "package_versions": package_versions()}
    if args.out:
        write_json_atomic(args.out, doc)
    print(json.dumps({"summary": summary}, indent=1))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except UserError as exc:  # a bad argument: one line, before any trial
        sys.exit(f"error: {exc}")
