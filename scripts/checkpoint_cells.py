"""Checkpoints that are not registry rows, on the paper preset's cells, paired.

    PYTHONPATH=src python scripts/checkpoint_cells.py --out docs/analysis/phase_lag.json \
        --candidate gano_joint=gano:runs/lag_ab/joint/operator \
        --candidate gano_lag=gano:runs/lag_ab/lag/operator \
        [--pair gano_lag:gano_joint] [--clearances 1.4,1.6,1.8] [--fixtures straight,rubble,tray] [--workers 2]
    # a new checkpoint paired with rows measured before (here round 12's gano_joint)
    PYTHONPATH=src python scripts/checkpoint_cells.py --candidate gano_ocp=gano:runs/ocp_ab/joint/operator \
        --against-rows docs/analysis/lag_ab_paper.json --pair gano_ocp:gano_joint ...

Each candidate is NAME=FACTORY:CHECKPOINT: a registered controller factory that takes a
``checkpoint`` (``gano``, ``recurrent``, ...) given another checkpoint directory, so that
a training experiment can be measured in closed loop before (or without) shipping it. Every
candidate runs the paper preset's scenarios of the chosen κ and fixtures with each
scenario's own trial seed, exactly as the campaign runs them
(`snakeop.experiments.trial.run_trial`, the deployed pipeline). Prints one JSON object
(written with ``--out``): per candidate the successes per fixture × κ and the mean speed
where it succeeds; per ``--pair A:B`` the paired bootstrap 95 % CI of the success
difference (pp) and of the speed difference where both succeed; per controller (candidates
and earlier rows) the success over the scenarios in passable cells of the shipped ceiling
table (as `snakeop report`'s ceiling section counts them); every row; the
checkpoints' paths, the command, the code and package versions. ``--against-rows`` pairs
with the rows of an earlier output, or of a `scripts/paired_rows.py` file (same scenarios
and trial seeds, checked), so that a new checkpoint is paired with one measured before
without running it again. Bad arguments get
one line before any trial runs.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from snakeop.analysis.ceiling import load_ceiling
from snakeop.analysis.report import both_succeeded, passable_flags
from snakeop.analysis.stats import paired_bootstrap
from snakeop.cli._common import UserError, checkpoint_candidate, listed, writable_file
from snakeop.core.provenance import code_version, package_versions, write_json_atomic
from snakeop.experiments.campaign import preset
from snakeop.experiments.scenarios import sample_design
from snakeop.experiments.trial import run_trials, trial_task



def _earlier_rows(paths: list[str], names: list[str]) -> list[dict]:
    """The rows of earlier outputs of this script (or of scripts/paired_rows.py, whose rows are
    its one ``controller``'s), checked before any trial runs."""
    rows: list[dict] = []
    for path in paths:
        try:
            doc = json.loads(Path(path).read_text())
            got = [{"controller": doc.get("controller"), **r} for r in doc["rows"]]
            if not all({"controller", "scenario_id", "seed", "success", "speed_m_s"} <= set(r) for r in got):
                raise KeyError("a row lacks controller, scenario_id, seed, success or speed_m_s")
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise SystemExit(f"error: --against-rows {path}: not an output of this script ({exc})") from None
        clash = sorted({r["controller"] for r in got} & (set(names) | {r["controller"] for r in rows}))
        if clash:
            raise SystemExit(f"error: --against-rows {path}: controller names {clash} are taken")
        rows += got
    return rows


def pair_rows(rows: list[dict], earlier: list[dict], pairs: list[tuple[str, str]]) -> dict:
    """Paired CIs of ``pairs`` over this run's ``rows`` and the ``earlier`` rows of the same
    (scenario, trial seed) keys; an earlier controller in a pair must cover every key here."""
    here = {(r["scenario_id"], r["seed"]) for r in rows}
    used = {n for pr in pairs for n in pr}
    for name in sorted(used & {r["controller"] for r in earlier}):
        theirs = {(r["scenario_id"], r["seed"]) for r in earlier if r["controller"] == name}
        if not here <= theirs:
            raise SystemExit(f"error: --against-rows: {name}'s rows miss {len(here - theirs)} of this run's "
                             "scenarios (or ran them with other trial seeds)")
    pool = rows + [r for r in earlier if (r["scenario_id"], r["seed"]) in here]
    return {f"{a}-{b}": {"success": _ci(paired_bootstrap(pool, "success", a, b)),
                         "speed_m_s_both_succeeded": _ci(paired_bootstrap(both_succeeded(pool, a, b),
                                                                          "speed_m_s", a, b))}
            for a, b in pairs}


def _cell(rows: list[dict], fixture: str, kappa: float) -> str:
    """Successes / trials of one fixture × κ cell."""
    sel = [r for r in rows if r["fixture"] == fixture and round(r["clearance"], 4) == kappa]
    return f"{sum(r['success'] for r in sel):.0f}/{len(sel)}"


def over_passable(rows: list[dict], design: list[dict], time_limit_s: float) -> dict:
    """Per controller, success over the rows whose (scenario, trial seed) is one of ``design``'s
    in a cell the shipped ceiling table passes (`snakeop.analysis.report.passable_flags`,
    judged under ``time_limit_s``, the preset's: the cells of ``ceiling_summary``):
    {name: {"n", "successes", "success_pct"}}."""
    flags = passable_flags([{**s, "config": {"loop": {"time_limit_s": time_limit_s}}} for s in design],
                           load_ceiling())
    passable = {key for key, ok in flags.items() if ok}
    out: dict = {}
    for name in sorted({r["controller"] for r in rows}):
        mine = [r for r in rows if r["controller"] == name and (r["scenario_id"], r["seed"]) in passable]
        k = sum(bool(r["success"]) for r in mine)
        out[name] = {"n": len(mine), "successes": k, "success_pct": 100.0 * k / len(mine) if mine else None}
    return out


def _ci(c) -> dict:
    return {"point": c.point, "lo": c.lo, "hi": c.hi, "n_pairs": c.n_pairs}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None)
    ap.add_argument("--candidate", action="append", default=[], help="NAME=FACTORY:CHECKPOINT (repeat)")
    ap.add_argument("--pair", action="append", default=[], help="A:B, two candidate names (repeat)")
    ap.add_argument("--clearances", default="1.4,1.6,1.8")
    ap.add_argument("--fixtures", default="straight,rubble,tray")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--against-rows", action="append", default=[],
                    help="an earlier output of this script (repeat): its candidates' rows join the pairs "
                         "(they must cover the same scenarios with the same trial seeds)")
    args = ap.parse_args(argv)
    if not args.candidate:
        raise SystemExit("error: give at least one --candidate NAME=FACTORY:CHECKPOINT")
    cands = [checkpoint_candidate(c) for c in args.candidate]  # a bad one: UserError, one line
    names = [c[0] for c in cands]
    if len(set(names)) != len(names):
        raise SystemExit(f"error: candidate names must differ, got {names}")
    earlier = _earlier_rows(args.against_rows, names)
    pair_names = names + sorted({r["controller"] for r in earlier})
    pairs = []
    for p in args.pair:
        a, sep, b = p.partition(":")
        if not sep or a not in pair_names or b not in pair_names or a == b:
            raise SystemExit(f"error: --pair {p!r} must read A:B with two different candidate names of {pair_names}")
        pairs.append((a, b))
    kappas = listed(args.clearances, "--clearances", float)
    fixtures = listed(args.fixtures, "--fixtures")
    if args.workers < 1:
        raise SystemExit(f"error: --workers must be >= 1, got {args.workers}")
    if args.out:
        writable_file(args.out, "--out", create=False)
    cfg = preset("paper", controllers=tuple(dict.fromkeys(f for _, f, _ in cands)))
    design = sample_design(cfg.space, cfg.n_scenarios, cfg.seed)
    known = sorted({s["fixture"] for s in design})
    if any(f not in known for f in fixtures):
        raise SystemExit(f"error: --fixtures {args.fixtures!r}: the paper preset's fixtures are {', '.join(known)}")
    scenarios = [s for s in design if s["fixture"] in fixtures and round(s["clearance"], 4) in kappas]
    if not scenarios:
        raise SystemExit(f"error: no paper-preset scenario at κ {kappas} in {fixtures}")
    tasks = [trial_task(f"{name}/{sc['scenario_id']}", "checkpoint_cells", factory, sc, loop=cfg.loop_for(sc),
                        controller_kwargs={"checkpoint": ckpt}, code_version=code_version(), design_seed=cfg.seed)
             for name, factory, ckpt in cands for sc in scenarios]
    rows = []
    try:
        for r in run_trials(tasks, workers=args.workers):
            mt = r["metrics"]
            rows.append({"controller": r["trial_key"].split("/")[0], "scenario_id": r["scenario_id"],
                         "seed": r["seed"], "fixture": r["scenario"]["fixture"],
                         "clearance": r["scenario"]["clearance"], "success": float(bool(mt["success"])),
                         "speed_m_s": mt.get("speed_m_s"), "completion_time_s": mt.get("completion_time_s"),
                         "progress_frac": mt.get("progress_frac"),
                         "supervisor_fraction": mt.get("supervisor_fraction")})
    except RuntimeError as exc:
        raise SystemExit(f"error: {exc}") from None
    rows.sort(key=lambda r: (r["controller"], r["scenario_id"]))
    summary: dict = {}
    for name in names:
        mine = [r for r in rows if r["controller"] == name]
        ok = [r for r in mine if r["success"]]
        summary[name] = {"success": f"{len(ok)}/{len(mine)}",
                         "by_cell": {f"{f}@{k:g}": _cell(mine, f, k) for f in fixtures for k in kappas},
                         "mean_speed_when_successful_m_s": (sum(r["speed_m_s"] for r in ok) / len(ok)) if ok else None,
                         "mean_supervisor_fraction": sum(r["supervisor_fraction"] or 0.0 for r in mine) / len(mine)}
    paired = pair_rows(rows, earlier, pairs)
    passable = over_passable(rows + earlier, scenarios, cfg.time_limit_s)  # this run's scenarios only
    doc = {"candidates": {n: {"factory": f, "checkpoint": c} for n, f, c in cands},
           "against_rows": list(args.against_rows), "clearances": kappas,
           "fixtures": fixtures, "summary": summary, "paired": paired, "over_passable_cells": passable, "rows": rows,
           "command": "python scripts/checkpoint_cells.py " + " ".join(sys.argv[1:] if argv is None else argv),
           "code_version": code_version(), "package_versions": package_versions()}
    if args.out:
        write_json_atomic(args.out, doc)
    print(json.dumps({"summary": summary, "paired": paired, "over_passable_cells": passable}, indent=1))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except UserError as exc:  # a bad argument: one line, before any trial
        sys.exit(f"error: {exc}")
