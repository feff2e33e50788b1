"""Report on a synthetic store: files exist, Table 1 matches a hand computation, figures degrade."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from snakeop.analysis import figures as F
from snakeop.analysis.report import PAPER_TABLE1, label_acceptance, paired_table, table1, write_report
from snakeop.analysis.store import ResultsStore, TrialRecord
from snakeop.core.spec import SnakeSpec
from snakeop.operator.dataset import DatasetWriter, target_field_schema

FIXTURES = ("straight", "elbow", "rubble", "tray")
CLEAR = (1.05, 1.10, 1.40)
FRIC = (0.24, 0.45)
# controller -> (success probability, speed m/s, cost)
CTRL = {"fixed": (0.6, 0.03, 0.5), "impedance": (0.75, 0.035, 0.4), "gano": (0.9, 0.045, 0.3), "mpc": (0.95, 0.05, 0.3)}


def _metrics(rng, ctrl, fixture, clearance):
    p, v, c = CTRL[ctrl]
    ok = rng.random() < p
    m = {
        "success": 1.0 if ok else 0.0,
        "failure_mode": "" if ok else str(rng.choice(["jam", "low_traction", "current_limit_abort"])),
        "speed_m_s": float(v * rng.uniform(0.5, 1.5) * (1.0 if ok else 0.3)),
        "completion_time_s": float(rng.uniform(20, 40)) if ok else math.nan,
        "cost": float(c * rng.uniform(0.8, 1.2)) if ok else (float(c * 3) if rng.random() < 0.5 else math.nan),
        "slip_events_per_m": float(rng.uniform(0, 0.5)),
        "pressure_imbalance": float(rng.uniform(0, 0.6)),
        "current_limit_any": float(rng.random() < 0.2),
        "latency_mean_ms": float({"fixed": 1.0, "impedance": 2.0, "gano": 5.0, "mpc": 11.0}[ctrl] + rng.uniform(0, 0.5)),
        "latency_p99_ms": 12.0,
        "endpoint_error_m": float(rng.uniform(0.02, 0.1)) if ok else math.nan,
        "endpoint_lat_m": float(rng.uniform(-0.1, 0.1)) if ok else math.nan,
        "recovery_distance_m": float(rng.uniform(0.2, 0.8)),
        "disturbance_kind": "yaw_impulse" if rng.random() < 0.5 else "load_push",
        "pressure_conc_head": 0.3, "pressure_conc_middle": 0.2, "pressure_conc_tail": 0.1,
        "timing_fields_ms": 1.0, "timing_inference_ms": 2.0,
    }
    for k in ("wave_coherence", "contact_balance", "phase_smoothness", "disturbance_recovery", "load_margin", "slip_free"):
        m[k] = float(rng.uniform(0.5, 1.0))
    return m


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = tmp_path_factory.mktemp("rep") / "res.sqlite"
    rng = np.random.default_rng(0)
    recs = []
    for fx in FIXTURES:
        for k in CLEAR:
            for mu in FRIC:
                sid = f"{fx}-k{k}-mu{mu}"
                for seed in range(2):
                    for c in CTRL:
                        recs.append(TrialRecord(
                            campaign="main", controller=c, scenario_id=sid, seed=seed,
                            scenario=dict(fixture=fx, clearance=k, friction=mu, width_m=0.06 * k, payload_kg=0.0,
                                          sensor_condition="nominal" if seed == 0 else "noisy"),
                            metrics=_metrics(rng, c, fx, k), code_version="test", mjcf_hash="h"))
    with ResultsStore(path) as st:
        st.insert_many(recs)
    return path


def _hand_table(rows):
    out = {}
    for c in CTRL:
        rc = [r for r in rows if r["controller"] == c]
        rs = [r for r in rc if r["success"] == 1.0]
        out[c] = dict(
            n=len(rc),
            success_pct=100 * sum(r["success"] for r in rc) / len(rc),
            speed_cm_s=100 * sum(r["speed_m_s"] for r in rc) / len(rc),
            cost=sum(r["cost"] for r in rs) / len(rs),
            slip_per_m=sum(r["slip_events_per_m"] for r in rs) / len(rs),
            latency_ms=sum(r["latency_mean_ms"] for r in rc) / len(rc),
        )
    return out


def test_report_files_and_table_values(store, tmp_path):
    res = write_report(store, tmp_path / "out", n_boot=300)
    assert res.report_md.exists() and res.table_md.exists() and res.table_csv.exists()
    with ResultsStore(store) as st:
        rows = st.rows()
    hand = _hand_table(rows)
    with res.table_csv.open() as fh:
        got = {r["controller"]: r for r in csv.DictReader(fh)}
    assert list(got) == ["fixed", "impedance", "gano", "mpc"]  # paper order, then the others
    for c, h in hand.items():
        assert int(got[c]["n"]) == h["n"] == len(FIXTURES) * len(CLEAR) * len(FRIC) * 2
        for col, v in h.items():
            if col == "n":
                continue
            assert float(got[c][col]) == pytest.approx(v, rel=1e-12), (c, col)
            assert float(got[c][f"{col}_lo"]) <= v <= float(got[c][f"{col}_hi"])
    assert float(got["gano"]["paper_success_pct"]) == PAPER_TABLE1["gano"]["success_pct"]
    assert got["mpc"]["paper_success_pct"] == ""

    md = res.report_md.read_text()
    assert "Table 1" in md and "Where Proposed neural operator loses" in md
    assert "Recurrent policy (paper only)" in md  # the paper row without our data
    assert f"{hand['gano']['success_pct']:.1f}" in res.table_md.read_text()

    fails = [r for r in rows if r["controller"] == "fixed" and r["success"] == 0.0]
    share = 100 * sum(r["failure_mode"] == "jam" for r in fails) / len(fails)
    assert f"| jam share of failures (%) | Fixed serpenoid (tuned nominal) | {share:.2f} | 24.1 |" in md
    k110 = [r["success"] for r in rows if r["controller"] == "gano" and r["clearance"] == 1.10]
    assert f"| success at κ = 1.10 (%) | Proposed neural operator | {100 * np.mean(k110):.2f} | 91.7 |" in md
    assert "| runs with a current-limit trigger (%) | Recurrent policy | – | 9.8 |" in md

    made = {f.name: f for f in res.figures}
    expect = {"success_vs_clearance", "completion_time_by_fixture", "speed_vs_friction", "slip_vs_imbalance",
              "gait_quality_radar", "cost_by_fixture", "ablation_success", "success_heatmap", "recovery_distance",
              "endpoint_error", "pressure_by_region", "timing_components", "failure_modes"}
    for name in expect:
        assert made[name].path is not None and made[name].path.stat().st_size > 1000, (name, made[name].note)
        assert f"figures/{name}.png" in md
    assert made["speed_vs_physical_limit"].path is None and "physical_limit" in made["speed_vs_physical_limit"].note
    assert not any(f.note.startswith("failed") for f in res.figures)


def test_physical_limit_figure_and_slope_note(store, tmp_path):
    with ResultsStore(store) as st:
        for fx in FIXTURES:
            for k in CLEAR:
                st.set_physical_limit(fx, k, 0.06)
        rows = st.rows()
        limits = st.physical_limits()
    r = F.fig_speed_vs_physical_limit(rows, tmp_path / "pl.png", limits)
    assert r.path is not None and r.path.exists()
    s = F.fig_slip_vs_imbalance(rows, tmp_path / "slip.png")
    from snakeop.analysis.stats import fit_slope

    g = [x for x in rows if x["controller"] == "gano"]
    slope = fit_slope([x["pressure_imbalance"] for x in g], [x["slip_events_per_m"] for x in g])[0]
    assert f"gano: {slope:.3f}" in s.note


def test_figures_degrade_gracefully(tmp_path):
    rows = [dict(controller="fixed", scenario_id="a", seed=0, success=1.0)]
    out = F.make_all_figures(rows, tmp_path)
    by = {f.name: f for f in out}
    assert by["ablation_success"].path is not None  # only success is needed
    assert by["completion_time_by_fixture"].path is None and by["completion_time_by_fixture"].note.startswith("skipped")
    assert by["gait_quality_radar"].path is None
    assert not any(f.note.startswith("failed") for f in out)


def test_table1_ignores_nan_costs_and_orders_aliases():
    rows = [
        dict(controller="fixed_serpenoid", scenario_id="a", seed=0, success=1.0, speed_m_s=0.02, cost=0.4,
             slip_events_per_m=0.1, latency_mean_ms=1.0),
        dict(controller="fixed_serpenoid", scenario_id="b", seed=0, success=0.0, speed_m_s=0.0, cost=math.nan,
             slip_events_per_m=math.nan, latency_mean_ms=3.0),
        dict(controller="GANO", scenario_id="a", seed=0, success=1.0, speed_m_s=0.05, cost=0.2,
             slip_events_per_m=0.0, latency_mean_ms=5.0),
    ]
    tab = table1(rows, n_boot=50)
    assert [d["controller"] for d in tab] == ["fixed_serpenoid", "GANO"]
    fx = tab[0]
    assert fx["success_pct"] == 50.0 and fx["speed_cm_s"] == pytest.approx(1.0)
    assert fx["cost"] == 0.4 and fx["latency_ms"] == 2.0 and fx["paper_cost"] == 0.51
    assert tab[1]["paper_success_pct"] == 94.8


def test_array_figures(tmp_path):
    t = np.linspace(0, 10, 200)
    s = np.linspace(0, 1, 15)
    a = 0.1 * np.sin(t[:, None]) * s[None, :]
    assert F.plot_correction_contour(t, s, a, tmp_path / "c.png").path.exists()
    with pytest.raises(ValueError, match="amp_corr"):
        F.plot_correction_contour(t, s, a.T, tmp_path / "bad.png")
    rng = np.random.default_rng(0)
    r = rng.normal(size=500)
    assert F.plot_residuals(r, rng.uniform(0, 6.3, 500), rng.choice(["free", "wall"], 500), tmp_path / "r.png").path.exists()
    with pytest.raises(ValueError, match="equal lengths"):
        F.plot_residuals(r, r[:10], r, tmp_path / "x.png")


def test_write_report_errors(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        write_report(tmp_path / "nope.sqlite", tmp_path / "o")
    ResultsStore(tmp_path / "empty.sqlite").close()
    with pytest.raises(ValueError, match="no traversals"):
        write_report(tmp_path / "empty.sqlite", tmp_path / "o")


def test_where_focus_loses_lists_competitor_cells_only(tmp_path):
    recs = []
    for i in range(8):
        fx = "elbow" if i < 4 else "straight"
        win_fixed = fx == "elbow"  # the operator loses every elbow pair to the fixed gait
        for c, ok in (("fixed", win_fixed), ("gano", not win_fixed), ("mpc_privileged", True)):
            recs.append(TrialRecord(campaign="m", controller=c, scenario_id=f"s{i}", seed=0, scenario={"fixture": fx},
                                    metrics={"success": float(ok), "speed_m_s": 0.04 if ok else 0.01},
                                    code_version="t"))
    with ResultsStore(tmp_path / "w.sqlite") as st:
        st.insert_many(recs)
    md = write_report(tmp_path / "w.sqlite", tmp_path / "o", n_boot=200).report_md.read_text()
    loses = md.split("## Where Proposed neural operator loses")[1].split("\n## ")[0]
    assert "| fixture | elbow | Fixed serpenoid (tuned nominal) | success | -100.0 pp [-100.0, -100.0] * | 4 |" in loses
    # speed, absolute cm/s: 0.01 - 0.04 m/s in the elbow pairs
    assert "| fixture | elbow | Fixed serpenoid (tuned nominal) | speed_m_s | -3 [-3, -3] cm/s * | 4 |" in loses
    table = [ln for ln in loses.splitlines() if ln.startswith("| fixture |")]
    assert len(table) == 2 and all(ln.split("|")[5].strip().startswith("-") for ln in table)
    assert "straight" not in loses and "MPC" not in loses
    assert "| Privileged MPC (reference) | 8 |" in md  # still compared in the paired table


def test_end_to_end_from_logs(tmp_path):
    """summarise() rows stored and reported: the report reads the keys the metrics write."""
    import sys

    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
    from test_metrics import full_log, make_meta

    from snakeop.analysis.metrics import summarise

    with ResultsStore(tmp_path / "e.sqlite") as st:
        for c, v in (("fixed", 0.03), ("gano", 0.05)):
            for seed in range(2):
                row = summarise(full_log(duration_s=40.0, v=v), make_meta(disturbances=[{"kind": "load_push", "start_s": 5.0}]))
                st.insert(TrialRecord(campaign="e", controller=c, scenario_id="straight-1.4", seed=seed,
                                      scenario={"fixture": "straight", "clearance": 1.4, "friction": 0.45},
                                      metrics=row, code_version="t"))
    res = write_report(tmp_path / "e.sqlite", tmp_path / "o", n_boot=100)
    tab = {d["controller"]: d for d in res.table}
    assert tab["gano"]["speed_cm_s"] == pytest.approx(5.0) and tab["fixed"]["speed_cm_s"] == pytest.approx(3.0)
    assert tab["gano"]["cost"] == pytest.approx(5.0 * 20 / (4.8 * 9.81))
    made = {f.name: f for f in res.figures}
    for name in ("success_vs_clearance", "gait_quality_radar", "pressure_by_region", "timing_components",
                 "endpoint_error", "recovery_distance"):
        assert made[name].path is not None, (name, made[name].note)


def test_cli_main(store, tmp_path, capsys):
    from snakeop.analysis.report import main

    assert main([str(store), str(tmp_path / "cli"), "--n-boot", "50", "--no-paper"]) == 0
    assert (tmp_path / "cli" / "report.md").exists()
    assert "paper" not in (tmp_path / "cli" / "table1.md").read_text()


def test_paired_speed_against_a_backing_up_baseline_is_an_absolute_difference(tmp_path):
    # the fixed gait backs up in every pair (speed -0.01 m/s): a "relative change" of the
    # operator's +0.03 m/s would be -400 %; the report must give +0.04 m/s instead
    recs = []
    for i in range(6):
        for c, v in (("fixed", -0.01), ("gano", 0.03)):
            recs.append(TrialRecord(campaign="m", controller=c, scenario_id=f"s{i}", seed=0,
                                    scenario={"fixture": "straight"},
                                    metrics={"success": 0.0, "speed_m_s": v}, code_version="t"))
    with ResultsStore(tmp_path / "b.sqlite") as st:
        st.insert_many(recs)
    md = write_report(tmp_path / "b.sqlite", tmp_path / "o", n_boot=100).report_md.read_text()
    paired = md.split("## Paired comparisons")[1].split("\n## ")[0]
    row = [ln for ln in paired.splitlines() if ln.startswith("| Fixed serpenoid (tuned nominal) |")]
    assert len(row) == 1, paired
    # +4 cm/s in all 6 pairs; exact sign-flip p = 2/64, Holm over the 2 tests with pairs
    # (success: all differences 0, p = 1): max(2 * 2/64, 1) = 1 for success, 2 * 2/64 for speed
    assert "| +4 [+4, +4] (n=6, p_Holm=0.062) |" in row[0]
    assert "%" not in row[0] and "rel." not in row[0]


def _paired_store(tmp_path):
    # 6 pairs; the fixed gait succeeds in pairs 0 and 1 only; the operator in all
    recs = []
    for i in range(6):
        for c, m in (("fixed", dict(success=float(i < 2), speed_m_s=0.03, distance_m=0.5, cost=0.5,
                                    slip_events_per_m=0.0)),
                     ("gano", dict(success=1.0, speed_m_s=0.04, distance_m=0.8, cost=0.4, slip_events_per_m=0.1))):
            recs.append(TrialRecord(campaign="m", controller=c, scenario_id=f"s{i}", seed=0,
                                    scenario={"fixture": "straight"}, metrics=m, code_version="t"))
    with ResultsStore(tmp_path / "p.sqlite") as st:
        st.insert_many(recs)
    return tmp_path / "p.sqlite"


def test_paired_table_cells_carry_their_n_absolute_units_and_holm_adjusted_p(tmp_path):
    path = _paired_store(tmp_path)
    with ResultsStore(path, readonly=True) as st:
        rows = st.rows()
    tab = {d["metric"]: d for d in paired_table(rows, "gano", ["fixed"], n_boot=200)}
    # n: success, speed and progress over all 6 pairs; cost and slip over the 2 where both succeeded
    assert {k: d["n"] for k, d in tab.items()} == {"success": 6, "speed_m_s": 6, "distance_m": 6, "cost": 2,
                                                  "slip_events_per_m": 2}
    # exact sign-flip p-values by hand: success differences (0, 0, 1, 1, 1, 1): the 4 nonzero
    # ones must share a sign, 2 * 2^2 of 2^6 patterns; constant differences over 6 pairs:
    # 2/64; over 2 pairs: 2/4
    hand_p = {"success": 8 / 64, "speed_m_s": 2 / 64, "distance_m": 2 / 64, "cost": 0.5, "slip_events_per_m": 0.5}
    for k, p in hand_p.items():
        assert tab[k]["p"] == pytest.approx(p, abs=1e-12), k
    # Holm over the 5: sorted 1/32, 1/32, 1/8, 1/2, 1/2 times 5, 4, 3, 2, 1 -> 0.15625, 0.125,
    # 0.375, 1, 0.5, running max 0.15625, 0.15625, 0.375, 1, 1 (unadjusted, speed would pass 5%)
    hand_holm = {"speed_m_s": 0.15625, "distance_m": 0.15625, "success": 0.375, "cost": 1.0,
                 "slip_events_per_m": 1.0}
    for k, p in hand_holm.items():
        assert tab[k]["p_holm"] == pytest.approx(p, abs=1e-12), k
    md = write_report(path, tmp_path / "o", n_boot=200).report_md.read_text()
    paired = md.split("## Paired comparisons")[1].split("\n## ")[0]
    assert "Holm-adjusted over all 5 tests" in paired
    row = next(ln for ln in paired.splitlines() if ln.startswith("| Fixed serpenoid (tuned nominal) |"))
    cells = [c.strip() for c in row.strip("|").split("|")][1:]
    assert cells[0].startswith("+66.7 pp [") and cells[0].endswith("(n=6, p_Holm=0.38)")
    # speed: +1 cm/s in absolute units, and the relative change because the baseline is positive
    assert cells[1] == "+1 [+1, +1]; rel. +33.3% [+33.3, +33.3] (n=6, p_Holm=0.16)"
    assert cells[2] == "+30 [+30, +30] (n=6, p_Holm=0.16)"  # progress, cm
    assert cells[3] == "-20.0% [-20.0, -20.0] (n=2, p_Holm=1)"  # cost over both-succeeded pairs
    assert cells[4] == "+0.1 [+0.1, +0.1] (abs.) (n=2, p_Holm=1)"  # zero baseline: absolute
    assert "*" not in row
    # Table 1 cells carry their own n: cost and slip over the fixed gait's 2 successes
    t1 = md.split("## Table 1")[1].split("\n## ")[0]
    fixed = next(ln for ln in t1.splitlines() if ln.startswith("| Fixed serpenoid (tuned nominal) |"))
    # success and speed over all 6, cost and slip over 2, latency absent (n=0)
    assert fixed.count("(n=6)") == 2 and fixed.count("(n=2)") == 2 and fixed.count("(n=0)") == 1


def test_write_report_never_writes_its_store(tmp_path):
    path = _paired_store(tmp_path)
    before = path.read_bytes()
    listing = sorted(p.name for p in tmp_path.iterdir())
    write_report(path, tmp_path / "o", n_boot=50)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(listing + ["o"])  # no -wal, -shm or journal


def test_label_acceptance_counts_solves_and_windows_separately():
    # solve A accepted and followed: 5 windows; B and C rejected: 1 window each; D accepted,
    # not followed: 1 window. Windows: 6 of 8 accepted; labels: 2 of 4.
    solves = {"A": (True, 5), "B": (False, 1), "C": (False, 1), "D": (True, 1)}
    acc, obj, tim, u = [], [], [], []
    for j, (name, (ok, n_win)) in enumerate(solves.items()):
        for _ in range(n_win):
            acc.append(ok)
            obj.append(float(j))
            tim.append(0.5 + j)
            u.append(np.full((3, 4), j, np.float32))
    arrays = {"accepted": np.array(acc), "solver_objective": np.array(obj), "solver_time_s": np.array(tim),
              "target_u": np.array(u), "ctx_scene_hash": np.array([b"h"] * len(acc))}
    res = label_acceptance(arrays)
    assert res == {"n_windows": 8.0, "n_windows_accepted": 6.0, "window_acceptance": 0.75,
                   "n_labels": 4.0, "n_labels_accepted": 2.0, "label_acceptance": 0.5}
    # the same record in two chunks (episodes) is two labels
    two = label_acceptance(arrays, chunk=np.r_[np.zeros(5, int), np.ones(3, int)])
    assert two["n_labels"] == 4.0
    two = label_acceptance({k: np.concatenate([v, v]) for k, v in arrays.items()}, chunk=np.repeat([0, 1], 8))
    assert two["n_labels"] == 8.0 and two["n_labels_accepted"] == 4.0 and two["n_windows"] == 16.0
    # an explicit label id wins
    ids = label_acceptance({"accepted": np.array([True, True, False]), "label_id": np.array([7, 7, 8])})
    assert ids["n_labels"] == 2.0 and ids["label_acceptance"] == 0.5 and ids["window_acceptance"] == pytest.approx(2 / 3)
    with pytest.raises(ValueError, match="disagree"):
        label_acceptance({"accepted": np.array([True, False]), "label_id": np.array([1, 1])})
    with pytest.raises(ValueError, match="accepted"):
        label_acceptance({"label_id": np.array([1])})


def test_report_adds_dataset_acceptance_per_label_and_per_window(tmp_path):
    # chunk 0: solve A (accepted, followed: 3 windows), solve B (rejected, 1 window);
    # chunk 1: solve C (accepted, 2 windows) whose record equals A's: another episode,
    # another label. Labels: 2 of 3 accepted; windows: 5 of 6.
    spec = SnakeSpec()
    schema = target_field_schema(spec, window_ticks=3, s_grid=np.linspace(0, 1, 6), baseline_names=("a", "b"))

    def chunk(solves):
        n = sum(k for _, k, _ in solves)
        out = {}
        for f in schema.fields:
            dt = "S8" if f.dtype.startswith("S") else f.dtype
            out[f.name] = np.zeros((n, *f.shape), dtype=dt)
        i = 0
        for obj, k, ok in solves:
            out["solver_objective"][i:i + k] = obj
            out["target_u"][i:i + k] = obj
            out["accepted"][i:i + k] = ok
            i += k
        return out

    ds = tmp_path / "ds"
    with DatasetWriter(ds, schema=schema, spec=spec, config={}, code_version="t") as w:
        w.write_chunk(0, chunk([(1.0, 3, True), (2.0, 1, False)]))
        w.write_chunk(1, chunk([(1.0, 2, True)]))
    md = write_report(_paired_store(tmp_path), tmp_path / "o", n_boot=50, dataset=ds).report_md.read_text()
    sec = md.split("## Teacher labels")[1].split("\n## ")[0]
    assert "| labels (solves) | 2 | 3 | 66.7 |" in sec
    assert "| windows | 5 | 6 | 83.3 |" in sec


def test_report_compares_the_supervisor_share_within_outcome_strata(tmp_path):
    # gano jams in s0-s1 pushing (share 0.9) where the GRU jams lightly (0.3); both pass s2-s5,
    # gano with 0.05 against 0.15: over all pairs gano engages more, where both pass less
    recs = []
    for i in range(6):
        jam = i < 2
        for c, share in (("gano", 0.9 if jam else 0.05), ("recurrent", 0.3 if jam else 0.15)):
            recs.append(TrialRecord(campaign="m", controller=c, scenario_id=f"s{i}", seed=0,
                                    scenario={"fixture": "straight"},
                                    metrics={"success": float(not jam), "speed_m_s": 0.04, "supervisor_fraction": share},
                                    code_version="t"))
        recs.append(TrialRecord(campaign="m", controller="fixed", scenario_id=f"s{i}", seed=0,
                                scenario={"fixture": "straight"}, metrics={"success": 1.0, "speed_m_s": 0.04},
                                code_version="t"))
    with ResultsStore(tmp_path / "s.sqlite") as st:
        st.insert_many(recs)
    md = write_report(tmp_path / "s.sqlite", tmp_path / "o", n_boot=100).report_md.read_text()
    sec = md.split("## Supervisor share")[1].split("\n## ")[0]
    head = [ln for ln in sec.splitlines() if ln.startswith("| vs |")][0]
    assert head == "| vs | all pairs | both succeeded | both failed |"
    row = [ln for ln in sec.splitlines() if ln.startswith("| Recurrent")]
    assert len(row) == 1 and not [ln for ln in sec.splitlines() if ln.startswith("| Fixed")]  # records no share
    cells = [c.strip() for c in row[0].split("|")[2:-1]]
    # all: (2·0.9 + 4·0.05)/6 − (2·0.3 + 4·0.15)/6 = 0.333 − 0.2
    assert cells[0].startswith("0.333 vs 0.200: +0.133") and cells[0].endswith("(n=6)")
    assert cells[1] == "0.050 vs 0.150: -0.100 [-0.100, -0.100] (n=4)"
    assert cells[2] == "0.900 vs 0.300: +0.600 [+0.600, +0.600] (n=2)"


def test_a_figure_whose_labels_outgrow_its_margins_is_saved_whole_without_a_warning(tmp_path):
    """tight_layout cannot fit labels wider than the figure: the canvas grows instead."""
    import warnings

    import matplotlib.image as mpimg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(2.0, 2.0))
    ax = fig.add_subplot()
    ax.barh(range(3), [1, 2, 3])
    ax.set_yticks(range(3), ["a controller name far wider than the two-inch figure holds " * 2] * 3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = F._save(fig, tmp_path / "wide.png", "wide")
    h, w = mpimg.imread(res.path).shape[:2]
    assert w > 2.0 * F._DPI * 1.5  # grown to hold the labels
    fig2 = Figure(figsize=(2.0, 2.0))
    fig2.add_subplot().plot([0, 1])
    h2, w2 = mpimg.imread(F._save(fig2, tmp_path / "plain.png", "plain").path).shape[:2]
    assert (h2, w2) == (round(2.0 * F._DPI), round(2.0 * F._DPI))  # a figure that fits keeps its size
