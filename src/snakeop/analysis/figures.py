"""The report's figures (paper Figs. 3–9), drawn with matplotlib's Agg canvas.

Every row-based figure takes a list of results-store row dicts (no pandas) and a PNG
path, and returns a `FigureResult`; when the rows lack what a figure needs (a column,
a controller, successful runs) it writes nothing and says why in ``note``. Figures
use ``matplotlib.figure.Figure`` directly, never pyplot, so they neither need a display
nor touch global state. Two figures take arrays instead of rows:
`plot_correction_contour` (Fig. 6a) and `plot_residuals` (Fig. 6b).

Controller names are matched to the paper's by `canonical_controller` (e.g.
``fixed_serpenoid`` → ``fixed``); the paper's controllers come first, in the paper's
order, then any others (e.g. the privileged MPC reference) alphabetically.
"""

from __future__ import annotations

import math
import warnings
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure

from snakeop.control.registry import REGISTRY
from snakeop.analysis.metrics import FAILURE_MODES, GAIT_QUALITY_KEYS
from snakeop.analysis.stats import as_float, bootstrap_mean_ci, fit_slope

__all__ = [
    "PAPER_CONTROLLERS",
    "CONTROLLER_LABELS",
    "FigureResult",
    "canonical_controller",
    "order_controllers",
    "is_reference",
    "fig_success_vs_clearance",
    "fig_completion_time_by_fixture",
    "fig_speed_vs_friction",
    "fig_slip_vs_imbalance",
    "fig_gait_quality_radar",
    "fig_cost_by_fixture",
    "fig_ablation_success",
    "fig_success_heatmap",
    "fig_recovery_distance",
    "fig_endpoint_error",
    "fig_pressure_by_region",
    "fig_timing_components",
    "fig_failure_modes",
    "fig_speed_vs_physical_limit",
    "plot_correction_contour",
    "plot_residuals",
    "make_all_figures",
]

PAPER_CONTROLLERS = ("fixed", "impedance", "recurrent", "gano", "gano_no_pressure")
CONTROLLER_LABELS = {
    "fixed": "Fixed serpenoid (tuned nominal)",
    "fixed_open_space": "Fixed, open-space default (reference row)",
    "steering": "Steering baseline (pressure imbalance)",
    "impedance": "Impedance-only adaptive",
    "recurrent": "Recurrent policy",
    "gano": "Proposed neural operator",
    "gano_no_pressure": "Proposed without pressure (retrained)",
    "gano_w24": "Proposed, width 24",
    "gano_w64": "Proposed, width 64",
    "gano_rwr": "Proposed after Eq. 4 fine-tuning (RWR)",
    "gano_median": "Proposed, median (L1) imitation",
    "gano_boundary": "Proposed after a DAgger round at κ 1.3-1.5",
    "recurrent_boundary": "Recurrent policy after a DAgger round at κ 1.3-1.5",
    "gano_boundary2": "Proposed after two DAgger rounds at κ 1.3-1.5",
    "recurrent_boundary2": "Recurrent policy after two DAgger rounds at κ 1.3-1.5",
    "gano_regimes": "Proposed with a two-regime head",
    "recurrent_regimes": "Recurrent policy with a two-regime head",
    "gano_scale": "Proposed, trained with the labels at scale",
    "recurrent_scale": "Recurrent policy, trained with the labels at scale",
    "gano_envelope": "Proposed, width-keeping amplitude output",
    "recurrent_envelope": "Recurrent policy, width-keeping amplitude output",
    "gano_scale_dagger": "Proposed, labels at scale and a DAgger round",
    "recurrent_scale_dagger": "Recurrent policy, labels at scale and a DAgger round",
    "gano_ocp": "Proposed, trained on OCP-proposed, MuJoCo-chosen labels",
    "recurrent_ocp": "Recurrent policy, trained on OCP-proposed, MuJoCo-chosen labels",
    "gano_ocp_kappa": "Proposed, OCP-proposed labels, with the clearance head",
    "gano_ocp_kappa_width": "Proposed, OCP-proposed labels, clearance head, width bounded",
    "gano_ocp_steer": "Proposed, OCP-proposed labels, with the curvature channel",
    "recurrent_ocp_steer": "Recurrent policy, OCP-proposed labels, with the curvature channel",
    "gano_ocp_turns": "Proposed, OCP-proposed labels, curvature channel with right turns and S-bends",
    "recurrent_ocp_turns": "Recurrent policy, OCP-proposed labels, curvature channel with right turns and S-bends",
    "gano_ocp_turns_kappa_width": "Proposed, curvature channel with right turns and S-bends, clearance head, width bounded",
    "gano_ocp_steer_width": "Proposed, OCP-proposed labels, curvature channel, width bounded",
    "recurrent_ocp_steer_width": "Recurrent policy, OCP-proposed labels, curvature channel, width bounded",
    "gano_width": "Proposed, width bounded by the clearance estimate",
    "recurrent_width": "Recurrent policy, width bounded by the clearance estimate",
    "gano_steer_width": "Proposed with the curvature channel, width bounded by the clearance estimate",
    "recurrent_steer_width": "Recurrent policy with the curvature channel, width bounded by the clearance estimate",
    "gano_width_oracle": "Proposed, width bounded by the true width (reference)",
    "recurrent_width_oracle": "Recurrent policy, width bounded by the true width (reference)",
    "steering_privileged": "Privileged centreline steering (reference)",
    "gano_steering_privileged": "Proposed with privileged centreline steering (reference)",
    "gano_masked_no_pressure": "Proposed, pressure masked at run time",
    "mpc": "Privileged MPC (reference)",
    "mpc_privileged": "Privileged MPC (reference)",
    "mpc_proprio": "Proprioceptive MPC",
}
_ALIASES = {
    "fixed_serpenoid": "fixed", "serpenoid": "fixed",
    "impedance_adaptive": "impedance", "impedance_only": "impedance",
    "recurrent_policy": "recurrent", "gru": "recurrent", "lstm": "recurrent", "rnn": "recurrent",
    "operator": "gano", "neural_operator": "gano",
    "gano_nopressure": "gano_no_pressure", "gano_wo_pressure": "gano_no_pressure",
    "gano_without_pressure": "gano_no_pressure", "gano_no_press": "gano_no_pressure",
}
_FIXTURE_ORDER = ("straight", "elbow", "rubble", "tray")
_DEADLINE_MS = 12.5  # 80 Hz control period
_DPI = 110


