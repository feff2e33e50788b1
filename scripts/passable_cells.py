"""Success over the passable cells of each ceiling table, from campaign rows files.

    PYTHONPATH=src python scripts/passable_cells.py \
        --rows docs/analysis/ocp_turns_kappa_paper.json docs/analysis/fixed_supervisor_paper.json ... \
        --ceiling src/snakeop/assets/ceiling.csv src/snakeop/assets/ceiling_supervised.csv \
        --reference steering_privileged --out docs/analysis/passable_supervised.json

Which cells count as passable is the ceiling table's verdict (`snakeop ceiling`): the shipped
table verifies each cell's best gait open loop, its ``--supervised`` twin under the safety
supervisor that every controller's pipeline runs. This script puts the same traversals over
each table's passable cells side by side:

* per table: its passable scenarios, and per controller its success over them with a
  bootstrap 95 % CI (`snakeop.analysis.report.ceiling_summary`) and, with ``--reference``,
  that success as a share of the reference's on the same scenarios;
* per table and controller, its successes in the cells the table calls impassable (a
  table is a lower bound where some controller passes such a cell);
* the cells whose verdict differs between the first table and each other one, the
  scenarios in them, and each controller's successes there;
* with ``--focus``, its supervisor share minus each other controller's over each table's
  passable and impassable cells and by outcome (`snakeop.analysis.report.supervisor_share_strata`).

``--rows`` files are those of ``scripts/paired_rows.py`` (a ``controller``, its ``rows``,
the ``campaign``): rows of one preset's design (``--preset``), whose scenarios carry the
preset's time limit, which decides whether a table judged the cell under the same limit.
Bad arguments get one line before any work.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from snakeop.analysis.ceiling import load_ceiling
from snakeop.analysis.report import ceiling_summary, judged_rows, passable_flags, supervisor_share_strata
from snakeop.core.errors import SpecError
from snakeop.core.provenance import code_version
from snakeop.experiments.campaign import PRESETS, preset
from snakeop.experiments.scenarios import sample_design


def _load_rows(files: list[str], preset_name: str) -> list[dict[str, Any]]:
    """Every file's rows under its controller's name, each with the preset's loop of its scenario."""
    cfg = preset(preset_name)
    design = {(s["scenario_id"], int(s["seed"])): s for s in sample_design(cfg.space, cfg.n_scenarios, cfg.seed)}
    rows, seen = [], set()
    for f in files:
        try:
            doc = json.loads(Path(f).read_text())
            ctrl, extra = str(doc["controller"]), list(doc["rows"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise SpecError(f"--rows {f}: not a rows file of scripts/paired_rows.py ({exc})") from None
        if ctrl in seen:
            raise SpecError(f"--rows {f}: controller {ctrl} is in another file too")
        seen.add(ctrl)
        for r in extra:
            sc = design.get((r.get("scenario_id"), int(r.get("seed", -1))))
            if sc is None:
                raise SpecError(f"--rows {f}: scenario {r.get('scenario_id')} (seed {r.get('seed')}) is not in the "
                                f"{preset_name} preset's design")
            rows.append({**r, "controller": ctrl, "config": {"loop": cfg.loop_for(sc)}})
    return rows


def compare(rows: list[dict], tables: dict[str, Any], *, reference: str | None, n_boot: int, seed: int,
            focus: str | None = None) -> dict:
    ctrls = sorted({r["controller"] for r in rows})
    out: dict[str, Any] = {"controllers": ctrls, "tables": {}, "changed_cells": {}}
    cells0: dict[str, list[dict]] = {}  # the first table's judged rows, by cell
    for name, table in tables.items():
        judged = judged_rows(rows, table)
        if not cells0:
            for r, c in judged:
                cells0.setdefault(c.cell_id, []).append(r)
        summ = ceiling_summary(rows, table, n_boot=n_boot, seed=seed)
        wins = {c: sum(int(bool(r["success"])) for r, cell in judged if cell.passable and r["controller"] == c)
                for c in ctrls}
        per = {c: {"n": d["n"], "n_success": wins[c], "success_pct": d["success_pct"],
                   "success_pct_lo": d["success_pct_lo"], "success_pct_hi": d["success_pct_hi"]}
               for c, d in summ["controllers"].items()}
        if reference is not None and reference in per and per[reference]["n_success"]:
            for c, d in per.items():
                d["share_of_reference"] = d["n_success"] / per[reference]["n_success"]
        for c in ctrls:
            per.setdefault(c, {"n": 0, "n_success": 0})["n_success_impassable"] = sum(
                int(bool(r["success"])) for r, cell in judged if r["controller"] == c and not cell.passable)
        scen = {(r["scenario_id"], r["seed"]) for r, c in judged if c.passable}
        out["tables"][name] = {"supervised": table.supervised, "n_cells": len(table),
                               "n_passable_cells": sum(r.passable for r in table.rows.values()),
                               "n_passable_scenarios": len(scen), "controllers": per}
        if focus is not None:
            out["tables"][name]["supervisor_share_vs"] = supervisor_share_strata(
                rows, focus, [c for c in ctrls if c != focus], passable=passable_flags(rows, table) or None,
                n_boot=n_boot, seed=seed)
    names = list(tables)
    first = tables[names[0]]
    for name in names[1:]:
        other = tables[name]
        changed = []
        for cid, crow in sorted(first.rows.items()):
            orow = other.rows.get(cid)
            if orow is None or orow.passable == crow.passable or cid not in cells0:
                continue
            sub = cells0[cid]
            scen = sorted({(r["scenario_id"], r["seed"]) for r in sub})
            changed.append({"cell_id": cid, names[0]: crow.passable, name: orow.passable, "n_scenarios": len(scen),
                            "successes": {c: sum(int(bool(r["success"])) for r in sub if r["controller"] == c)
                                          for c in ctrls}})
        out["changed_cells"][name] = changed
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rows", nargs="+", required=True, help="rows files (scripts/paired_rows.py)")
    ap.add_argument("--ceiling", nargs="+", required=True, help="ceiling tables (CSV); the first is the baseline")
    ap.add_argument("--preset", default="paper", help=f"the rows' campaign preset ({', '.join(PRESETS)})")
    ap.add_argument("--reference", default=None, help="controller whose success the others are a share of")
    ap.add_argument("--focus", default=None, help="controller whose supervisor share is compared with the others'")
    ap.add_argument("--n-boot", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    try:
        if a.preset not in PRESETS:
            raise SpecError(f"--preset {a.preset!r}: known presets are {', '.join(PRESETS)}")
        if not Path(a.out).parent.is_dir():
            raise SpecError(f"--out {a.out}: its folder does not exist")
        if a.n_boot < 100:
            raise SpecError(f"--n-boot must be >= 100, got {a.n_boot}")
        tables = {}
        for p in a.ceiling:
            if not Path(p).is_file():
                raise SpecError(f"--ceiling {p}: no such file")
            tables[Path(p).stem] = load_ceiling(p)
        if len(tables) != len(a.ceiling):
            raise SpecError("--ceiling: give tables of different file names")
        rows = _load_rows(a.rows, a.preset)
        for flag, name in (("--reference", a.reference), ("--focus", a.focus)):
            if name is not None and name not in {r["controller"] for r in rows}:
                raise SpecError(f"{flag} {name}: no rows file holds that controller")
    except SpecError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    res = compare(rows, tables, reference=a.reference, n_boot=a.n_boot, seed=a.seed, focus=a.focus)
    res.update(command="python scripts/passable_cells.py " + " ".join(sys.argv[1:] if argv is None else argv),
               code_version=code_version())
    Path(a.out).write_text(json.dumps(res, indent=1) + "\n")
    for name, t in res["tables"].items():
        print(f"{name}: {t['n_passable_scenarios']} passable scenarios")
        for c, d in t["controllers"].items():
            share = f", {100 * d['share_of_reference']:.1f} % of the reference's" if "share_of_reference" in d else ""
            if not d["n"]:
                continue
            print(f"  {c}: {d['n_success']}/{d['n']} ({d['success_pct']:.1f} % [{d['success_pct_lo']:.1f}, "
                  f"{d['success_pct_hi']:.1f}]){share}; {d['n_success_impassable']} in impassable cells")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
