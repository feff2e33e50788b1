"""Table 1, the figures and ``report.md`` from a results store.

``write_report(store_path, out_dir)`` writes::

    out_dir/table1.md, table1.csv     Table 1 with bootstrap 95% CIs (and the paper's numbers)
    out_dir/figures/<name>.png        the figures of `snakeop.analysis.figures`
    out_dir/report.md                 the table, paired CIs, breakdowns, "where GANO loses",
                                      and the figures with their notes

Table 1 columns, per controller (definitions in `snakeop.analysis.metrics`):

* success (%): mean of ``success`` over all its traversals;
* speed (cm/s): mean ``speed_m_s`` over all traversals (a failure's speed is its
  distance ÷ elapsed time);
* cost: mean normalised transport cost over *successful* traversals (full distance,
  so runs are comparable; a run that went nowhere has no finite cost);
* slip events/m: mean ``slip_events_per_m`` (losses of traction) over successful traversals;
* latency (ms): mean of each run's mean control-step time.

CIs are per-controller bootstrap percentile intervals of the mean; every cell carries
the n it used. Comparisons between controllers use the paired bootstrap of
`snakeop.analysis.stats` (pairs: same scenario id and seed): success in percentage
points, speed in cm/s and progress (centreline distance) in cm as absolute
differences, with the relative speed change added only where the baseline's mean
speed is positive; cost and slip over the pairs where both succeeded. The paired
table's tests (sign-flip test of a zero mean difference) are one family, Holm-adjusted.
The input store is opened read-only and never written.

The supervisor's share of ticks is compared the same way, over all pairs and within each
outcome stratum (both succeeded, both failed, only one; `supervisor_share_strata`), and
over passable and impassable cells: a jammed run spends the rest of its time limit
against the wall, so the mean over all pairs also counts where each controller failed.

``dataset_acceptance(path)`` (and ``write_report(..., dataset=path)``) reports the
teacher's MuJoCo acceptance per label (distinct teacher solves) and per window
separately: one solve labels several windows when the student follows it.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from snakeop.analysis.ceiling import CeilingTable, load_ceiling
from snakeop.analysis.figures import (
    CONTROLLER_LABELS,
    PAPER_CONTROLLERS,
    FigureResult,
    canonical_controller,
    is_reference,
    make_all_figures,
    order_controllers,
)
from snakeop.analysis.stats import (
    BREAKDOWN_KEYS,
    PairedCI,
    as_float,
    bootstrap_mean_ci,
    fit_slope,
    group_rows,
    holm,
    outcome_pairs,
    pair_values,
    paired_bootstrap,
    paired_change,
    paired_sign_flip_p,
)
from snakeop.analysis.store import ResultsStore
from snakeop.operator.dataset import DatasetReader
from snakeop.operator.dataset.schema import ACCEPT_KEY

__all__ = ["PAPER_TABLE1", "PAPER_CLAIMS", "TABLE1_METRICS", "ReportResult", "table1", "write_table1", "write_report",
           "paired_table", "both_succeeded", "label_acceptance", "dataset_acceptance", "LABEL_KEY_FIELDS"]

# The paper's Table 1: success %, speed cm/s, cost, slip events/m, latency ms.
PAPER_TABLE1: dict[str, dict[str, float]] = {
    "fixed": dict(success_pct=71.4, speed_cm_s=3.18, cost=0.51, slip_per_m=0.42, latency_ms=1.8),
    "impedance": dict(success_pct=82.6, speed_cm_s=3.74, cost=0.39, slip_per_m=0.29, latency_ms=3.4),
    "recurrent": dict(success_pct=86.1, speed_cm_s=4.05, cost=0.36, slip_per_m=0.25, latency_ms=13.9),
    "gano": dict(success_pct=94.8, speed_cm_s=4.62, cost=0.31, slip_per_m=0.18, latency_ms=7.6),
    "gano_no_pressure": dict(success_pct=88.2, speed_cm_s=4.11, cost=0.37, slip_per_m=0.27, latency_ms=6.9),
}
# Further numbers the paper states (for the text's side-by-side comparisons).
PAPER_CLAIMS: dict[str, Any] = {
    "success_at_k110_pct": {"fixed": 58.3, "impedance": 76.7, "recurrent": 81.7, "gano": 91.7},
    "current_limit_runs_pct": {"fixed": 18.6, "impedance": 11.9, "recurrent": 9.8, "gano": 5.1},
    "gano_vs_recurrent_success_pp": (8.7, 5.1, 12.6),
    "gano_cost_change_pct": {"fixed": -18.9, "impedance": -10.4},
    "gano_slip_change_pct": -39.7,
    "elbow_median_completion_s": {"fixed": 46.2, "recurrent": 38.5, "gano": 33.8},
    "elbow_completion_iqr_s": {"fixed": 11.4, "gano": 5.9},
    "gano_gait_quality": {"wave_coherence": 0.91, "contact_balance": 0.88, "phase_smoothness": 0.84,
                          "disturbance_recovery": 0.86},
    "cost_by_fixture": {("gano", "straight"): 0.29, ("gano", "elbow"): 0.33, ("gano", "rubble"): 0.35,
                        ("gano", "tray"): 0.28, ("recurrent", "rubble"): 0.47},
    "gano_endpoint_error_cm": {"straight": 6.4, "elbow": 9.1, "rubble": 11.8, "tray": 7.2},
    "pressure_concentration": {("gano", "head"): 0.31, ("gano", "middle"): 0.27, ("gano", "tail"): 0.25,
                               ("fixed", "head"): 0.48, ("fixed", "middle"): 0.19, ("fixed", "tail"): 0.16},
    "jam_share_of_failures_pct": {"gano": 8.3, "fixed": 24.1, "impedance": 15.4},
    "yaw_recovery_distance_m": {"gano": 0.42, "recurrent": 0.63},
    "slip_imbalance_slope": {"gano": 0.41, "impedance": 0.73},
}
# (column, source metric, scale, rows used)
TABLE1_METRICS = (
    ("success_pct", "success", 100.0, "all"),
    ("speed_cm_s", "speed_m_s", 100.0, "all"),
    ("cost", "cost", 1.0, "success"),
    ("slip_per_m", "slip_events_per_m", 1.0, "success"),
    ("latency_ms", "latency_mean_ms", 1.0, "all"),
)
_FIXTURE_ORDER = ("straight", "elbow", "rubble", "tray")
_HEAD = {"success_pct": "Success (%)", "speed_cm_s": "Speed (cm/s)", "cost": "Cost",
         "slip_per_m": "Slip events/m", "latency_ms": "Latency (ms)"}


@dataclass(frozen=True)
class ReportResult:
    """Paths written by `write_report` and the figures' outcomes."""

    report_md: Path
    table_md: Path
    table_csv: Path
    figures: tuple[FigureResult, ...]
    table: tuple[dict[str, Any], ...]