@dataclass(frozen=True)
class FigureResult:
    """One figure: its name, the PNG written (None if skipped) and a note."""

    name: str
    path: Path | None
    note: str = ""


def canonical_controller(name: str) -> str:
    """The paper's controller key for a store controller name (else the name itself)."""
    key = str(name).strip().lower().replace("-", "_").replace(" ", "_")
    return key if key in PAPER_CONTROLLERS else _ALIASES.get(key, str(name))


def is_reference(name: str) -> bool:
    """Whether a controller is a privileged reference, not a competitor.

    Decided by the privilege the controller registry declares (never by its name);
    a name the registry does not know is a competitor.
    """
    entry = REGISTRY.get(str(name))
    return bool(entry is not None and entry.privileged)


def order_controllers(names: Iterable[str]) -> list[str]:
    """Paper controllers first (paper order), then the others alphabetically."""
    names = sorted(set(names))
    rank = {k: i for i, k in enumerate(PAPER_CONTROLLERS)}
    return sorted(names, key=lambda n: (rank.get(canonical_controller(n), len(rank)), n))


def _label(name: str) -> str:
    return CONTROLLER_LABELS.get(canonical_controller(name), name)


def _controllers(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    return order_controllers(str(r["controller"]) for r in rows if r.get("controller") is not None)


def _has(rows: Sequence[Mapping[str, Any]], *keys: str) -> list[Mapping[str, Any]]:
    """Rows in which every key is present and not NaN/None."""
    out = []
    for r in rows:
        ok = True
        for k in keys:
            v = r.get(k)
            if v is None or (isinstance(v, float) and math.isnan(v)):
                ok = False
                break
        if ok:
            out.append(r)
    return out


def _levels(rows: Sequence[Mapping[str, Any]], key: str) -> list[Any]:
    vals = {r[key] for r in rows}
    if key == "fixture":
        return [f for f in _FIXTURE_ORDER if f in vals] + sorted(v for v in vals if v not in _FIXTURE_ORDER)
    return sorted(vals)


def _mean(vals: Iterable[float]) -> float:
    x = np.asarray([as_float(v) for v in vals], dtype=float)
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else math.nan


def _skip(name: str, why: str) -> FigureResult:
    return FigureResult(name, None, f"skipped: {why}")


def _save(fig: Figure, path: str | Path, name: str, note: str = "") -> FigureResult:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # many controllers' labels can outgrow the margins tight_layout may set: the saved
    # canvas then grows to hold every label instead (nothing clipped, no warning)
    with warnings.catch_warnings(record=True) as failed:
        warnings.simplefilter("always", UserWarning)
        fig.tight_layout()
    fig.savefig(path, dpi=_DPI, bbox_inches="tight" if failed else None)
    return FigureResult(name, path, note)


def _legend(ax, *, pct: bool = False) -> None:
    """Legend in a band added above the data, so it never hides bars or lines."""
    if pct:
        ax.set_ylim(-2, 135)
        ax.set_yticks(range(0, 101, 20))
    else:
        lo, hi = ax.get_ylim()
        ax.set_ylim(lo, hi + 0.35 * (hi - lo))
    ax.legend(fontsize=7, ncol=2, loc="upper left")


def _grouped_bars(ax, groups: list[Any], ctrls: list[str], value: Callable[[str, Any], float],
                  err: Callable[[str, Any], float] | None = None) -> None:
    width = 0.8 / max(len(ctrls), 1)
    x = np.arange(len(groups))
    for j, c in enumerate(ctrls):
        vals = [value(c, g) for g in groups]
        errs = [err(c, g) for g in groups] if err else None
        ax.bar(x + (j - (len(ctrls) - 1) / 2) * width, vals, width, yerr=errs, capsize=2, label=_label(c))
    ax.set_xticks(x, [str(g) for g in groups])


# ---------------------------------------------------------------------------------------
# Fig. 3
# ---------------------------------------------------------------------------------------
def _passable_share(rows: Sequence[Mapping[str, Any]], passable: Mapping[tuple, bool], keep) -> float:
    """% of the distinct scenarios among ``rows`` (filtered by ``keep``) whose cell is passable."""
    flags = {(r["scenario_id"], r["seed"]): passable[(r["scenario_id"], r["seed"])] for r in rows
             if keep(r) and (r["scenario_id"], r["seed"]) in passable}
    return 100.0 * float(np.mean(list(flags.values()))) if flags else math.nan


def fig_success_vs_clearance(rows: Sequence[Mapping[str, Any]], path: str | Path, *,
                             passable: Mapping[tuple, bool] | None = None) -> FigureResult:
    """Fig. 3a: traversal success (%) against clearance ratio κ, one line per controller.

    With ``passable`` ((scenario_id, seed) -> the cell is passable, from the ceiling table)
    the reachable ceiling is drawn too: the share of scenarios at each κ that any gait the
    privileged search found passes.
    """
    name = "success_vs_clearance"
    rows = _has(rows, "clearance", "success")
    if not rows:
        return _skip(name, "no rows with clearance and success")
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    for c in _controllers(rows):
        rc = [r for r in rows if r["controller"] == c]
        xs = _levels(rc, "clearance")
        ax.plot(xs, [100 * _mean(r["success"] for r in rc if r["clearance"] == k) for k in xs], "o-", label=_label(c))
    if passable:
        xs = _levels(rows, "clearance")
        ax.plot(xs, [_passable_share(rows, passable, lambda r, k=k: r["clearance"] == k) for k in xs], "k--",
                lw=2, label="reachable ceiling (passable share)")
    ax.set_xlabel("clearance ratio κ = width / diameter")
    ax.set_ylabel("traversal success (%)")
    ax.set_ylim(-2, 102)
    ax.grid(alpha=0.3)
    _legend(ax, pct=True)
    return _save(fig, path, name)


def fig_completion_time_by_fixture(rows: Sequence[Mapping[str, Any]], path: str | Path) -> FigureResult:
    """Fig. 3b: completion-time dispersion of successful traversals, per fixture (box plot)."""
    name = "completion_time_by_fixture"
    rows = [r for r in _has(rows, "fixture", "completion_time_s") if as_float(r.get("success")) == 1.0]
    if not rows:
        return _skip(name, "no successful traversals with a completion time")
    fixtures, ctrls = _levels(rows, "fixture"), _controllers(rows)
    fig = Figure(figsize=(7, 4))
    ax = fig.subplots()
    width = 0.8 / len(ctrls)
    for j, c in enumerate(ctrls):
        data, pos = [], []
        for i, fx in enumerate(fixtures):
            d = [as_float(r["completion_time_s"]) for r in rows if r["controller"] == c and r["fixture"] == fx]
            if d:
                data.append(d)
                pos.append(i + (j - (len(ctrls) - 1) / 2) * width)
        if data:
            bp = ax.boxplot(data, positions=pos, widths=width * 0.9, patch_artist=True, manage_ticks=False)
            colour = f"C{j}"
            for b in bp["boxes"]:
                b.set_facecolor(colour)
                b.set_alpha(0.6)
            ax.plot([], [], color=colour, lw=6, alpha=0.6, label=_label(c))
    ax.set_xticks(range(len(fixtures)), fixtures)
    ax.set_ylabel("completion time (s)")
    _legend(ax)
    ax.grid(alpha=0.3, axis="y")
    return _save(fig, path, name)


# ---------------------------------------------------------------------------------------
# Fig. 4
# ---------------------------------------------------------------------------------------
def fig_speed_vs_friction(rows: Sequence[Mapping[str, Any]], path: str | Path) -> FigureResult:
    """Fig. 4a: mean speed (cm/s) against friction contrast (column ``friction_contrast``
    if the rows carry it, else the liner friction coefficient)."""
    name = "speed_vs_friction"
    xkey = "friction_contrast" if _has(rows, "friction_contrast", "speed_m_s") else "friction"
    rows = _has(rows, xkey, "speed_m_s")
    if not rows:
        return _skip(name, "no rows with friction and speed")
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    for c in _controllers(rows):
        rc = [r for r in rows if r["controller"] == c]
        xs = _levels(rc, xkey)
        ax.plot(xs, [100 * _mean(r["speed_m_s"] for r in rc if r[xkey] == k) for k in xs], "o-", label=_label(c))
    ax.set_xlabel("friction contrast" if xkey == "friction_contrast" else "liner friction coefficient μ")
    ax.set_ylabel("mean speed (cm/s)")
    ax.grid(alpha=0.3)
    _legend(ax)
    note = "" if xkey == "friction_contrast" else "x axis: liner friction (no friction_contrast column)"
    return _save(fig, path, name, note)


def fig_slip_vs_imbalance(rows: Sequence[Mapping[str, Any]], path: str | Path) -> FigureResult:
    """Fig. 4b: slip events per metre against pressure imbalance, with fitted slopes."""
    name = "slip_vs_imbalance"
    rows = _has(rows, "pressure_imbalance", "slip_events_per_m")
    if not rows:
        return _skip(name, "no rows with pressure imbalance and slip density")
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    slopes = []
    for j, c in enumerate(_controllers(rows)):
        x = np.array([as_float(r["pressure_imbalance"]) for r in rows if r["controller"] == c])
        y = np.array([as_float(r["slip_events_per_m"]) for r in rows if r["controller"] == c])
        slope, icpt, _ = fit_slope(x, y)
        lab = _label(c) + (f" (slope {slope:.2f})" if math.isfinite(slope) else "")
        ax.scatter(x, y, s=10, alpha=0.5, color=f"C{j}", label=lab)
        if math.isfinite(slope):
            xx = np.linspace(x.min(), x.max(), 2)
            ax.plot(xx, slope * xx + icpt, color=f"C{j}")
            slopes.append(f"{c}: {slope:.3f}")
    ax.set_xlabel("pressure imbalance (1 − contact balance)")
    ax.set_ylabel("slip events per metre")
    ax.grid(alpha=0.3)
    _legend(ax)
    return _save(fig, path, name, "fitted slopes (events/m per unit imbalance): " + ", ".join(slopes))


# ---------------------------------------------------------------------------------------
# Fig. 5
# ---------------------------------------------------------------------------------------
def fig_gait_quality_radar(rows: Sequence[Mapping[str, Any]], path: str | Path) -> FigureResult:
    """Fig. 5a: mean of the six normalised gait-quality indicators per controller (radar)."""
    name = "gait_quality_radar"
    keys = [k for k in GAIT_QUALITY_KEYS if _has(rows, k)]
    if len(keys) < 3:
        return _skip(name, f"fewer than 3 gait-quality indicators present (have {keys})")
    missing = [k for k in GAIT_QUALITY_KEYS if k not in keys]
    ang = np.linspace(0, 2 * np.pi, len(keys), endpoint=False)
    fig = Figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="polar")
    for c in _controllers(rows):
        v = [_mean(r.get(k) for r in rows if r["controller"] == c) for k in keys]
        v = np.nan_to_num(np.asarray(v), nan=0.0)
        ax.plot(np.r_[ang, ang[:1]], np.r_[v, v[:1]], label=_label(c))
        ax.fill(np.r_[ang, ang[:1]], np.r_[v, v[:1]], alpha=0.08)
    ax.set_xticks(ang, [k.replace("_", "\n") for k in keys], fontsize=7)
    ax.set_ylim(0, 1)
    ax.legend(fontsize=6, loc="lower left", bbox_to_anchor=(-0.15, -0.15))
    return _save(fig, path, name, f"missing indicators: {missing}" if missing else "")


