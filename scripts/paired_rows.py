"""One controller's campaign rows and its paired differences against others, as one JSON file.

    PYTHONPATH=src python scripts/paired_rows.py --store STORE --controller gano_regimes \
        --against gano_boundary2,recurrent_boundary2,fixed --out docs/analysis/regimes_paper.json \
        [--against-rows docs/analysis/scale_paper_gano.json ...]

For a controller evaluated into a copy of a shipped store (so that the shipped store keeps
its bytes): its rows (the fields below), its success per clearance level, and, against each
other controller on the same scenarios and seeds, the paired bootstrap 95 % CI of the success
difference and of the speed difference where both succeed (`snakeop.analysis.stats`).
``--against-rows`` pairs with controllers whose rows live in such files instead of the store
(their ``controller`` and ``rows``; the same campaign's scenarios and seeds).

Where both record the supervisor's share of ticks, the file also holds its paired
difference over all pairs, within each outcome stratum (both succeeded, both failed, only
one) and over the passable and impassable cells of a ceiling table (``--ceiling``: the
shipped open-loop one by default; `snakeop.analysis.report.supervisor_share_strata`): a jam spends the rest of its time
limit against the wall, so the mean over all pairs also counts where each one failed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from snakeop.analysis.ceiling import load_ceiling
from snakeop.analysis.report import both_succeeded, passable_flags, supervisor_share_strata
from snakeop.analysis.stats import group_rows, paired_bootstrap
from snakeop.analysis.store import ResultsStore, StoreError
from snakeop.core.provenance import code_version

FIELDS = ("scenario_id", "fixture", "clearance", "friction", "bend_radius_m", "seed", "success", "completion_time_s",
          "progress_frac", "speed_m_s", "supervisor_fraction", "phase_corr_mean_abs", "amp_corr_mean_abs",
          "failure_mode", "code_version")


def _ci(c) -> dict:
    return {"point": c.point, "lo": c.lo, "hi": c.hi, "n_pairs": c.n_pairs}


def summarise(rows: list[dict], controller: str, against: list[str], passable: dict | None = None) -> dict:
    mine = [r for r in rows if r["controller"] == controller]
    if not mine:
        raise SystemExit(f"error: no rows of controller {controller!r} in the store")
    by_k = {f"{float(k):g}": f"{sum(int(bool(r['success'])) for r in grp)}/{len(grp)}"
            for k, grp in group_rows(mine, "clearance").items()}
    out: dict = {"controller": controller, "n_rows": len(mine), "success_by_clearance": by_k,
                 "rows": [{k: r.get(k) for k in FIELDS} for r in mine], "paired_success_vs": {},
                 "paired_speed_m_s_both_succeeded_vs": {}}
    for other in against:
        if not any(r["controller"] == other for r in rows):
            raise SystemExit(f"error: no rows of controller {other!r} in the store")
        out["paired_success_vs"][other] = _ci(paired_bootstrap(rows, "success", controller, other))
        both = both_succeeded(rows, controller, other)
        out["paired_speed_m_s_both_succeeded_vs"][other] = _ci(paired_bootstrap(both, "speed_m_s", controller, other))
    out["supervisor_share_by_outcome_vs"] = supervisor_share_strata(rows, controller, against, passable=passable)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--store", required=True)
    ap.add_argument("--campaign", default="paper_tuned")
    ap.add_argument("--controller", required=True)
    ap.add_argument("--against", required=True, help="comma-separated controllers")
    ap.add_argument("--against-rows", nargs="*", default=[],
                    help="files written by this script: their controller's rows join the pairing")
    ap.add_argument("--note", default="", help="what the rows are (stored in the file)")
    ap.add_argument("--ceiling", default=None,
                    help="ceiling table deciding the passable cells (default: the shipped open-loop table)")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    out = Path(a.out)
    if not out.parent.is_dir():
        print(f"error: --out {out}: its folder does not exist", file=sys.stderr)
        return 2
    try:
        rows = ResultsStore(a.store, readonly=True).rows(campaign=a.campaign)
    except (StoreError, OSError) as exc:
        print(f"error: --store {a.store}: {exc}", file=sys.stderr)
        return 2
    against = [x for x in a.against.split(",") if x]
    # each scenario's cell judged from the store's rows (they carry their time limit)
    if a.ceiling is not None and not Path(a.ceiling).is_file():
        print(f"error: --ceiling {a.ceiling}: no such file", file=sys.stderr)
        return 2
    passable = passable_flags(rows, load_ceiling(a.ceiling)) or None
    for f in a.against_rows:
        try:
            doc = json.loads(Path(f).read_text())
            other, extra = doc["controller"], doc["rows"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            print(f"error: --against-rows {f}: not a file of this script ({exc})", file=sys.stderr)
            return 2
        if doc.get("campaign") != a.campaign:
            print(f"error: --against-rows {f}: campaign {doc.get('campaign')!r}, not {a.campaign!r}", file=sys.stderr)
            return 2
        rows = [r for r in rows if r["controller"] != other] + [{**r, "controller": other} for r in extra]
        against.append(other)
    res = {"note": a.note, "campaign": a.campaign, **summarise(rows, a.controller, against, passable),
           "command": "python scripts/paired_rows.py " + " ".join(sys.argv[1:]), "code_version": code_version()}
    clean = json.loads(json.dumps(res, default=float), parse_constant=lambda c: None)  # NaN → null
    out.write_text(json.dumps(clean, indent=1) + "\n")
    print(json.dumps({k: clean[k] for k in ("success_by_clearance", "paired_success_vs")}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