def _is_success(r: Mapping[str, Any]) -> bool:
    return as_float(r.get("success")) == 1.0


def table1(rows: Sequence[Mapping[str, Any]], *, n_boot: int = 2000, seed: int = 0,
           paper_reference: bool = True) -> list[dict[str, Any]]:
    """Table 1 rows, one per controller (paper order first).

    Returns:
        dicts with ``controller``, ``label``, ``n``, ``n_success``, for each column of
        `TABLE1_METRICS` its mean, ``<col>_lo`` / ``<col>_hi`` (95% CI) and ``<col>_n``
        (the finite values it averaged), plus
        ``current_limit_pct`` (runs with any current-limit trigger), ``latency_p99_ms``
        (mean of per-run p99), and ``paper_<col>`` where the paper has the controller.
    """
    out = []
    for c in order_controllers({str(r["controller"]) for r in rows}):
        rc = [r for r in rows if str(r["controller"]) == c]
        rs = [r for r in rc if _is_success(r)]
        d: dict[str, Any] = dict(controller=c, label=CONTROLLER_LABELS.get(canonical_controller(c), c),
                                 n=len(rc), n_success=len(rs))
        for col, metric, scale, which in TABLE1_METRICS:
            src = rc if which == "all" else rs
            m, lo, hi, n_used = bootstrap_mean_ci([as_float(r.get(metric)) * scale for r in src], n_boot=n_boot,
                                                  seed=seed)
            d[col], d[f"{col}_lo"], d[f"{col}_hi"], d[f"{col}_n"] = m, lo, hi, n_used
        cl = [as_float(r.get("current_limit_any")) for r in rc]
        cl = [x for x in cl if math.isfinite(x)]
        d["current_limit_pct"] = 100 * float(np.mean(cl)) if cl else math.nan
        p99 = [as_float(r.get("latency_p99_ms")) for r in rc]
        p99 = [x for x in p99 if math.isfinite(x)]
        d["latency_p99_ms"] = float(np.mean(p99)) if p99 else math.nan
        paper = PAPER_TABLE1.get(canonical_controller(c)) if paper_reference else None
        for col, *_ in TABLE1_METRICS:
            d[f"paper_{col}"] = paper[col] if paper else math.nan
        out.append(d)
    return out


def _fmt(v: float, nd: int) -> str:
    return "–" if not math.isfinite(v) else f"{v:.{nd}f}"


_NDIG = {"success_pct": 1, "speed_cm_s": 2, "cost": 2, "slip_per_m": 2, "latency_ms": 1}


