"""scripts/passable_cells.py: success over each ceiling table's passable cells, on designed rows."""

import csv
import json
import math

import pytest

from snakeop.analysis.ceiling import COLUMNS, cell_id
from snakeop.experiments.campaign import preset
from snakeop.experiments.scenarios import sample_design

from _scripts import run_script


def _design():
    cfg = preset("paper")
    return sample_design(cfg.space, cfg.n_scenarios, cfg.seed)


def _table(path, verdicts: dict, supervised: bool | None):
    """A ceiling CSV with one row per (cell id → passable), judged under the paper preset's 60 s."""
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(COLUMNS))
        w.writeheader()
        for cid, ok in verdicts.items():
            fixture, k, mu, _ = cid.split("/")
            rec = {c: "" for c in COLUMNS}
            rec.update(cell_id=cid, fixture=fixture, clearance=k[1:], friction=mu[2:], length_m="1.0",
                       time_limit_s="60.0", status="ok", passable=str(ok), outcome="success" if ok else "jam",
                       time_to_exit_s="30.0" if ok else "", progress_m="1.0", screen_speed_m_s="0.0",
                       amplitude_rad="0.3", phase_lag_rad="-1.5", frequency_hz="1.0", modulation="0.0",
                       log_stiffness="2.0", steer_gain="0.0", population="8", iterations="2", horizon_s="6.0",
                       n_screen="16", screen_sim_s="96.0", n_verify="1", verify_sim_s="30.0", wall_s="1.0",
                       seed="0", code_version="t", note="")
            w.writerow(rec)
    if supervised is not None:
        path.with_suffix(".json").write_text(json.dumps({"runs": [{"config": {"supervised": supervised}}]}))


def _rows_file(path, controller, scenarios, successes, shares=None):
    shares = shares or [0.1] * len(scenarios)
    rows = [{"scenario_id": s["scenario_id"], "seed": s["seed"], "fixture": s["fixture"], "clearance": s["clearance"],
             "friction": s["friction"], "bend_radius_m": s.get("bend_radius_m"), "success": float(ok),
             "speed_m_s": 0.02, "supervisor_fraction": sh} for s, ok, sh in zip(scenarios, successes, shares)]
    path.write_text(json.dumps({"controller": controller, "campaign": "paper_tuned", "rows": rows}))


def test_success_over_each_tables_passable_cells_by_hand(tmp_path):
    straights = [s for s in _design() if s["fixture"] == "straight"]
    cells: dict[str, list] = {}
    for s in straights:
        cells.setdefault(cell_id("straight", s["clearance"], s["friction"]), []).append(s)
    ids = [c for c in cells if len(cells[c]) >= 2][:3]
    assert len(ids) == 3
    x, y, z = ids  # x passable in both tables, y only open loop, z in neither
    scen = cells[x][:2] + cells[y][:2] + cells[z][:1]
    _table(tmp_path / "open.csv", {x: True, y: True, z: False}, supervised=False)
    _table(tmp_path / "held.csv", {x: True, y: False, z: False}, supervised=True)
    # passes z's scenario too; its supervisor share is 0.1 above ref's in x, 0.4 above elsewhere
    _rows_file(tmp_path / "a.json", "a", scen, [1, 1, 1, 0, 1], shares=[0.2, 0.2, 0.5, 0.5, 0.5])
    _rows_file(tmp_path / "ref.json", "ref", scen, [1, 1, 1, 1, 0])
    out = tmp_path / "o.json"
    r = run_script("passable_cells.py", "--rows", str(tmp_path / "a.json"), str(tmp_path / "ref.json"),
                   "--ceiling", str(tmp_path / "open.csv"), str(tmp_path / "held.csv"), "--reference", "ref",
                   "--focus", "a", "--n-boot", "200", "--out", str(out))
    assert r.returncode == 0, r.stderr
    d = json.loads(out.read_text())
    o, h = d["tables"]["open"], d["tables"]["held"]
    assert (o["supervised"], h["supervised"]) == (False, True)
    assert (o["n_passable_scenarios"], h["n_passable_scenarios"]) == (4, 2)
    assert (o["controllers"]["a"]["n_success"], o["controllers"]["a"]["n"]) == (3, 4)
    assert o["controllers"]["a"]["success_pct"] == pytest.approx(75.0)
    assert o["controllers"]["a"]["share_of_reference"] == pytest.approx(3 / 4)
    assert (h["controllers"]["a"]["n_success"], h["controllers"]["ref"]["n_success"]) == (2, 2)
    assert h["controllers"]["a"]["share_of_reference"] == pytest.approx(1.0)
    # a's success in z, which neither table passes; under the supervised table y's one success too
    assert (o["controllers"]["a"]["n_success_impassable"], h["controllers"]["a"]["n_success_impassable"]) == (1, 2)
    (changed,) = d["changed_cells"]["held"]
    assert changed["cell_id"] == y and changed["n_scenarios"] == 2
    assert changed["successes"] == {"a": 1, "ref": 2}
    # a − ref by the supervised table's cells: x passable (2 pairs), y and z not (3 pairs)
    strata = h["supervisor_share_vs"]["ref"]
    assert (strata["group=True"]["n"], strata["group=False"]["n"]) == (2, 3)
    assert strata["group=True"]["diff"] == pytest.approx(0.1) and strata["group=False"]["diff"] == pytest.approx(0.4)
    assert strata["all"]["diff"] == pytest.approx((2 * 0.1 + 3 * 0.4) / 5)
    assert o["supervisor_share_vs"]["ref"]["group=True"]["n"] == 4  # the open-loop table passes y too
    assert "passable_cells.py" in d["command"] and d["code_version"]


def test_bad_input_is_one_line(tmp_path):
    s = _design()[0]
    _table(tmp_path / "t.csv", {cell_id(s["fixture"], s["clearance"], s["friction"], s.get("bend_radius_m")): True},
           supervised=None)
    _rows_file(tmp_path / "a.json", "a", [s], [1])
    bad = dict(s, scenario_id="nowhere")
    _rows_file(tmp_path / "b.json", "b", [bad], [1])
    cases = [(["--rows", str(tmp_path / "b.json"), "--ceiling", str(tmp_path / "t.csv")], "not in the paper"),
             (["--rows", str(tmp_path / "a.json"), "--ceiling", str(tmp_path / "none.csv")], "no such file"),
             (["--rows", str(tmp_path / "a.json"), "--ceiling", str(tmp_path / "t.csv"), "--reference", "z"], "--reference z"),
             (["--rows", str(tmp_path / "t.csv"), "--ceiling", str(tmp_path / "t.csv")], "not a rows file")]
    for args, said in cases:
        r = run_script("passable_cells.py", *args, "--out", str(tmp_path / "o.json"))
        assert r.returncode == 2 and said in r.stderr and r.stderr.strip().count("\n") == 0, r.stderr
    assert not (tmp_path / "o.json").exists()
