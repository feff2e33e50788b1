"""scripts/width_oracle.py and scripts/clearance_select.py: their one-line refusals, before any simulation."""

import json

import pytest
from _scripts import ROOT, load_script, run_script


@pytest.mark.parametrize("args, needle", [
    (["--controllers", "gano_scale"], "not a width reference"),
    (["--margins", "0.5"], "outside [-0.1, 0.1]"),
    (["--margins", "x"], "comma-separated"),
    (["--workers", "0"], "--workers"),
])
def test_width_oracle_refuses_in_one_line(args, needle, tmp_path):
    r = run_script("width_oracle.py", "--out", str(tmp_path / "o.json"), *args)
    assert r.returncode != 0 and r.stderr.strip().count("\n") == 0 and needle in r.stderr, r.stderr
    assert not (tmp_path / "o.json").exists()


def test_width_oracle_checks_the_output_path_first(tmp_path):
    r = run_script("width_oracle.py", "--out", str(tmp_path / "missing" / "o.json"))
    assert r.returncode != 0 and r.stderr.strip().count("\n") == 0 and "--out" in r.stderr


@pytest.mark.parametrize("args, needle", [
    (["--estimators", "none", "--controllers", "fixed"], "--controllers must name"),
    (["--estimators", "none", "--n", "0"], "must be >= 1"),
    (["--estimators", "/nonexistent/est"], "no clearance checkpoint"),
    (["--estimators", "none", "--out", "/nonexistent/dir/o.json"], "its folder does not exist"),
])
def test_clearance_select_refuses_in_one_line(args, needle):
    r = run_script("clearance_select.py", *args)
    assert r.returncode != 0 and r.stderr.strip().count("\n") == 0 and needle in r.stderr, r.stderr


GANO_CK = str(ROOT / "src" / "snakeop" / "assets" / "checkpoints" / "gano_w48_scale")


@pytest.mark.parametrize("args, needle", [
    ([], "at least one --candidate"),
    (["--candidate", "a=gano"], "NAME=FACTORY:CHECKPOINT"),
    (["--candidate", f"a=nosuch:{GANO_CK}"], "not a registered controller"),
    (["--candidate", "a=gano:/nonexistent/ck"], "no checkpoint at"),
    (["--candidate", f"a=gano:{GANO_CK}", "--candidate", f"a=gano:{GANO_CK}"], "names must differ"),
    (["--candidate", f"a=gano:{GANO_CK}", "--pair", "a:b"], "two different candidate names"),
    (["--candidate", f"a=gano:{GANO_CK}", "--fixtures", "pipe,moon"], "the paper preset's fixtures"),
    (["--candidate", f"a=gano:{GANO_CK}", "--clearances", "9.9"], "no paper-preset scenario"),
    (["--candidate", f"a=gano:{GANO_CK}", "--workers", "0"], "--workers"),
    (["--candidate", f"a=gano:{GANO_CK}", "--out", "/nonexistent/dir/o.json"], "its folder does not exist"),
    (["--candidate", f"a=gano:{GANO_CK}", "--against-rows", "/nonexistent/rows.json"], "not an output"),
    (["--candidate", f"gano_joint=gano:{GANO_CK}", "--against-rows", str(ROOT / "docs/analysis/lag_ab_paper.json")],
     "are taken"),
    (["--candidate", f"a=gano:{GANO_CK}", "--against-rows", str(ROOT / "docs/analysis/lag_ab_paper.json"),
      "--pair", "a:nobody"], "two different candidate names"),
])
def test_checkpoint_cells_refuses_in_one_line(args, needle):
    r = run_script("checkpoint_cells.py", *args)
    assert r.returncode != 0 and r.stderr.strip().count("\n") == 0 and needle in r.stderr, r.stderr


def _rows(name, outcomes, seed0=0):
    return [{"controller": name, "scenario_id": f"s{i}", "seed": seed0 + i, "success": float(x),
             "speed_m_s": 0.05 + 0.01 * x} for i, x in enumerate(outcomes)]


def test_checkpoint_cells_pairs_with_earlier_rows_on_the_same_keys_only():
    mod = load_script("checkpoint_cells.py")
    new = _rows("new", [1, 1, 1, 0])
    # the earlier file holds one more scenario, which this run did not run: it is left out
    old = _rows("old", [1, 0, 0, 0, 1])
    p = mod.pair_rows(new, old, [("new", "old")])["new-old"]
    assert p["success"]["point"] == 0.5 and p["success"]["n_pairs"] == 4  # (3 − 1) / 4
    assert p["speed_m_s_both_succeeded"]["n_pairs"] == 1
    with pytest.raises(SystemExit, match="miss 1 of this run"):
        mod.pair_rows(new, _rows("old", [1, 0, 0]), [("new", "old")])
    with pytest.raises(SystemExit, match="other trial seeds"):
        mod.pair_rows(new, _rows("old", [1, 0, 0, 0], seed0=7), [("new", "old")])


def test_checkpoint_cells_reads_the_rows_of_a_paired_rows_file(tmp_path):
    mod = load_script("checkpoint_cells.py")
    # scripts/paired_rows.py writes one controller's rows without a controller field
    f = tmp_path / "p.json"
    f.write_text(json.dumps({"controller": "old", "campaign": "paper_tuned",
                             "rows": [{k: v for k, v in r.items() if k != "controller"}
                                      for r in _rows("old", [1, 0, 0, 0])]}))
    got = mod._earlier_rows([str(f)], ["new"])
    assert [r["controller"] for r in got] == ["old"] * 4
    p = mod.pair_rows(_rows("new", [1, 1, 1, 0]), got, [("new", "old")])["new-old"]
    assert p["success"]["point"] == 0.5


def test_checkpoint_cells_success_over_passable_cells_matches_the_reports_ceiling_summary():
    """The committed paired rows of gano_ocp_steer and the fixed gait, joined to the paper design by
    scenario id, give the success over passable cells that results §20 measured from the store
    with `ceiling_summary` (119 and 106 of 154), and the same as ceiling_summary on those rows."""
    from snakeop.analysis.ceiling import load_ceiling
    from snakeop.analysis.report import ceiling_summary
    from snakeop.experiments.campaign import preset
    from snakeop.experiments.scenarios import sample_design

    mod = load_script("checkpoint_cells.py")
    cfg = preset("paper")
    design = sample_design(cfg.space, cfg.n_scenarios, cfg.seed)
    rows = []
    for f in ("ocp_steer_paper.json", "fixed_supervisor_paper.json"):
        doc = json.loads((ROOT / "docs" / "analysis" / f).read_text())
        rows += [{"controller": doc["controller"], **r} for r in doc["rows"]]
    got = mod.over_passable(rows, design, cfg.time_limit_s)
    assert (got["gano_ocp_steer"]["successes"], got["gano_ocp_steer"]["n"]) == (119, 154)
    assert (got["fixed"]["successes"], got["fixed"]["n"]) == (106, 154)
    by_id = {s["scenario_id"]: s for s in design}
    full = [{**by_id[r["scenario_id"]], **r, "config": {"loop": {"time_limit_s": cfg.time_limit_s}}} for r in rows]
    ref = ceiling_summary(full, load_ceiling(), n_boot=10)["controllers"]
    for name in ("gano_ocp_steer", "fixed"):
        assert got[name]["success_pct"] == pytest.approx(ref[name]["success_pct"])
    # a time limit the table did not judge the cells under: no cell counts
    assert mod.over_passable(rows, design, 30.0)["fixed"]["n"] == 0