def fig_cost_by_fixture(rows: Sequence[Mapping[str, Any]], path: str | Path) -> FigureResult:
    """Fig. 5b: normalised transport cost of successful traversals, per fixture."""
    name = "cost_by_fixture"
    rows = [r for r in _has(rows, "fixture", "cost") if as_float(r.get("success")) == 1.0]
    if not rows:
        return _skip(name, "no successful traversals with a cost")
    fixtures, ctrls = _levels(rows, "fixture"), _controllers(rows)
    fig = Figure(figsize=(7, 4))
    ax = fig.subplots()
    _grouped_bars(ax, fixtures, ctrls,
                  lambda c, g: _mean(r["cost"] for r in rows if r["controller"] == c and r["fixture"] == g))
    ax.set_ylabel("normalised transport cost")
    _legend(ax)
    ax.grid(alpha=0.3, axis="y")
    return _save(fig, path, name)


# ---------------------------------------------------------------------------------------
# Fig. 7, 8
# ---------------------------------------------------------------------------------------
def fig_ablation_success(rows: Sequence[Mapping[str, Any]], path: str | Path, *,
                         controllers: Sequence[str] | None = None) -> FigureResult:
    """Fig. 7a: success (%) with bootstrap 95% CI of the operator and its ablations.

    Args:
        controllers: controllers to show; default: those whose canonical name starts
            with ``gano`` (all controllers if fewer than two).
    """
    name = "ablation_success"
    rows = _has(rows, "success")
    if not rows:
        return _skip(name, "no rows with success")
    allc = _controllers(rows)
    if controllers is None:
        ctrls = [c for c in allc if canonical_controller(c).startswith("gano")]
        note = "" if len(ctrls) >= 2 else "fewer than two operator variants: showing all controllers"
        ctrls = ctrls if len(ctrls) >= 2 else allc
    else:
        ctrls = [c for c in controllers if c in allc]
        absent = [c for c in controllers if c not in allc]
        note = f"absent controllers skipped: {absent}" if absent else ""
        if not ctrls:
            return _skip(name, f"none of {list(controllers)} in the rows")
    stats = [bootstrap_mean_ci([r["success"] for r in rows if r["controller"] == c], n_boot=1000) for c in ctrls]
    means = np.array([100 * s[0] for s in stats])
    err = np.array([[100 * (s[0] - s[1]) for s in stats], [100 * (s[2] - s[0]) for s in stats]])
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    ax.bar(range(len(ctrls)), means, yerr=err, capsize=3, color=[f"C{i}" for i in range(len(ctrls))])
    ax.set_xticks(range(len(ctrls)), [_label(c).replace(" ", "\n", 1) for c in ctrls], fontsize=7)
    ax.set_ylabel("traversal success (%)")
    ax.set_ylim(0, 105)
    ax.grid(alpha=0.3, axis="y")
    return _save(fig, path, name, note)


