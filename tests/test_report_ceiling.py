"""The report over passable cells: success and speed relative to each cell's ceiling."""

import json
import math

import pytest

from snakeop.analysis.ceiling import COLUMNS, CeilingRow, CeilingTable
from snakeop.analysis.report import ceiling_summary


def _cell(fixture, kappa, mu, passable, t_exit, length=1.0, limit=60.0):
    rec = {c: "" for c in COLUMNS}
    rec.update(cell_id=f"{fixture}/k{kappa}/mu{mu}/R-", fixture=fixture, clearance=kappa, friction=mu, length_m=length,
               time_limit_s=limit, status="ok", passable=passable, outcome="success" if passable else "jam",
               time_to_exit_s=t_exit if passable else math.nan, progress_m=length if passable else 0.1,
               jam_head_s=math.nan, screen_speed_m_s=0.0, amplitude_rad=0.3, phase_lag_rad=-1.5, frequency_hz=1.0,
               modulation=0.0, log_stiffness=2.0, steer_gain=0.0, population=8, iterations=2, horizon_s=6.0,
               n_screen=16, screen_sim_s=96.0, n_verify=2, verify_sim_s=60.0, wall_s=1.0, seed=0, code_version="x",
               note="")
    return CeilingRow.from_record(rec)


def _row(ctrl, fixture, kappa, mu, success, speed, limit=60.0, sid="s"):
    return {"controller": ctrl, "fixture": fixture, "clearance": kappa, "friction": mu, "bend_radius_m": math.nan,
            "success": float(success), "speed_m_s": speed, "scenario_id": sid, "seed": 0,
            "config": json.dumps({"loop": {"time_limit_s": limit}})}


def test_success_over_passable_cells_and_speed_fraction_by_hand():
    table = CeilingTable([_cell("straight", 1.4, 0.45, True, 20.0),      # ceiling speed 5 cm/s
                          _cell("straight", 1.05, 0.45, False, math.nan)])
    rows = [_row("a", "straight", 1.4, 0.45, 1, 0.04, sid="p1"), _row("a", "straight", 1.4, 0.45, 0, 0.01, sid="p2"),
            _row("a", "straight", 1.05, 0.45, 0, 0.0, sid="x"),              # impassable: excluded
            _row("a", "straight", 1.4, 0.45, 1, 0.05, limit=25.0, sid="q"),  # judged under another limit: excluded
            _row("a", "tray", 1.4, 0.45, 1, 0.05, sid="u")]                  # not in the table: excluded
    s = ceiling_summary(rows, table, n_boot=200)
    assert (s["n_rows"], s["n_matched"], s["n_passable"]) == (5, 3, 2)
    d = s["controllers"]["a"]
    assert d["n"] == 2 and d["success_pct"] == pytest.approx(50.0)
    assert d["speed_frac"] == pytest.approx((0.04 / 0.05 + 0.01 / 0.05) / 2)  # 0.5


def test_passable_flags_and_the_ceiling_share_drawn_on_the_figures(tmp_path):
    from snakeop.analysis.figures import _passable_share, fig_success_vs_clearance
    from snakeop.analysis.report import passable_flags

    table = CeilingTable([_cell("straight", 1.4, 0.45, True, 20.0), _cell("straight", 1.4, 0.24, False, math.nan)])
    rows = [_row("a", "straight", 1.4, 0.45, 1, 0.04, sid="p1"), _row("b", "straight", 1.4, 0.45, 0, 0.0, sid="p1"),
            _row("a", "straight", 1.4, 0.24, 0, 0.0, sid="x1"), _row("a", "straight", 1.4, 0.24, 0, 0.0, sid="x2"),
            _row("a", "straight", 1.4, 0.45, 1, 0.05, limit=25.0, sid="q")]
    flags = passable_flags(rows, table)
    assert flags == {("p1", 0): True, ("x1", 0): False, ("x2", 0): False}
    # one passable scenario of three distinct ones (each counted once, whatever the controllers)
    assert _passable_share(rows, flags, lambda r: True) == pytest.approx(100.0 / 3)
    res = fig_success_vs_clearance(rows, tmp_path / "s.png", passable=flags)
    assert res.path is not None and res.path.exists()


def test_the_report_says_how_the_ceiling_was_verified():
    from snakeop.analysis.report import _ceiling_lines

    rows = [_row("a", "straight", 1.4, 0.45, 1, 0.04, sid="p1")]
    cells = [_cell("straight", 1.4, 0.45, True, 20.0)]
    said = {flag: "\n".join(_ceiling_lines(rows, CeilingTable(cells, supervised=flag), 200, 0))
            for flag in (True, False, None)}
    assert "each verified under the safety supervisor" in said[True]
    assert "verified open loop (no supervisor)" in said[False]
    assert "supervisor" not in said[None]
