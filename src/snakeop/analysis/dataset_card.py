"""The dataset card: what a teacher dataset holds, counted as labels, not windows.

    card = dataset_card(["data/dagger/round0/data", "data/dagger/round1/data"])
    Path("datasets/README.md").write_text(card_markdown(card))

A *label* is one teacher solve (one fresh, pre-label state and the teacher's field for
it); a *window* is any stored observation window, including the ones recorded while a
label was executing (``executing_label``), which never train as fresh states. The card
gives, per dataset (a DAgger round) and in total:

* scenes (episodes), labels, accepted labels, windows, on-policy windows;
* acceptance per label, and the split of accepted labels into *corrections* (a non-zero
  field that beat the nominal and the best constant amplitude by the teacher's margin on
  the check continuation) and *keep the nominal* (a zero field confirmed by the check);
* the check margin (label progress − the better baseline) of the accepted corrections;
* the teacher's cost per label (solve wall time, which includes its MuJoCo check);
* counts of labels and accepted labels per fixture × clearance band × friction;
* per fixture kind and per sensor condition (the chunk's ``sensor_condition``; "not
  recorded" for datasets written before it was): scenes, labels, accepted labels, and the
  accepted corrections that beat both baselines by the acceptance margin;
* the constant part of the accepted corrections (ΔA and Δφ at mid-body), as histograms.

Clearance bands are those the training split holds out by (`GEOMETRY_BANDS`).
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from snakeop.core.errors import SpecError
from snakeop.operator.dataset import DatasetReader
from snakeop.operator.dataset.schema import DatasetError
from snakeop.operator.from_targets import CLEARANCE_BANDS

__all__ = ["dataset_card", "card_markdown", "GEOMETRY_BANDS"]

#: κ band edges of the card's table: the training split's geometry groups
GEOMETRY_BANDS = CLEARANCE_BANDS

_KEYS = ["accepted", "executing_label", "on_policy", "label_id", "target_u", "solver_time_s", "ctx_fixture",
         "ctx_clearance", "ctx_friction", "check_progress_label_m", "check_progress_baseline_m", "dagger_round"]


def _band(kappa: float) -> str:
    edges = (1.0, *GEOMETRY_BANDS, np.inf)
    i = int(np.digitize(kappa, GEOMETRY_BANDS))
    hi = "" if not np.isfinite(edges[i + 1]) else f"{edges[i + 1]:g}"
    return f"[{edges[i]:g}, {hi})" if hi else f">= {edges[i]:g}"


def _one(path: str | Path) -> dict[str, Any]:
    try:
        rd = DatasetReader(str(path))
    except DatasetError as exc:
        raise SpecError(f"{path}: not a readable teacher dataset ({exc})") from None
    missing = [k for k in _KEYS if rd.schema.get(k) is None]
    if missing:
        raise SpecError(f"{path}: not a target-field dataset with DAgger fields (missing {missing})")
    parts = [(info, arr) for info, arr in rd.iter_chunks(_KEYS, accepted_only=False)]
    a = {k: np.concatenate([arr[k] for _, arr in parts]) if parts else np.zeros(0) for k in _KEYS}
    sensor = np.concatenate([np.full(len(arr["accepted"]), str(info.meta.get("sensor_condition", "not recorded")))
                             for info, arr in parts]) if parts else np.zeros(0, str)
    fresh = ~np.asarray(a["executing_label"], bool)
    lab = {k: np.asarray(v)[fresh] for k, v in a.items()}
    lab["sensor_condition"] = sensor[fresh]
    acc = np.asarray(lab["accepted"], bool)
    u = np.asarray(lab["target_u"], float)  # (n, 3, S)
    zero = ~np.any(u != 0.0, axis=(1, 2))
    base = np.asarray(lab["check_progress_baseline_m"], float)
    p_label = np.asarray(lab["check_progress_label_m"], float)
    margin = p_label - np.max(base, axis=1)
    margin_nom = p_label - base[:, 0]
    corr = acc & ~zero
    mid = u.shape[-1] // 2
    fixtures = np.array([f.decode() if isinstance(f, bytes) else str(f) for f in lab["ctx_fixture"]])
    rows: Counter = Counter()
    rows_acc: Counter = Counter()
    for f, k, mu, ok in zip(fixtures, lab["ctx_clearance"], lab["ctx_friction"], acc):
        key = (str(f), _band(float(k)), f"{float(mu):.2f}")
        rows[key] += 1
        rows_acc[key] += int(ok)
    t = np.asarray(lab["solver_time_s"], float)
    strict = corr & (margin > _margin_of(rd.config))
    scene_fixture = [arr["ctx_fixture"][0].decode() if len(arr["ctx_fixture"]) else "?" for _, arr in parts]
    scene_sensor = [str(info.meta.get("sensor_condition", "not recorded")) for info, _ in parts]

    def groups(keys: np.ndarray, scene_keys: list[str]) -> list[dict[str, Any]]:
        return [{"name": g, "scenes": scene_keys.count(g), "labels": int(np.sum(keys == g)),
                 "accepted": int(np.sum(acc & (keys == g))), "beat_both_by_margin": int(np.sum(strict & (keys == g)))}
                for g in sorted(set(keys.tolist()) | set(scene_keys))]

    return {
        "path": f"{Path(path).parent.name}/{Path(path).name}",  # no machine path in a shipped card
        "dagger_round": int(np.max(a["dagger_round"])) if len(a["dagger_round"]) else -1,
        "teacher": rd.config.get("teacher"), "teacher_config": rd.config.get("teacher_config"),
        "window_ticks": rd.config.get("window_ticks"), "code_version": rd.code_version,
        "n_scenes": len(rd.chunks),
        "n_labels": int(fresh.sum()), "n_labels_accepted": int(acc.sum()),
        "n_corrections_accepted": int(corr.sum()), "n_keep_nominal_accepted": int((acc & zero).sum()),
        "n_windows": int(len(fresh)), "n_windows_on_policy": int(np.sum(a["on_policy"])),
        "label_acceptance": float(acc.mean()) if acc.size else float("nan"),
        "margin_m_accepted_corrections": _quantiles(margin[corr]),
        "margin_over_nominal_m_accepted_corrections": _quantiles(margin_nom[corr]),
        "n_corrections_beating_const_by_margin": int(strict.sum()),
        "by_fixture": groups(fixtures, scene_fixture),
        "by_sensor_condition": groups(np.asarray(lab["sensor_condition"], str), scene_sensor),
        "solve_time_s": _quantiles(t),
        "solve_time_s_total": float(t.sum()),
        "by_cell": [{"fixture": f, "clearance_band": b, "friction": m, "labels": n, "accepted": rows_acc[(f, b, m)]}
                    for (f, b, m), n in sorted(rows.items())],
        "delta_amplitude_rad_mid": np.asarray(u[corr, 0, mid]).tolist(),
        "delta_phase_rad_mid": np.asarray(u[corr, 1, mid]).tolist(),
    }


def _margin_of(config: Mapping[str, Any]) -> float:
    tc = config.get("teacher_config") or {}
    return float(tc.get("accept_margin_m", 0.0))


def _quantiles(x: np.ndarray) -> dict[str, float]:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if not x.size:
        return {"n": 0}
    q = np.percentile(x, [10, 50, 90])
    return {"n": int(x.size), "mean": float(x.mean()), "p10": float(q[0]), "median": float(q[1]),
            "p90": float(q[2])}


def dataset_card(paths: Sequence[str | Path]) -> dict[str, Any]:
    """The card's numbers for one or more teacher datasets (e.g. the rounds of a DAgger run)."""
    if not paths:
        raise SpecError("dataset_card needs at least one dataset directory")
    parts = [_one(p) for p in paths]
    total = {k: sum(p[k] for p in parts) for k in ("n_scenes", "n_labels", "n_labels_accepted",
                                                  "n_corrections_accepted", "n_keep_nominal_accepted",
                                                  "n_windows", "n_windows_on_policy", "solve_time_s_total",
                                                  "n_corrections_beating_const_by_margin")}
    total["label_acceptance"] = total["n_labels_accepted"] / total["n_labels"] if total["n_labels"] else float("nan")
    cells: dict[tuple, list[int]] = {}
    for p in parts:
        for r in p["by_cell"]:
            c = cells.setdefault((r["fixture"], r["clearance_band"], r["friction"]), [0, 0])
            c[0] += r["labels"]
            c[1] += r["accepted"]
    total["by_cell"] = [{"fixture": f, "clearance_band": b, "friction": m, "labels": n, "accepted": k}
                        for (f, b, m), (n, k) in sorted(cells.items())]
    for key in ("by_fixture", "by_sensor_condition"):
        merged: dict[str, dict[str, int]] = {}
        for p in parts:
            for r in p[key]:
                m = merged.setdefault(r["name"], {"scenes": 0, "labels": 0, "accepted": 0, "beat_both_by_margin": 0})
                for k in m:
                    m[k] += r[k]
        total[key] = [{"name": g, **v} for g, v in sorted(merged.items())]
    return {"datasets": parts, "total": total}