def fig_success_heatmap(rows: Sequence[Mapping[str, Any]], path: str | Path, *, controller: str | None = None,
                        passable: Mapping[tuple, bool] | None = None) -> FigureResult:
    """Fig. 8a: success (%) over clearance × friction for one controller (default: the operator).

    With ``passable`` each cell also shows the reachable ceiling (the share of its
    scenarios the privileged search passes) below the controller's success.
    """
    name = "success_heatmap"
    rows = _has(rows, "clearance", "friction", "success")
    if not rows:
        return _skip(name, "no rows with clearance, friction and success")
    ctrls = _controllers(rows)
    if controller is None:
        gano = [c for c in ctrls if canonical_controller(c) == "gano"]
        controller = gano[0] if gano else ctrls[0]
    rc = [r for r in rows if r["controller"] == controller]
    if not rc:
        return _skip(name, f"controller {controller!r} not in the rows")
    ks, mus = _levels(rc, "clearance"), _levels(rc, "friction")
    grid = np.full((len(mus), len(ks)), np.nan)
    for i, mu in enumerate(mus):
        for j, k in enumerate(ks):
            grid[i, j] = 100 * _mean(r["success"] for r in rc if r["clearance"] == k and r["friction"] == mu)
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    im = ax.imshow(grid, origin="lower", vmin=0, vmax=100, cmap="viridis", aspect="auto")
    for i in range(len(mus)):
        for j in range(len(ks)):
            if math.isfinite(grid[i, j]):
                txt = f"{grid[i, j]:.0f}"
                if passable:
                    ceil = _passable_share(rc, passable, lambda r, k=ks[j], m=mus[i]: r["clearance"] == k
                                           and r["friction"] == m)
                    txt += f"\n({ceil:.0f})" if math.isfinite(ceil) else ""
                ax.text(j, i, txt, ha="center", va="center", fontsize=6, color="w" if grid[i, j] < 60 else "k")
    ax.set_xticks(range(len(ks)), [f"{k:g}" for k in ks])
    ax.set_yticks(range(len(mus)), [f"{m:g}" for m in mus])
    ax.set_xlabel("clearance ratio κ")
    ax.set_ylabel("friction μ")
    ax.set_title(_label(controller) + (" — (ceiling: passable share %)" if passable else ""), fontsize=9)
    fig.colorbar(im, ax=ax, label="success (%)")
    return _save(fig, path, name)


