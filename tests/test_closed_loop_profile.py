"""scripts/closed_loop_profile.py: the campaign's own traversal, profiled; bad input in one line."""

import json

import pytest

from _scripts import run_script
from snakeop.experiments.campaign import preset
from snakeop.experiments.scenarios import sample_design
from snakeop.experiments.trial import run_trial, trial_task

SCENARIO = "6d65a805d522"  # a held-out S-bend at κ 1.7


@pytest.mark.parametrize("args, needle", [
    (["--controllers", "nobody"], "nobody not registered"),
    (["--controllers", "a=gano:/nonexistent/ck"], "no checkpoint at"),
    (["--controllers", "fixed,fixed"], "names must differ"),
    (["--controllers", "fixed", "--preset", "huge"], "known presets"),
    (["--controllers", "fixed", "--clearances", "1.4,x"], "--clearances"),
    (["--controllers", "fixed", "--fixtures", "passage:s_bend"], "no paper-preset scenario matches"),
    (["--controllers", "fixed", "--time-limit", "nan"], "--time-limit"),
    (["--controllers", "fixed", "--time-per-m", "-1"], "--time-per-m"),
    (["--controllers", "fixed", "--time-limit", "3", "--time-per-m", "2"], "not both"),
])
def test_refuses_in_one_line(args, needle, tmp_path):
    r = run_script("closed_loop_profile.py", *args, "--out", str(tmp_path / "o.json"))
    assert r.returncode == 2 and needle in r.stderr and r.stderr.strip().count("\n") == 0, r.stderr
    assert not (tmp_path / "o.json").exists()


def test_checks_the_output_folder_before_running(tmp_path):
    r = run_script("closed_loop_profile.py", "--controllers", "fixed", "--out", str(tmp_path / "no" / "o.json"))
    assert r.returncode == 2 and "does not exist" in r.stderr


def _profile_fixed(tmp_path, *limit):
    """The fixed gait on the held-out S-bend SCENARIO with the given limit flags: (file, its one row)."""
    out = tmp_path / "p.json"
    r = run_script("closed_loop_profile.py", "--preset", "heldout", "--controllers", "fixed", "--scenarios", SCENARIO,
                   *limit, "--out", str(out))
    assert r.returncode == 0, r.stderr
    d = json.loads(out.read_text())
    (row,) = d["rows"]
    return d, row


def test_profiles_the_traversal_the_campaign_runs(tmp_path):
    d, row = _profile_fixed(tmp_path, "--time-limit", "3")
    # the fixed gait corrects nothing and never turns: Δφ, Δk and b_0 are exactly 0 everywhere
    assert row["phase_corr"] == 0.0 and row["stiff_corr"] == 0.0 and row["b0_abs_max"] == 0.0
    assert set(row["b0_by_head_s"].values()) == {0.0} and len(row["phase_corr_first_per_joint"]) == 15
    # the same scenario, seed, disturbances and loop as the campaign's own worker
    cfg = preset("heldout")
    sc = next(s for s in sample_design(cfg.space, cfg.n_scenarios, cfg.seed) if s["scenario_id"] == SCENARIO)
    ref = run_trial(trial_task("t", "c", "fixed", sc, loop={**cfg.loop_dict(), "time_limit_s": 3.0}))
    assert ref["ok"], ref.get("error")
    assert row["outcome"] == ref["config"]["outcome"] == "timeout"
    assert row["seed"] == ref["seed"] and row["head_s_end_m"] == pytest.approx(ref["metrics"]["distance_m"], abs=1e-9)
    assert d["summary"]["fixed"]["n"] == 1 and d["summary"]["fixed"]["success"] == 0


def test_time_per_metre_sets_the_scenario_limit(tmp_path):
    d, row = _profile_fixed(tmp_path, "--time-per-m", "1.5")
    # the S-bend's exit is 1.966 m of centreline: 1.5 s per metre is a 2.949 s limit
    assert d["time_per_m_s"] == 1.5 and row["time_limit_s"] == pytest.approx(2.949, abs=1e-3)
    assert row["outcome"] == "timeout" and row["t_end_s"] == pytest.approx(2.949, abs=0.02)


def test_records_the_skin_load_that_engages_the_supervisor(tmp_path):
    # the tuned gait in a κ 1.05 pipe: the wave presses the walls within its first seconds
    out = tmp_path / "p.json"
    r = run_script("closed_loop_profile.py", "--preset", "paper", "--controllers", "fixed", "--scenarios",
                   "12cbd723040e", "--time-limit", "3", "--out", str(out))
    assert r.returncode == 0, r.stderr
    (tight,) = json.loads(out.read_text())["rows"]
    assert tight["clearance"] == 1.05 and tight["supervisor"] > 0.5
    assert tight["supervisor_interventions"].get("pressure", 0) >= 1
    assert tight["strip_load_p90_n"] > 0.9 * 25.0 and 0.0 < tight["strip_over_enter_share"] < 1.0
    _, wide = _profile_fixed(tmp_path)  # the κ 1.7 S-bend, its whole limit: a wide passage
    assert wide["strip_over_enter_share"] < tight["strip_over_enter_share"]