def _hist(values: Sequence[float], edges: Sequence[float]) -> str:
    n, _ = np.histogram(np.asarray(values, float), bins=np.asarray(edges, float))
    return " | ".join(str(int(c)) for c in n)


def card_markdown(card: Mapping[str, Any], *, title: str = "Teacher dataset card",
                  command: str | None = None) -> str:
    """The card as Markdown (counts per round, per fixture × κ band × friction, labels' spread)."""
    tot = card["total"]
    out = [f"# {title}", "",
           "Counted as **labels** (one teacher solve on a fresh, pre-label state) and, apart, as windows "
           "(every stored observation window, including those recorded while a label executed, which never "
           "train as fresh states).", ""]
    if command:
        out += ["Regenerate:", "", "    " + command, ""]
    out += ["| dataset | round | scenes | labels | accepted | acceptance % | corrections | keep nominal | "
            "windows | on-policy windows | solve s (median) | teacher CPU h |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for p in card["datasets"]:
        st = p["solve_time_s"]
        out.append(f"| `{p['path']}` | {p['dagger_round']} | "
                   f"{p['n_scenes']} | {p['n_labels']} | {p['n_labels_accepted']} | "
                   f"{100 * p['label_acceptance']:.1f} | {p['n_corrections_accepted']} | "
                   f"{p['n_keep_nominal_accepted']} | {p['n_windows']} | {p['n_windows_on_policy']} | "
                   f"{st.get('median', float('nan')):.2f} | {p['solve_time_s_total'] / 3600:.2f} |")
    out.append(f"| **total** | | {tot['n_scenes']} | {tot['n_labels']} | {tot['n_labels_accepted']} | "
               f"{100 * tot['label_acceptance']:.1f} | {tot['n_corrections_accepted']} | "
               f"{tot['n_keep_nominal_accepted']} | {tot['n_windows']} | {tot['n_windows_on_policy']} | | "
               f"{tot['solve_time_s_total'] / 3600:.2f} |")
    out += ["", "Margins of the accepted corrections on the check continuation (m): over the nominal, and over "
                "the better of the nominal and the best constant amplitude (a correction that is itself the best "
                "constant amplitude has margin 0 there):", ""]
    for p in card["datasets"]:
        m, mn = p["margin_m_accepted_corrections"], p["margin_over_nominal_m_accepted_corrections"]
        if m.get("n"):
            out.append(f"- round {p['dagger_round']}: n {m['n']}; over the nominal median {mn['median']:.3f} "
                       f"(p10 {mn['p10']:.3f}, p90 {mn['p90']:.3f}); over the better baseline median "
                       f"{m['median']:.3f} (p10 {m['p10']:.3f}, p90 {m['p90']:.3f}); "
                       f"{p['n_corrections_beating_const_by_margin']} beat both by the acceptance margin")
    ea = (-0.3, -0.2, -0.1, 0.0, 0.1, 0.2)
    ep = (-0.8, -0.45, -0.15, 0.15, 0.45, 0.8)
    out += ["", "Constant part of the accepted corrections (field at mid-body), counts per bin:", "",
            "| round | ΔA rad: " + " | ".join(f"[{a:g}, {b:g})" for a, b in zip(ea[:-1], ea[1:])) +
            " | Δφ rad: " + " | ".join(f"[{a:g}, {b:g})" for a, b in zip(ep[:-1], ep[1:])) + " |",
            "|---" * (1 + len(ea) - 1 + len(ep) - 1) + "|"]
    for p in card["datasets"]:
        out.append(f"| {p['dagger_round']} | {_hist(p['delta_amplitude_rad_mid'], ea)} | "
                   f"{_hist(p['delta_phase_rad_mid'], ep)} |")
    for key, what in (("by_fixture", "fixture kind"), ("by_sensor_condition", "sensor condition")):
        out += ["", f"Per {what} (all rounds; *beat both*: accepted corrections ahead of the nominal and of the "
                    "best constant amplitude by the acceptance margin):", "",
                f"| {what} | scenes | labels | accepted | acceptance % | beat both |", "|---|---|---|---|---|---|"]
        for r in tot[key]:
            pct = 100 * r["accepted"] / r["labels"] if r["labels"] else float("nan")
            out.append(f"| {r['name']} | {r['scenes']} | {r['labels']} | {r['accepted']} | {pct:.1f} | "
                       f"{r['beat_both_by_margin']} |")
    out += ["", "Labels per fixture × clearance band × liner friction (all rounds):", "",
            "| fixture | κ band | μ | labels | accepted |", "|---|---|---|---|---|"]
    for r in tot["by_cell"]:
        out.append(f"| {r['fixture']} | {r['clearance_band']} | {r['friction']} | {r['labels']} | {r['accepted']} |")
    first = card["datasets"][0]
    out += ["", f"Teacher: `{first['teacher']}`; window {first['window_ticks']} ticks; code "
                f"`{first['code_version']}`; teacher settings: `{first['teacher_config']}`.", ""]
    return "\n".join(out)