def _disturbance_of(r: Mapping[str, Any]) -> str | None:
    d = r.get("disturbance_kind") or r.get("disturbance")
    return str(d) if d else None


def fig_recovery_distance(rows: Sequence[Mapping[str, Any]], path: str | Path) -> FigureResult:
    """Fig. 8b: mean recovery distance (m) after each disturbance kind, per controller."""
    name = "recovery_distance"
    rows = [r for r in _has(rows, "recovery_distance_m") if _disturbance_of(r)]
    if not rows:
        return _skip(name, "no rows with a disturbance and a recovery distance")
    kinds = sorted({_disturbance_of(r) for r in rows})
    ctrls = _controllers(rows)
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    _grouped_bars(ax, kinds, ctrls, lambda c, g: _mean(
        r["recovery_distance_m"] for r in rows if r["controller"] == c and _disturbance_of(r) == g))
    ax.set_ylabel("recovery distance (m)")
    _legend(ax)
    ax.grid(alpha=0.3, axis="y")
    return _save(fig, path, name)


# ---------------------------------------------------------------------------------------
# Fig. 9
# ---------------------------------------------------------------------------------------
def fig_endpoint_error(rows: Sequence[Mapping[str, Any]], path: str | Path) -> FigureResult:
    """Fig. 9a: mean endpoint error (cm) per fixture; error bars: spread (std) of the
    signed exit offset across repeats."""
    name = "endpoint_error"
    rows = _has(rows, "fixture", "endpoint_error_m")
    if not rows:
        return _skip(name, "no successful rows with an endpoint error")
    fixtures, ctrls = _levels(rows, "fixture"), _controllers(rows)

    def sel(c, g):
        return [r for r in rows if r["controller"] == c and r["fixture"] == g]

    def spread(c, g):
        x = [as_float(r.get("endpoint_lat_m")) for r in sel(c, g)]
        x = [v for v in x if math.isfinite(v)]
        return 100 * float(np.std(x)) if len(x) > 1 else 0.0

    fig = Figure(figsize=(7, 4))
    ax = fig.subplots()
    _grouped_bars(ax, fixtures, ctrls, lambda c, g: 100 * _mean(r["endpoint_error_m"] for r in sel(c, g)), spread)
    ax.set_ylabel("endpoint error (cm)")
    _legend(ax)
    ax.grid(alpha=0.3, axis="y")
    return _save(fig, path, name)


