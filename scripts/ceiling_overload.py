"""How hard each passable cell's ceiling gait presses the skin: its run watched by the safety supervisor.

    PYTHONPATH=src python scripts/ceiling_overload.py --ceiling src/snakeop/assets/ceiling.csv \
        --against src/snakeop/assets/ceiling_supervised.csv --workers 2 --out docs/analysis/ceiling_overload.json

Every passable cell of ``--ceiling`` has its best gait run again in full, open loop as the
table verified it, with the safety supervisor watching on the same inputs it reads in every
controller's pipeline but not acting (`snakeop.experiments.ceiling.CeilingGait`,
``supervisor_acts=False``). Per cell the file records the verdict and time (equal to the
table's: the commands are the same), the share of ticks the supervisor would have been
engaged, and the share on which a skin strip carried more than the max safe skin load.
With ``--against`` (a table of the same cells verified under the supervisor) each record
also holds that table's verdict, and the summary splits the cells by it.
Bad arguments get one line before any run.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from snakeop.analysis.ceiling import load_ceiling
from snakeop.control.supervisor import SupervisorConfig
from snakeop.core.errors import SpecError
from snakeop.core.provenance import code_version, package_versions, write_json_atomic
from snakeop.experiments.ceiling import cell_scene, verify_gait
from snakeop.experiments.parallel import TextProgress, make_backend


def watch(task: dict[str, Any]) -> dict[str, Any]:
    """Worker: one cell's gait, open loop, watched by the supervisor."""
    r = task["row"]  # a CeilingRow
    scene, _ = cell_scene(r.fixture, r.clearance, r.friction, r.length_m,
                          None if math.isnan(r.bend_radius_m) else r.bend_radius_m)
    ev = verify_gait(scene, r.params, time_limit_s=r.time_limit_s, supervisor=SupervisorConfig(),
                     supervisor_acts=False)
    return {"cell_id": r.cell_id, "fixture": r.fixture, "clearance": r.clearance, "friction": r.friction,
            "outcome": ev["outcome"], "time_to_exit_s": ev["time_to_exit_s"],
            "table_time_to_exit_s": r.time_to_exit_s, "supervisor_share": ev["supervisor_share"],
            "over_safe_load_share": ev["over_safe_load_share"], "supervised_passable": task["against"]}


def _stats(recs: list[dict]) -> dict[str, Any]:
    if not recs:
        return {"n_cells": 0}
    sup = np.array([r["supervisor_share"] for r in recs])
    over = np.array([r["over_safe_load_share"] for r in recs])
    return {"n_cells": len(recs), "supervisor_share_median": float(np.median(sup)),
            "supervisor_share_min": float(sup.min()), "supervisor_share_max": float(sup.max()),
            "over_safe_load_share_median": float(np.median(over)), "over_safe_load_share_max": float(over.max())}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ceiling", required=True, help="the open-loop table whose passable cells are watched")
    ap.add_argument("--against", default=None, help="the same cells verified under the supervisor")
    ap.add_argument("--fixtures", default="", help="comma-separated fixtures (default: all)")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    try:
        for flag, p in (("--ceiling", a.ceiling), ("--against", a.against)):
            if p is not None and not Path(p).is_file():
                raise SpecError(f"{flag} {p}: no such file")
        if not Path(a.out).parent.is_dir():
            raise SpecError(f"--out {a.out}: its folder does not exist")
        if a.workers < 1:
            raise SpecError(f"--workers must be >= 1, got {a.workers}")
        table = load_ceiling(a.ceiling)
        if table.supervised:
            raise SpecError(f"--ceiling {a.ceiling}: this table was verified under the supervisor already")
        other = load_ceiling(a.against) if a.against else None
        fixtures = {f for f in a.fixtures.split(",") if f}
        rows = [r for r in table.rows.values() if r.status == "ok" and r.passable
                and (not fixtures or r.fixture in fixtures)]
        if not rows:
            raise SpecError(f"--ceiling {a.ceiling}: no passable cell to watch")
    except SpecError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    verdict = lambda r: None if other is None or r.cell_id not in other else other.rows[r.cell_id].passable  # noqa: E731
    tasks = [{"row": r, "against": verdict(r)} for r in rows]
    backend = make_backend("local", workers=min(a.workers, len(tasks)))
    try:
        recs = list(backend.map_unordered(watch, tasks, progress=TextProgress(desc="watch", min_interval_s=10.0)))
    finally:
        backend.close()
    recs.sort(key=lambda r: r["cell_id"])
    summary = {"all": _stats(recs)}
    if other is not None:
        summary["supervised_passable"] = _stats([r for r in recs if r["supervised_passable"] is True])
        summary["supervised_impassable"] = _stats([r for r in recs if r["supervised_passable"] is False])
    doc = {"ceiling": a.ceiling, "against": a.against, "summary": summary, "cells": recs,
           "command": "python scripts/ceiling_overload.py " + " ".join(sys.argv[1:] if argv is None else argv),
           "code_version": code_version(), "package_versions": package_versions()}
    write_json_atomic(a.out, json.loads(json.dumps(doc, default=float), parse_constant=lambda c: None))
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