def _table_md(tab: Sequence[Mapping[str, Any]], paper_reference: bool) -> str:
    head = ["Controller", "n"] + [_HEAD[c] for c, *_ in TABLE1_METRICS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for d in tab:
        cells = [d["label"], str(d["n"])]
        for col, *_ in TABLE1_METRICS:
            nd = _NDIG[col]
            s = f"{_fmt(d[col], nd)} [{_fmt(d[col + '_lo'], nd)}, {_fmt(d[col + '_hi'], nd)}] (n={d[col + '_n']})"
            if paper_reference and math.isfinite(d[f"paper_{col}"]):
                s += f" (paper {d[f'paper_{col}']:g})"
            cells.append(s)
        lines.append("| " + " | ".join(cells) + " |")
    if paper_reference:
        shown = {canonical_controller(d["controller"]) for d in tab}
        for k in PAPER_CONTROLLERS:
            if k not in shown:
                p = PAPER_TABLE1[k]
                lines.append("| " + " | ".join([f"{CONTROLLER_LABELS[k]} (paper only)", "–"]
                                               + [f"(paper {p[c]:g})" for c, *_ in TABLE1_METRICS]) + " |")
    lines.append("")
    lines.append("Mean [bootstrap 95% CI] (n = the traversals with a finite value that the cell averages). "
                 "Success and speed over all traversals (a failure's speed is distance ÷ elapsed); cost and "
                 "slip events/m over successful traversals; latency: mean control-step time. A slip event is "
                 "a loss of traction (a link sliding backward while it pushes on a wall, `docs/design.md`).")
    return "\n".join(lines) + "\n"


def write_table1(tab: Sequence[Mapping[str, Any]], out_dir: str | Path, *, paper_reference: bool = True) -> tuple[Path, Path]:
    """Write ``table1.md`` and ``table1.csv`` into ``out_dir``; returns their paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    md = out_dir / "table1.md"
    md.write_text("# Table 1 — aggregate performance\n\n" + _table_md(tab, paper_reference))
    cols = ["controller", "label", "n", "n_success"]
    for col, *_ in TABLE1_METRICS:
        cols += [col, f"{col}_lo", f"{col}_hi", f"{col}_n"]
    cols += ["current_limit_pct", "latency_p99_ms"]
    if paper_reference:
        cols += [f"paper_{c}" for c, *_ in TABLE1_METRICS]
    path = out_dir / "table1.csv"
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for d in tab:
            w.writerow(["" if isinstance(d[c], float) and math.isnan(d[c]) else
                        (repr(d[c]) if isinstance(d[c], float) else d[c]) for c in cols])
    return md, path


# ---------------------------------------------------------------------------------------
def _pp(ci) -> str:
    return f"{100 * ci.point:+.1f} pp [{100 * ci.lo:+.1f}, {100 * ci.hi:+.1f}]"


def _abs(ci, scale: float = 1.0, unit: str = "") -> str:
    u = f" {unit}" if unit else ""
    return f"{scale * ci.point:+.3g} [{scale * ci.lo:+.3g}, {scale * ci.hi:+.3g}]{u}"


def _rel(ci) -> str:
    if not ci.relative:  # the baseline's mean was not positive: the absolute difference
        return f"{ci.point:+.3g} [{ci.lo:+.3g}, {ci.hi:+.3g}] (abs.)"
    return f"{100 * ci.point:+.1f}% [{100 * ci.lo:+.1f}, {100 * ci.hi:+.1f}]"


def _sign_flip(rows, metric: str, a: str, b: str, seed: int) -> float:
    xa, xb, _ = pair_values(rows, metric, a, b)
    return paired_sign_flip_p(xa - xb, seed=seed) if xa.size else math.nan


# (column head, metric, rows: "all" or "both succeeded", kind)
_PAIRED_COLS = (
    ("Δ success (pp)", "success", "all", "pp"),
    ("Δ speed (cm/s)", "speed_m_s", "all", "speed"),
    ("Δ progress (cm)", "distance_m", "all", "cm"),
    ("Δ cost", "cost", "both", "change"),
    ("Δ slip events/m", "slip_events_per_m", "both", "change"),
)


def paired_table(rows, focus: str, others: Sequence[str], *, n_boot: int = 2000,
                 seed: int = 0) -> list[dict[str, Any]]:
    """The paired comparisons of ``focus`` against each of ``others``, Holm-adjusted.

    Returns:
        One dict per (baseline, metric) with ``vs``, ``metric``, ``ci`` (`PairedCI`;
        success, speed and progress as absolute differences), ``rel`` (the relative speed
        change where the baseline's mean speed is positive, else None), ``n`` (the pairs
        used), ``p`` (two-sided sign-flip p-value) and ``p_holm`` (Holm-adjusted over
        every test of the table: one family).
    """
    out: list[dict[str, Any]] = []
    for b in others:
        both = both_succeeded(rows, focus, b)
        for _, metric, which, kind in _PAIRED_COLS:
            src = rows if which == "all" else both
            ci = (paired_change(src, metric, focus, b, n_boot=n_boot, seed=seed) if kind == "change"
                  else paired_bootstrap(src, metric, focus, b, n_boot=n_boot, seed=seed))
            rel = None
            if kind == "speed" and ci.n_pairs:
                try:
                    rel = paired_bootstrap(src, metric, focus, b, n_boot=n_boot, seed=seed, relative=True)
                except ValueError:
                    rel = None  # a baseline that backs up or stands still has no relative change
            p = _sign_flip(src, metric, focus, b, seed) if ci.n_pairs else math.nan
            out.append(dict(vs=b, metric=metric, kind=kind, ci=ci, rel=rel, n=ci.n_pairs, p=p))
    for d, ph in zip(out, holm([d["p"] for d in out])):
        d["p_holm"] = ph
    return out


def _cell(d: Mapping[str, Any]) -> str:
    ci: PairedCI = d["ci"]
    if not d["n"]:
        return "– (n=0)"
    kind = d["kind"]
    val = (_pp(ci) if kind == "pp" else _abs(ci, 100.0) if kind in ("speed", "cm") else _rel(ci))
    if d["rel"] is not None:
        r = d["rel"]
        val += f"; rel. {100 * r.point:+.1f}% [{100 * r.lo:+.1f}, {100 * r.hi:+.1f}]"
    star = " *" if math.isfinite(d["p_holm"]) and d["p_holm"] < 0.05 else ""
    return f"{val} (n={d['n']}, p_Holm={d['p_holm']:.2g}){star}"


def _comparisons(rows, focus: str, others: Sequence[str], n_boot: int, seed: int) -> list[str]:
    tab = paired_table(rows, focus, others, n_boot=n_boot, seed=seed)
    m = sum(math.isfinite(d["p"]) for d in tab)
    lines = [f"## Paired comparisons: {CONTROLLER_LABELS.get(canonical_controller(focus), focus)} vs baselines", "",
             "Paired bootstrap 95% CIs over traversals with the same scenario and seed, focus minus baseline. "
             "Success in percentage points; speed (cm/s) and progress (centreline distance, cm) as absolute "
             "differences over all pairs, with the relative speed change (rel.) added only where the "
             "baseline's mean speed is positive; cost and slip events/m over the pairs where both succeeded, "
             "as relative change of the mean where the baseline's mean is positive, else an absolute "
             "difference marked abs. Each cell gives the n of pairs it used and its p-value (two-sided "
             f"sign-flip test of a zero mean difference), Holm-adjusted over all {m} tests of this table "
             "(one family, family-wise error 5%); * marks p_Holm < 0.05.", "",
             "| vs | " + " | ".join(h for h, *_ in _PAIRED_COLS) + " |", "|---|" + "---|" * len(_PAIRED_COLS)]
    k = len(_PAIRED_COLS)
    for i, b in enumerate(others):
        cells = [_cell(d) for d in tab[i * k:(i + 1) * k]]
        lab = CONTROLLER_LABELS.get(canonical_controller(b), b)
        ref = " (reference)" if is_reference(b) and "reference" not in lab.lower() else ""
        lines.append(f"| {lab}{ref} | " + " | ".join(cells) + " |")
    lines.append("")
    return lines


def both_succeeded(rows, a: str, b: str) -> list[Mapping[str, Any]]:
    """The rows of a and b on the scenarios (and seeds) where both succeeded."""
    ok: dict[tuple, set[str]] = {}
    for r in rows:
        if r["controller"] in (a, b) and _is_success(r):
            ok.setdefault((r.get("scenario_id"), r.get("seed")), set()).add(r["controller"])
    keep = {k for k, v in ok.items() if v == {a, b}}
    return [r for r in rows if (r.get("scenario_id"), r.get("seed")) in keep and _is_success(r)]


def _breakdowns(rows, ctrls: Sequence[str]) -> list[str]:
    lines = ["## Success (%) by scenario factor", ""]
    any_factor = False
    for key in BREAKDOWN_KEYS:
        groups = group_rows(rows, key)
        if len(groups) < 1:
            continue
        if key == "fixture":
            order = {f: i for i, f in enumerate(_FIXTURE_ORDER)}
            groups = dict(sorted(groups.items(), key=lambda kv: (order.get(kv[0], len(order)), str(kv[0]))))
        any_factor = True
        lines += [f"**{key}**", "", "| controller | " + " | ".join(f"{g}" for g in groups) + " |",
                  "|---|" + "---|" * len(groups)]
        for c in ctrls:
            cells = []
            for grp in groups.values():
                x = [as_float(r.get("success")) for r in grp if r["controller"] == c]
                x = [v for v in x if math.isfinite(v)]
                cells.append(f"{100 * np.mean(x):.1f} (n={len(x)})" if x else "–")
            lines.append(f"| {CONTROLLER_LABELS.get(canonical_controller(c), c)} | " + " | ".join(cells) + " |")
        lines.append("")
    if not any_factor:
        lines += ["No scenario factors recorded.", ""]
    return lines


def _where_focus_loses(rows, focus: str, others: Sequence[str], n_boot: int, seed: int) -> list[str]:
    name = CONTROLLER_LABELS.get(canonical_controller(focus), focus)
    others = [b for b in others if not is_reference(b)]
    lines = [f"## Where {name} loses", "",
             f"Scenario cells (one factor level at a time) where {name}'s paired mean success or speed is below "
             "a competing controller's: only cells whose paired difference (focus minus baseline; success in "
             "pp, speed in cm/s, absolute) is negative; privileged references excluded. * marks a paired 95% "
             "CI that excludes zero (not adjusted for the many cells: exploratory).", ""]
    found = []
    for key in BREAKDOWN_KEYS:
        for level, grp in group_rows(rows, key).items():
            for b in others:
                for metric in ("success", "speed_m_s"):
                    ci = paired_bootstrap(grp, metric, focus, b, n_boot=n_boot, seed=seed)
                    if ci.n_pairs and math.isfinite(ci.point) and ci.point < 0:
                        found.append((key, level, b, metric, ci))
    if not found:
        lines += [f"No cell where {name}'s paired mean success or speed is below a baseline's.", ""]
        return lines
    found.sort(key=lambda x: (not x[4].excludes_zero, x[4].point))
    lines += ["| factor | level | vs | metric | Δ (paired 95% CI) | pairs |", "|---|---|---|---|---|---|"]
    for key, level, b, metric, ci in found[:25]:
        val = _pp(ci) if metric == "success" else _abs(ci, 100.0, "cm/s")
        star = " *" if ci.excludes_zero else ""
        lines.append(f"| {key} | {level} | {CONTROLLER_LABELS.get(canonical_controller(b), b)} | {metric} | "
                     f"{val}{star} | {ci.n_pairs} |")
    if len(found) > 25:
        lines.append(f"\n({len(found) - 25} more cells not shown.)")
    lines.append("")
    return lines


def _ctrl_rows(rows, key: str) -> dict[str, list[Mapping[str, Any]]]:
    """Rows of the store controller whose canonical name is ``key`` (first match)."""
    names = order_controllers({str(r["controller"]) for r in rows})
    hit = [c for c in names if canonical_controller(c) == key]
    return {hit[0]: [r for r in rows if str(r["controller"]) == hit[0]]} if hit else {}


def _finite(vals) -> list[float]:
    return [x for x in (as_float(v) for v in vals) if math.isfinite(x)]


def _ours(rows, key: str, fn) -> float:
    got = _ctrl_rows(rows, key)
    return fn(next(iter(got.values()))) if got else math.nan


def _mean_of(metric: str, *, where=None, scale: float = 1.0, success_only: bool = False):
    def fn(rc):
        x = _finite(scale * as_float(r.get(metric)) for r in rc
                    if (where is None or where(r)) and (not success_only or _is_success(r)))
        return float(np.mean(x)) if x else math.nan
    return fn


def _paper_quantities(rows) -> list[tuple[str, str, float, float]]:
    """(quantity, controller key, ours, paper) for the paper's in-text numbers."""
    q: list[tuple[str, str, float, float]] = []
    for k, v in PAPER_CLAIMS["current_limit_runs_pct"].items():
        q.append(("runs with a current-limit trigger (%)", k, _ours(rows, k, _mean_of("current_limit_any", scale=100)), v))
    for k, v in PAPER_CLAIMS["success_at_k110_pct"].items():
        q.append(("success at κ = 1.10 (%)", k, _ours(rows, k, _mean_of(
            "success", scale=100, where=lambda r: abs(as_float(r.get("clearance")) - 1.10) < 1e-6)), v))
    elbow = lambda r: r.get("fixture") == "elbow"  # noqa: E731

    def median_ct(rc):
        x = _finite(r.get("completion_time_s") for r in rc if elbow(r) and _is_success(r))
        return float(np.median(x)) if x else math.nan

    def iqr_ct(rc):
        x = _finite(r.get("completion_time_s") for r in rc if elbow(r) and _is_success(r))
        return float(np.subtract(*np.percentile(x, [75, 25]))) if len(x) > 1 else math.nan

    for k, v in PAPER_CLAIMS["elbow_median_completion_s"].items():
        q.append(("elbow median completion time (s)", k, _ours(rows, k, median_ct), v))
    for k, v in PAPER_CLAIMS["elbow_completion_iqr_s"].items():
        q.append(("elbow completion-time IQR (s)", k, _ours(rows, k, iqr_ct), v))
    for metric, v in PAPER_CLAIMS["gano_gait_quality"].items():
        q.append((f"{metric.replace('_', ' ')}", "gano", _ours(rows, "gano", _mean_of(metric)), v))
    for (k, fx), v in PAPER_CLAIMS["cost_by_fixture"].items():
        q.append((f"cost, {fx}", k, _ours(rows, k, _mean_of("cost", success_only=True,
                                                          where=lambda r, fx=fx: r.get("fixture") == fx)), v))
    for fx, v in PAPER_CLAIMS["gano_endpoint_error_cm"].items():
        q.append((f"endpoint error, {fx} (cm)", "gano", _ours(rows, "gano", _mean_of(
            "endpoint_error_m", scale=100, where=lambda r, fx=fx: r.get("fixture") == fx)), v))
    for (k, region), v in PAPER_CLAIMS["pressure_concentration"].items():
        q.append((f"pressure concentration, {region}", k, _ours(rows, k, _mean_of(f"pressure_conc_{region}")), v))

    def jam_share(rc):
        fails = [r for r in rc if as_float(r.get("success")) == 0.0]
        return 100 * sum(r.get("failure_mode") == "jam" for r in fails) / len(fails) if fails else math.nan

    for k, v in PAPER_CLAIMS["jam_share_of_failures_pct"].items():
        q.append(("jam share of failures (%)", k, _ours(rows, k, jam_share), v))
    for k, v in PAPER_CLAIMS["yaw_recovery_distance_m"].items():
        q.append(("recovery distance after a yaw impulse (m)", k, _ours(rows, k, _mean_of(
            "recovery_distance_m", where=lambda r: "yaw" in str(r.get("disturbance_kind") or r.get("disturbance")))), v))

    def slope(rc):
        return fit_slope([as_float(r.get("pressure_imbalance")) for r in rc], [as_float(r.get("slip_events_per_m")) for r in rc])[0]

    for k, v in PAPER_CLAIMS["slip_imbalance_slope"].items():
        q.append(("slip density vs imbalance slope (events/m per unit)", k, _ours(rows, k, slope), v))
    return q


def _paper_lines(rows) -> list[str]:
    lines = ["## Beside the paper's other numbers", "",
             "Quantities the paper states in its text, with ours where the store has the data "
             "(– where it has not).", "",
             "| quantity | controller | ours | paper |", "|---|---|---|---|"]
    for name, k, ours, paper in _paper_quantities(rows):
        lines.append(f"| {name} | {CONTROLLER_LABELS[k]} | {_fmt(ours, 2)} | {paper:g} |")
    lines.append("")
    return lines


# Fields that identify one teacher solve (a label) among a dataset's windows: every
# window of a solve copies the solve's record (`snakeop.experiments.targets`), so the
# scene, the initial phase, the DAgger round, the solver's objective and wall time and
# the target field itself together tell solves apart; ``label_id`` wins where present.
LABEL_KEY_FIELDS = ("ctx_scene_hash", "ctx_scene_seed", "ctx_initial_phase_rad", "dagger_round",
                    "solver_objective", "solver_time_s", "target_u")


def _label_keys(arrays: Mapping[str, np.ndarray], n: int) -> list[tuple]:
    if "label_id" in arrays:
        return [(np.asarray(arrays["label_id"])[i].tobytes(),) for i in range(n)]
    fields = [f for f in LABEL_KEY_FIELDS if f in arrays]
    if not fields:
        raise ValueError(f"no field identifies a label: need 'label_id' or some of {list(LABEL_KEY_FIELDS)}")
    cols = [np.asarray(arrays[f]) for f in fields]
    return [tuple(np.ascontiguousarray(c[i]).tobytes() for c in cols) for i in range(n)]


def label_acceptance(arrays: Mapping[str, np.ndarray], *, chunk: Sequence[int] | np.ndarray | None = None
                     ) -> dict[str, float]:
    """The teacher's MuJoCo acceptance per label and per window.

    A label is one teacher solve; when the student follows it, the solve labels several
    windows, so the window count over-weights followed (accepted) solves. Both are
    reported: labels (distinct solves) and windows.

    Args:
        arrays: per-window dataset arrays with ``accepted`` and the fields of
            `LABEL_KEY_FIELDS` (or ``label_id``).
        chunk: per-window chunk (episode) id; labels never span chunks.

    Returns:
        ``n_windows``, ``n_windows_accepted``, ``window_acceptance``, ``n_labels``,
        ``n_labels_accepted``, ``label_acceptance`` (fractions NaN when empty).

    Raises:
        ValueError: no ``accepted`` field, no label key, or windows of one label that
            disagree on acceptance.
    """
    if ACCEPT_KEY not in arrays:
        raise ValueError(f"the dataset has no {ACCEPT_KEY!r} field")
    acc = np.asarray(arrays[ACCEPT_KEY], dtype=bool).reshape(-1)
    n = acc.size
    keys = _label_keys(arrays, n)
    ch = np.zeros(n, dtype=int) if chunk is None else np.asarray(chunk).reshape(-1)
    if ch.size != n:
        raise ValueError(f"chunk has {ch.size} entries for {n} windows")
    labels: dict[tuple, bool] = {}
    for i in range(n):
        k = (int(ch[i]),) + keys[i]
        if k in labels and labels[k] != bool(acc[i]):
            raise ValueError("windows of one label disagree on its acceptance: the label key does not identify solves")
        labels[k] = bool(acc[i])
    n_lab, n_lab_acc, n_win_acc = len(labels), sum(labels.values()), int(acc.sum())
    return {
        "n_windows": float(n), "n_windows_accepted": float(n_win_acc),
        "window_acceptance": n_win_acc / n if n else math.nan,
        "n_labels": float(n_lab), "n_labels_accepted": float(n_lab_acc),
        "label_acceptance": n_lab_acc / n_lab if n_lab else math.nan,
    }


def dataset_acceptance(path: str | Path) -> dict[str, float]:
    """`label_acceptance` of a target dataset on disk (every sample, accepted or not)."""
    rd = DatasetReader(path)
    fields = [f for f in ("label_id", *LABEL_KEY_FIELDS) if rd.schema.get(f) is not None]
    parts: dict[str, list[np.ndarray]] = {}
    chunk: list[np.ndarray] = []
    for info, arrs in rd.iter_chunks([ACCEPT_KEY, *fields], accepted_only=False):
        for k, v in arrs.items():
            parts.setdefault(k, []).append(np.asarray(v))
        chunk.append(np.full(len(arrs[ACCEPT_KEY]), info.chunk_id))
    if not chunk:
        return label_acceptance({ACCEPT_KEY: np.zeros(0, bool), "label_id": np.zeros(0)})
    return label_acceptance({k: np.concatenate(v) for k, v in parts.items()}, chunk=np.concatenate(chunk))


def _acceptance_lines(acc: Mapping[str, float], source: str) -> list[str]:
    return ["## Teacher labels", "",
            f"Dataset `{source}`: the teacher's MuJoCo acceptance per label (distinct teacher solves) and per "
            "window (a followed solve labels several windows, so windows over-weight followed solves).", "",
            "| counted by | accepted | total | acceptance (%) |", "|---|---|---|---|",
            f"| labels (solves) | {int(acc['n_labels_accepted'])} | {int(acc['n_labels'])} | "
            f"{_fmt(100 * acc['label_acceptance'], 1)} |",
            f"| windows | {int(acc['n_windows_accepted'])} | {int(acc['n_windows'])} | "
            f"{_fmt(100 * acc['window_acceptance'], 1)} |", ""]


def _row_time_limit(r: Mapping[str, Any]) -> float:
    cfg = r.get("config")
    if isinstance(cfg, str):
        try:
            cfg = json.loads(cfg)
        except ValueError:
            cfg = None
    loop = cfg.get("loop", {}) if isinstance(cfg, Mapping) else {}
    return as_float(loop.get("time_limit_s"))


def passable_cells(rows: Sequence[Mapping[str, Any]], table: CeilingTable) -> list[Mapping[str, Any] | None]:
    """The ceiling row of each traversal's scene cell (None where the table has no such cell).

    A cell is fixture × κ × μ (× bend radius for elbows); payload, sensor condition and
    disturbances are not factors of the table.
    """
    out = []
    for r in rows:
        rb = as_float(r.get("bend_radius_m"))
        row = table.lookup(str(r["fixture"]), float(r["clearance"]), float(r["friction"]),
                           rb if math.isfinite(rb) else None)
        out.append(row)
    return out


def judged_rows(rows: Sequence[Mapping[str, Any]], table: CeilingTable) -> list[tuple[Mapping[str, Any], Any]]:
    """(row, ceiling row) of each traversal whose cell the table judged under the row's time limit."""
    return [(r, c) for r, c in zip(rows, passable_cells(rows, table))
            if c is not None and c.status == "ok" and math.isclose(_row_time_limit(r), c.time_limit_s, rel_tol=1e-9)]


def passable_flags(rows: Sequence[Mapping[str, Any]], table: CeilingTable) -> dict[tuple, bool]:
    """(scenario_id, seed) -> whether the scenario's cell is passable (`judged_rows` only)."""
    return {(r["scenario_id"], r["seed"]): bool(c.passable) for r, c in judged_rows(rows, table)}


def ceiling_summary(rows: Sequence[Mapping[str, Any]], table: CeilingTable, *, n_boot: int = 2000,
                    seed: int = 0) -> dict[str, Any]:
    """Success over passable cells and speed as a fraction of each cell's ceiling, per controller.

    Only traversals whose time limit equals the table's (the cells were judged under it)
    count; the ceiling speed of a passable cell is its exit distance ÷ the best gait's time
    to the exit.

    Returns:
        ``{"n_rows", "n_matched", "n_passable", "controllers": {name: {...}}}`` with, per
        controller, ``n`` (traversals in passable cells), ``success_pct`` (+ ``_lo``/``_hi``),
        ``speed_frac`` (+ CI) and ``n_speed``.
    """
    match = judged_rows(rows, table)
    pas = [(r, c) for r, c in match if c.passable]
    out: dict[str, Any] = {"n_rows": len(rows), "n_matched": len(match), "n_passable": len(pas), "controllers": {}}
    for ctrl in order_controllers({str(r["controller"]) for r, _ in pas}):
        rc = [(r, c) for r, c in pas if str(r["controller"]) == ctrl]
        m, lo, hi, n = bootstrap_mean_ci([100.0 * as_float(r.get("success")) for r, _ in rc], n_boot=n_boot, seed=seed)
        fr = [as_float(r.get("speed_m_s")) / (c.length_m / c.time_to_exit_s) for r, c in rc
              if math.isfinite(c.time_to_exit_s) and c.time_to_exit_s > 0]
        fm, flo, fhi, fn = bootstrap_mean_ci(fr, n_boot=n_boot, seed=seed)
        out["controllers"][ctrl] = dict(n=len(rc), success_pct=m, success_pct_lo=lo, success_pct_hi=hi,
                                        speed_frac=fm, speed_frac_lo=flo, speed_frac_hi=fhi, n_speed=fn)
    return out


def _ceiling_lines(rows: Sequence[Mapping[str, Any]], table: CeilingTable, n_boot: int, seed: int) -> list[str]:
    summ = ceiling_summary(rows, table, n_boot=n_boot, seed=seed)
    lines = ["## Over passable cells (the reachable ceiling)", ""]
    if not summ["n_matched"]:
        return lines + ["No traversal matches a cell of the ceiling table under the table's time limit "
                        "(the shipped table is for the paper preset: 60 s, 1 m exit).", ""]
    scen = {(r["scenario_id"], r["seed"]) for r, c in zip(rows, passable_cells(rows, table)) if c is not None}
    how = {True: ", each verified under the safety supervisor", False: ", verified open loop (no supervisor)",
           None: ""}[table.supervised]
    lines += [f"{summ['n_passable']} of {summ['n_matched']} traversals ({100 * summ['n_passable'] / summ['n_matched']:.1f}%) "
              f"are in cells a privileged search passes (`snakeop ceiling`, {len(table)} cells{how}; {len(scen)} scenarios "
              "looked up). Success over those cells, and speed as a fraction of each cell's ceiling speed "
              "(exit distance ÷ the best gait's time to the exit); a controller's failure elsewhere is physics.", "",
              "| Controller | n | Success over passable cells (%) | Speed ÷ ceiling speed (n) |", "|---|---|---|---|"]
    for ctrl, d in summ["controllers"].items():
        lab = CONTROLLER_LABELS.get(canonical_controller(ctrl), ctrl)
        lab += " (reference)" if is_reference(ctrl) and "reference" not in lab.lower() else ""
        lines.append(f"| {lab} | {d['n']} | {_fmt(d['success_pct'], 1)} [{_fmt(d['success_pct_lo'], 1)}, "
                     f"{_fmt(d['success_pct_hi'], 1)}] | {_fmt(d['speed_frac'], 2)} [{_fmt(d['speed_frac_lo'], 2)}, "
                     f"{_fmt(d['speed_frac_hi'], 2)}] (n={d['n_speed']}) |")
    return lines + [""]


_STRATUM_HEAD = {"all": "all pairs", "both_succeeded": "both succeeded", "both_failed": "both failed",
                 "only_a_succeeded": "only the focus succeeded", "only_b_succeeded": "only the baseline succeeded",
                 "group=True": "passable cells", "group=False": "impassable cells"}


def supervisor_share_strata(rows, focus: str, others: Sequence[str], *, passable: Mapping[tuple, bool] | None = None,
                            n_boot: int = 2000, seed: int = 0) -> dict[str, dict[str, Any]]:
    """The supervisor's share of ticks, focus minus each baseline, by outcome stratum.

    Only baselines whose rows record ``supervisor_fraction`` are compared (none when the
    focus's do not). Per baseline and
    stratum (`snakeop.analysis.stats.outcome_pairs`; plus passable / impassable cells when
    ``passable`` maps (scenario_id, seed) to the cell's verdict): the number of pairs, the
    focus's and the baseline's mean share over those pairs, and the paired bootstrap 95 %
    CI of the difference (absolute, in share units). Strata without pairs are left out.

    Returns:
        ``{baseline: {stratum: {"n", "focus", "baseline", "diff", "lo", "hi"}}}``.
    """
    def records(c: str) -> bool:
        return any(r["controller"] == c and math.isfinite(as_float(r.get("supervisor_fraction"))) for r in rows)

    out: dict[str, dict[str, Any]] = {}
    if not records(focus):
        return out
    for b in others:
        if not records(b):
            continue
        mine = [r for r in rows if r["controller"] in (focus, b)]
        per: dict[str, Any] = {}
        for name, keys in outcome_pairs(mine, focus, b, groups=passable).items():
            sub = [r for r in mine if (r.get("scenario_id"), r.get("seed")) in keys]
            xa, xb, _ = pair_values(sub, "supervisor_fraction", focus, b)
            if not xa.size:
                continue
            c = paired_bootstrap(sub, "supervisor_fraction", focus, b, n_boot=n_boot, seed=seed)
            per[name] = {"n": c.n_pairs, "focus": float(xa.mean()), "baseline": float(xb.mean()),
                         "diff": c.point, "lo": c.lo, "hi": c.hi}
        out[b] = per
    return out


def _supervisor_lines(rows, focus: str, others: Sequence[str], passable: Mapping[tuple, bool] | None,
                      n_boot: int, seed: int) -> list[str]:
    strata = supervisor_share_strata(rows, focus, others, passable=passable or None, n_boot=n_boot, seed=seed)
    if not strata:
        return []
    name = CONTROLLER_LABELS.get(canonical_controller(focus), focus)
    cols = [k for k in _STRATUM_HEAD if any(k in per for per in strata.values())]
    lines = [f"## Supervisor share: {name} vs baselines, by outcome", "",
             "Share of control ticks on which the safety supervisor scaled amplitude or stiffness: the focus's "
             "and the baseline's mean over the same pairs, and the paired difference (focus minus baseline, "
             "bootstrap 95% CI). A jammed run spends the rest of its time limit against the wall, so the mean "
             "over all pairs also counts where each one failed; the strata compare like with like.", "",
             "| vs | " + " | ".join(_STRATUM_HEAD[k] for k in cols) + " |", "|---|" + "---|" * len(cols)]
    for b, per in strata.items():
        cells = []
        for k in cols:
            d = per.get(k)
            cells.append("–" if d is None else f"{_fmt(d['focus'], 3)} vs {_fmt(d['baseline'], 3)}: "
                         f"{d['diff']:+.3f} [{d['lo']:+.3f}, {d['hi']:+.3f}] (n={d['n']})")
        lines.append(f"| {CONTROLLER_LABELS.get(canonical_controller(b), b)} | " + " | ".join(cells) + " |")
    return lines + [""]


def write_report(store_path: str | Path, out_dir: str | Path, *, paper_reference: bool = True,
                 campaign: str | None = None, focus: str | None = None, n_boot: int = 2000,
                 seed: int = 0, dataset: str | Path | None = None,
                 ceiling: CeilingTable | str | Path | None = None) -> ReportResult:
    """Write Table 1, the figures and ``report.md`` for a results store.

    Args:
        store_path: the SQLite results store.
        out_dir: output folder (created).
        paper_reference: set the paper's numbers beside ours.
        campaign: only this campaign's rows (default: all).
        focus: the controller compared against the others (default: the one whose
            canonical name is ``gano``).
        n_boot: bootstrap resamples.
        seed: bootstrap seed.
        dataset: a target dataset whose label acceptance the report adds (per label and
            per window).
        ceiling: the reachable-ceiling table (a `CeilingTable` or a CSV path; default the
            shipped one): success over passable cells and speed as a fraction of the ceiling.

    The store is opened read-only (``ResultsStore(path, readonly=True)``): the report
    never writes its input.

    Returns:
        The `ReportResult`.

    Raises:
        ValueError: the store holds no traversals (for the campaign).
    """
    store_path, out_dir = Path(store_path), Path(out_dir)
    if not store_path.exists():
        raise ValueError(f"store_path {store_path} does not exist")
    with ResultsStore(store_path, readonly=True) as st:
        rows = st.rows(campaign=campaign)
        limits = st.physical_limits()
    if not rows:
        raise ValueError(f"the store {store_path} holds no traversals" + (f" for campaign {campaign!r}" if campaign else ""))
    out_dir.mkdir(parents=True, exist_ok=True)
    ctrls = order_controllers({str(r["controller"]) for r in rows})
    if focus is None:
        cand = [c for c in ctrls if canonical_controller(c) == "gano"]
        focus = cand[0] if cand else None
    elif focus not in ctrls:
        raise ValueError(f"focus={focus!r} is not a controller in the store (have {ctrls})")
    tab = table1(rows, n_boot=n_boot, seed=seed, paper_reference=paper_reference)
    table_md, table_csv = write_table1(tab, out_dir, paper_reference=paper_reference)
    table = ceiling if isinstance(ceiling, CeilingTable) else load_ceiling(ceiling)
    flags = passable_flags(rows, table) if len(table) else {}
    figs = make_all_figures(rows, out_dir / "figures", physical_limits=limits, heatmap_controller=focus,
                            passable=flags or None)

    campaigns = sorted({str(r["campaign"]) for r in rows})
    versions = sorted({str(r.get("code_version")) for r in rows})
    lines = [
        "# snakeop results report", "",
        f"Store `{store_path}`; campaign(s) {', '.join(campaigns)}; {len(rows)} traversals; "
        f"controllers {', '.join(ctrls)}; code {', '.join(versions)}; "
        f"generated {datetime.now(timezone.utc).isoformat(timespec='seconds')}.", "",
        "## Table 1", "", _table_md(tab, paper_reference),
    ]
    for d in tab:
        lines.append(f"- {d['label']}: {d['n_success']}/{d['n']} successful traversals, success "
                     f"{_fmt(d['success_pct'], 1)}%, speed {_fmt(d['speed_cm_s'], 2)} cm/s, cost "
                     f"{_fmt(d['cost'], 2)}, slip {_fmt(d['slip_per_m'], 2)} events/m, latency "
                     f"{_fmt(d['latency_ms'], 2)} ms (p99 {_fmt(d['latency_p99_ms'], 2)} ms).")
    lines.append("")
    others = [c for c in ctrls if c != focus]
    if focus is not None and others:
        lines += _comparisons(rows, focus, others, n_boot, seed)
        if paper_reference:
            a, lo, hi = PAPER_CLAIMS["gano_vs_recurrent_success_pp"]
            lines += [f"Paper: vs the recurrent policy +{a} pp [{lo}, {hi}]; cost "
                      f"{PAPER_CLAIMS['gano_cost_change_pct']['fixed']}% vs fixed and "
                      f"{PAPER_CLAIMS['gano_cost_change_pct']['impedance']}% vs impedance-only; slip "
                      f"{PAPER_CLAIMS['gano_slip_change_pct']}%.", ""]
        lines += _where_focus_loses(rows, focus, others, max(200, n_boot // 4), seed)
    else:
        lines += ["## Paired comparisons", "",
                  "No operator controller (canonical name `gano`) in the store, or no baseline: comparisons skipped.", ""]
    if len(table):
        lines += _ceiling_lines(rows, table, n_boot, seed)
    if focus is not None and others:
        lines += _supervisor_lines(rows, focus, others, flags, n_boot, seed)
    if paper_reference:
        lines += _paper_lines(rows)
    if dataset is not None:
        lines += _acceptance_lines(dataset_acceptance(dataset), Path(dataset).name)
    lines += _breakdowns(rows, ctrls)
    lines += ["## Figures", ""]
    for fr in figs:
        if fr.path is not None:
            lines += [f"### {fr.name}", "", f"![{fr.name}](figures/{fr.path.name})", ""]
            if fr.note:
                lines += [f"_{fr.note}_", ""]
        else:
            lines += [f"- **{fr.name}**: {fr.note}"]
    lines.append("")
    report = out_dir / "report.md"
    report.write_text("\n".join(lines))
    return ReportResult(report, table_md, table_csv, tuple(figs), tuple(tab))


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m snakeop.analysis.report STORE OUT_DIR [--campaign C] [--no-paper]``."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m snakeop.analysis.report", description=main.__doc__)
    ap.add_argument("store", type=Path)
    ap.add_argument("out_dir", type=Path)
    ap.add_argument("--campaign", default=None)
    ap.add_argument("--focus", default=None)
    ap.add_argument("--n-boot", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-paper", action="store_true", help="leave the paper's numbers out")
    ap.add_argument("--dataset", type=Path, default=None, help="a target dataset: add its label acceptance")
    a = ap.parse_args(argv)
    res = write_report(a.store, a.out_dir, paper_reference=not a.no_paper, campaign=a.campaign, focus=a.focus,
                       n_boot=a.n_boot, seed=a.seed, dataset=a.dataset)
    print(res.report_md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