def fig_pressure_by_region(rows: Sequence[Mapping[str, Any]], path: str | Path) -> FigureResult:
    """Fig. 9b: pressure concentration index of the head, middle and tail thirds."""
    name = "pressure_by_region"
    regions = ("head", "middle", "tail")
    keys = [f"pressure_conc_{g}" for g in regions]
    rows = _has(rows, *keys)
    if not rows:
        return _skip(name, "no rows with pressure concentration")
    ctrls = _controllers(rows)
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    _grouped_bars(ax, list(regions), ctrls,
                  lambda c, g: _mean(r[f"pressure_conc_{g}"] for r in rows if r["controller"] == c))
    ax.set_ylabel("pressure concentration (peak load / safe load)")
    _legend(ax)
    ax.grid(alpha=0.3, axis="y")
    return _save(fig, path, name)


def fig_timing_components(rows: Sequence[Mapping[str, Any]], path: str | Path) -> FigureResult:
    """Fig. 9c: mean control-step time per controller, stacked by component
    (``timing_<name>_ms`` columns; the whole step if no component is logged)."""
    name = "timing_components"
    comps = sorted({k for r in rows for k in r if k.startswith("timing_") and k.endswith("_ms")})
    comps = [k for k in comps if _has(rows, k)]
    note = ""
    if not comps:
        if not _has(rows, "latency_mean_ms"):
            return _skip(name, "no timing columns")
        comps, note = ["latency_mean_ms"], "no per-component timings: whole step shown"
    ctrls = _controllers(_has(rows, comps[0]) or rows)
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    bottom = np.zeros(len(ctrls))
    for k in comps:
        v = np.nan_to_num([_mean(r.get(k) for r in rows if r["controller"] == c) for c in ctrls])
        ax.bar(range(len(ctrls)), v, bottom=bottom, label=k.removeprefix("timing_").removesuffix("_ms"))
        bottom += v
    if comps != ["latency_mean_ms"]:
        # the part of the whole step the components do not account for
        total = np.array([_mean(r.get("latency_mean_ms") for r in rows if r["controller"] == c) for c in ctrls])
        rest = np.where(np.isfinite(total), np.clip(total - bottom, 0.0, None), 0.0)
        if np.any(rest > 0):
            ax.bar(range(len(ctrls)), rest, bottom=bottom, label="other", color="0.7")
    ax.axhline(_DEADLINE_MS, color="k", ls="--", lw=1, label="80 Hz deadline")
    ax.set_xticks(range(len(ctrls)), [_label(c).replace(" ", "\n", 1) for c in ctrls], fontsize=7)
    ax.set_ylabel("time per control step (ms)")
    _legend(ax)
    return _save(fig, path, name, note)


def fig_failure_modes(rows: Sequence[Mapping[str, Any]], path: str | Path) -> FigureResult:
    """Fig. 9d: composition of failures by mode (share of each controller's failures)."""
    name = "failure_modes"
    fails = [r for r in rows if as_float(r.get("success")) == 0.0 and r.get("failure_mode")]
    if not fails:
        return _skip(name, "no failed traversals")
    ctrls = _controllers(fails)
    modes = list(FAILURE_MODES) + sorted({r["failure_mode"] for r in fails} - set(FAILURE_MODES))
    counts = {c: defaultdict(int) for c in ctrls}
    for r in fails:
        counts[r["controller"]][r["failure_mode"]] += 1
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    bottom = np.zeros(len(ctrls))
    for m in modes:
        share = np.array([100 * counts[c][m] / max(sum(counts[c].values()), 1) for c in ctrls])
        ax.bar(range(len(ctrls)), share, bottom=bottom, label=m)
        bottom += share
    ax.set_xticks(range(len(ctrls)), [f"{_label(c)}\n(n={sum(counts[c].values())})".replace(" ", "\n", 1)
                                      for c in ctrls], fontsize=7)
    ax.set_ylabel("share of failures (%)")
    _legend(ax, pct=True)
    return _save(fig, path, name)


def fig_speed_vs_physical_limit(rows: Sequence[Mapping[str, Any]], path: str | Path,
                                limits: Sequence[Mapping[str, Any]] | None) -> FigureResult:
    """Speed as a fraction of the physical-limit reference speed, per clearance κ.

    Args:
        limits: ``physical_limit`` rows (fixture, clearance, best_speed m/s); each
            traversal's speed is divided by the limit of its fixture and clearance.
    """
    name = "speed_vs_physical_limit"
    if not limits:
        return _skip(name, "no physical_limit table in the store")
    ref = {(str(d["fixture"]), round(float(d["clearance"]), 6)): float(d["best_speed"]) for d in limits}
    rows = [r for r in _has(rows, "fixture", "clearance", "speed_m_s")
            if (str(r["fixture"]), round(float(r["clearance"]), 6)) in ref]
    if not rows:
        return _skip(name, "no traversal matches a physical-limit (fixture, clearance)")
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    for c in _controllers(rows):
        rc = [r for r in rows if r["controller"] == c]
        ks = _levels(rc, "clearance")
        frac = [_mean(as_float(r["speed_m_s"]) / ref[(str(r["fixture"]), round(float(r["clearance"]), 6))]
                      for r in rc if r["clearance"] == k) for k in ks]
        ax.plot(ks, frac, "o-", label=_label(c))
    ax.axhline(1.0, color="k", ls="--", lw=1)
    ax.set_xlabel("clearance ratio κ")
    ax.set_ylabel("speed / physical-limit speed")
    ax.grid(alpha=0.3)
    _legend(ax)
    return _save(fig, path, name)


# ---------------------------------------------------------------------------------------
# array figures (Fig. 6)
# ---------------------------------------------------------------------------------------
def plot_correction_contour(t: np.ndarray, s: np.ndarray, amp_corr: np.ndarray, path: str | Path) -> FigureResult:
    """Fig. 6a: body-time contour of the amplitude correction.

    Args:
        t: (T,) time (s).
        s: (ns,) body coordinate of each column (0 head, 1 tail).
        amp_corr: (T, ns) applied amplitude correction.
        path: PNG path.
    """
    t, s, a = np.asarray(t, float), np.asarray(s, float), np.asarray(amp_corr, float)
    if a.shape != (t.size, s.size):
        raise ValueError(f"amp_corr must have shape (len(t), len(s)) = ({t.size}, {s.size}), got {a.shape}")
    fig = Figure(figsize=(7, 3.5))
    ax = fig.subplots()
    lim = float(np.nanmax(np.abs(a))) or 1.0
    cs = ax.contourf(t, s, a.T, levels=21, cmap="RdBu_r", vmin=-lim, vmax=lim)
    fig.colorbar(cs, ax=ax, label="amplitude correction ΔA")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("body coordinate s (0 = head)")
    ax.invert_yaxis()
    return _save(fig, path, "correction_contour")


def plot_residuals(residuals: np.ndarray, phase: np.ndarray, contact_state: Sequence[Any], path: str | Path) -> FigureResult:
    """Fig. 6b: distribution of predicted − measured pressure change, by contact state,
    and against gait phase.

    Args:
        residuals: (N,) residuals (N).
        phase: (N,) gait phase of each sample (rad).
        contact_state: (N,) label of each sample's contact state.
        path: PNG path.
    """
    r, ph = np.asarray(residuals, float).ravel(), np.asarray(phase, float).ravel()
    cs = np.asarray(contact_state).ravel()
    if not (r.size == ph.size == cs.size):
        raise ValueError(f"residuals, phase and contact_state must have equal lengths, got {r.size}, {ph.size}, {cs.size}")
    fig = Figure(figsize=(8, 3.5))
    ax1, ax2 = fig.subplots(1, 2)
    states = sorted(set(cs.tolist()), key=str)
    ok = np.isfinite(r)
    bins = np.histogram_bin_edges(r[ok], bins=40) if ok.any() else 10
    for j, st in enumerate(states):
        m = (cs == st) & ok
        ax1.hist(r[m], bins=bins, alpha=0.5, label=f"{st} (n={int(m.sum())})", color=f"C{j}")
        ax2.scatter(np.mod(ph[m], 2 * np.pi), r[m], s=4, alpha=0.4, color=f"C{j}")
    ax1.set_xlabel("residual (N)")
    ax1.set_ylabel("count")
    ax1.legend(fontsize=7, title="contact state", title_fontsize=7)
    ax2.set_xlabel("gait phase (rad)")
    ax2.set_ylabel("residual (N)")
    ax2.axhline(0, color="k", lw=0.8)
    return _save(fig, path, "residuals")


# ---------------------------------------------------------------------------------------
def make_all_figures(rows: Sequence[Mapping[str, Any]], out_dir: str | Path, *,
                     physical_limits: Sequence[Mapping[str, Any]] | None = None,
                     heatmap_controller: str | None = None,
                     passable: Mapping[tuple, bool] | None = None) -> list[FigureResult]:
    """Draw every row-based figure into ``out_dir`` (``<name>.png``).

    A figure that fails is reported in its note (``failed: ...``) so one bad column
    does not lose the rest of the report.
    """
    out_dir = Path(out_dir)
    jobs: list[tuple[str, Callable[[Path], FigureResult]]] = [
        ("success_vs_clearance", lambda p: fig_success_vs_clearance(rows, p, passable=passable)),
        ("completion_time_by_fixture", lambda p: fig_completion_time_by_fixture(rows, p)),
        ("speed_vs_friction", lambda p: fig_speed_vs_friction(rows, p)),
        ("slip_vs_imbalance", lambda p: fig_slip_vs_imbalance(rows, p)),
        ("gait_quality_radar", lambda p: fig_gait_quality_radar(rows, p)),
        ("cost_by_fixture", lambda p: fig_cost_by_fixture(rows, p)),
        ("ablation_success", lambda p: fig_ablation_success(rows, p)),
        ("success_heatmap", lambda p: fig_success_heatmap(rows, p, controller=heatmap_controller,
                                                          passable=passable)),
        ("recovery_distance", lambda p: fig_recovery_distance(rows, p)),
        ("endpoint_error", lambda p: fig_endpoint_error(rows, p)),
        ("pressure_by_region", lambda p: fig_pressure_by_region(rows, p)),
        ("timing_components", lambda p: fig_timing_components(rows, p)),
        ("failure_modes", lambda p: fig_failure_modes(rows, p)),
        ("speed_vs_physical_limit", lambda p: fig_speed_vs_physical_limit(rows, p, physical_limits)),
    ]
    out = []
    for name, job in jobs:
        try:
            out.append(job(out_dir / f"{name}.png"))
        except Exception as exc:  # noqa: BLE001 - keep the report going, say what broke
            out.append(FigureResult(name, None, f"failed: {type(exc).__name__}: {exc}"))
    return out
