"""Tests for snakeop.experiments.campaign and the pipeline CLI (evaluate, report, limit, demo)."""

from __future__ import annotations

import collections
import hashlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from snakeop.experiments.campaign import (
    CampaignConfig,
    LimitConfig,
    ScenarioSpace,
    build_trials,
    elbow_length_m,
    preset,
    run_campaign,
    run_trial,
    sample_design,
    scenario_id,
    scene_params,
)
from snakeop.analysis.metrics import summarise
from snakeop.analysis.store import ResultsStore, make_trial_key
from snakeop.cli import main
from snakeop.control.registry import CONTROLLERS
from snakeop.dynamics.scene import CLEARANCE_LEVELS, FIXTURES, build_scene

# metrics that do not depend on wall-clock time (latency and trial time do)
DETERMINISTIC = ("success", "failure_mode", "distance_m", "speed_m_s", "energy_j", "slip_events", "wave_coherence",
                 "contact_balance", "sim_duration_s")
TINY_SPACE = ScenarioSpace(fixtures=("straight", "elbow"), length_m=0.6)


def tiny_config(tmp_path: Path, **kw) -> CampaignConfig:
    base = dict(name="tiny", controllers=("fixed", "impedance"), n_scenarios=2, seed=5, time_limit_s=3.0,
                workers=1, store_path=str(tmp_path / "r.sqlite"), out_dir=str(tmp_path / "out"), space=TINY_SPACE)
    base.update(kw)
    return CampaignConfig(**base)


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and np.isnan(a) and np.isnan(b):
        return True
    return a == b


# ---------------------------------------------------------------------------------- design
def test_design_is_seeded_stratified_and_hashes_its_parameters():
    space = ScenarioSpace()
    n = 12
    d1, d2 = sample_design(space, n, 3), sample_design(space, n, 3)
    assert d1.scenarios == d2.scenarios
    d3 = sample_design(space, n, 4)
    assert set(d1.ids()).isdisjoint(d3.ids())
    # every fixture and clearance level appears; level counts differ by at most one
    for key, levels in (("fixture", FIXTURES), ("clearance", CLEARANCE_LEVELS), ("friction", space.frictions),
                        ("sensor_condition", space.sensor_conditions)):
        counts = collections.Counter(s[key] for s in d1)
        assert set(counts) == set(levels), key
        assert max(counts.values()) - min(counts.values()) <= 1, key
    # disturbance weights 2:1:1 over 12 scenarios: exactly 6, 3, 3
    assert collections.Counter(s["disturbance"] for s in d1) == {"none": 6, "yaw_impulse": 3, "load_push": 3}
    for s in d1:
        # the id is the SHA-256 of the parameters (independent re-implementation)
        params = {k: v for k, v in s.items() if k not in ("scenario_id", "seed", "index")}
        text = json.dumps(params, sort_keys=True, separators=(",", ":"), default=str)
        assert s["scenario_id"] == hashlib.sha256(text.encode()).hexdigest()[:12] == scenario_id(s)
        kinds = [x["kind"] for x in s["disturbances"]]
        assert ("sensor_noise" in kinds and "dropout" in kinds) == (s["sensor_condition"] == "noisy")
        assert (s["disturbance"] in kinds) == (s["disturbance"] != "none")
        if s["fixture"] == "elbow":
            assert s["bend_radius_m"] in space.bend_radii_m
            assert s["length_m"] == elbow_length_m(space.length_m, s["bend_radius_m"], space.elbow_exit_margin_m)
            assert s["length_m"] >= np.pi / 2 * s["bend_radius_m"] + 0.05
        else:
            assert s["bend_radius_m"] is None
        sp = scene_params(s)
        assert (sp.fixture, sp.clearance, sp.friction, sp.seed) == (s["fixture"], s["clearance"], s["friction"],
                                                                     s["scene_seed"])
    # fewer scenarios than levels: no level twice
    small = sample_design(space, 3, 0)
    assert len({s["clearance"] for s in small}) == 3


def test_too_tight_bends_are_redrawn_and_counted():
    # κ = 1.05 needs bend_radius_m ≥ 0.267 for a 0.08 m link (scene.build_scene's check)
    space = ScenarioSpace(fixtures=("elbow",), clearances=(1.05,), bend_radii_m=(0.2, 0.5), length_m=0.6)
    d = sample_design(space, 6, 0)
    assert d.n_rejected == 3 == len(d.rejected)  # half the draws were allotted 0.2
    assert all(r["bend_radius_m"] == 0.2 for r in d.rejected)
    assert [s["bend_radius_m"] for s in d] == [0.5] * 6
    for s in d:
        build_scene(scene_params(s))
    with pytest.raises(ValueError, match="no bend radius"):
        sample_design(space.with_(bend_radii_m=(0.2,)), 2, 0)
    from snakeop.experiments.campaign import Payload

    with pytest.raises(ValueError, match="cannot be built.*payload_link"):
        sample_design(ScenarioSpace(fixtures=("straight",), payloads=(Payload(0.3, 40, 0.0),)), 1, 0)


def test_trials_are_paired_with_a_seeded_controller_order(tmp_path):
    cfg = tiny_config(tmp_path, n_scenarios=10)
    design = sample_design(cfg.space, cfg.n_scenarios, cfg.seed)
    tasks = build_trials(cfg, design)
    assert len(tasks) == 20
    per = collections.defaultdict(list)
    for t in tasks:
        sc = t["scenario"]
        per[t["controller"]].append((sc["scenario_id"], t["seed"], json.dumps(sc["disturbances"])))
        assert t["task_id"] == make_trial_key("tiny", t["controller"], t["scenario"]["scenario_id"], t["seed"])
    assert per["fixed"] == per["impedance"]  # same scenarios, seeds and disturbances, in design order
    orders = [tuple(t["controller"] for t in tasks[i:i + 2]) for i in range(0, 20, 2)]
    assert all(sorted(o) == ["fixed", "impedance"] for o in orders)
    assert len(set(orders)) == 2  # the order is shuffled, not fixed
    assert [t["task_id"] for t in build_trials(cfg, design)] == [t["task_id"] for t in tasks]
    # exactly one elbow scenario's trials carry a trace path, one per controller
    traced = [t for t in tasks if t["trace_path"]]
    assert len(traced) == 2 and {t["scenario"]["fixture"] for t in traced} == {"elbow"}


# ---------------------------------------------------------------------------------- config
def test_config_errors_are_clear():
    with pytest.raises(ValueError, match=r"unknown controller.*'nope'.*valid controllers are .*fixed"):
        CampaignConfig(controllers=("fixed", "nope"))
    with pytest.raises(ValueError, match=r"unknown preset 'huge'.*quick, paper"):
        preset("huge")
    with pytest.raises(ValueError, match="unknown CampaignConfig key"):
        preset("quick", n_scenario=3)
    with pytest.raises(ValueError, match="not in the campaign"):
        CampaignConfig(controllers=("fixed",), controller_kwargs={"impedance": {}})
    with pytest.raises(ValueError, match="time_limit_s"):
        CampaignConfig(time_limit_s=-1.0)
    with pytest.raises(ValueError, match="backend"):
        CampaignConfig(backend="slurm")
    with pytest.raises(ValueError, match="fixtures: unknown fixture"):
        ScenarioSpace(fixtures=("sewer",))
    with pytest.raises(ValueError, match="disturbance_weights has 2 entries"):
        ScenarioSpace(disturbances=("none", "yaw_impulse", "load_push"), disturbance_weights=(1.0, 1.0))
    q, p = preset("quick"), preset("paper")
    assert q.controllers == tuple(CONTROLLERS()) and q.time_limit_s == 25.0 and q.space.length_m == 0.6
    assert p.n_scenarios >= 280 and p.time_limit_s == 60.0
    assert CampaignConfig.from_dict(json.loads(json.dumps(q.to_dict()))) == q


def test_cli_reports_bad_preset_and_controller(capsys, tmp_path):
    assert main(["evaluate", "--preset", "nope", "--out", str(tmp_path)]) == 2
    assert "snakeop evaluate: error: argument --preset: invalid choice: 'nope'" in capsys.readouterr().err
    assert main(["evaluate", "--controllers", "fixed,zzz", "--out", str(tmp_path)]) == 2
    assert "unknown controller(s) 'zzz'" in capsys.readouterr().err


def test_only_privileged_references_get_the_scene():
    from snakeop.control.registry import is_privileged, make_controller

    # the registry's declaration and the built controller's own flag agree
    for name, want in (("mpc_privileged", True), ("mpc_proprio", False), ("fixed", False), ("impedance", False)):
        assert is_privileged(name) is want
        assert make_controller(name).privileged is want


# ---------------------------------------------------------------------------------- running
def test_tiny_campaign_runs_end_to_end_and_resumes(tmp_path):
    cfg = tiny_config(tmp_path)
    res = run_campaign(cfg)
    assert (res.n_trials, res.n_new, res.n_skipped, res.errors) == (4, 4, 0, ())
    design = sample_design(cfg.space, cfg.n_scenarios, cfg.seed)
    with ResultsStore(cfg.store_path) as st:
        rows = st.rows(campaign="tiny")
    assert len(rows) == 4
    by_key = {r["trial_key"]: r for r in rows}
    assert set(by_key) == {t["task_id"] for t in build_trials(cfg, design)}
    # the stored row equals an independent re-run of the same trial (and its scenario columns)
    sc = design[0]
    row = by_key[make_trial_key("tiny", "impedance", sc["scenario_id"], sc["seed"])]
    for k in ("fixture", "clearance", "friction", "payload_kg", "sensor_condition", "disturbance"):
        assert row[k] == sc[k]
    assert row["config"]["scenario"] == sc and row["config"]["loop"] == cfg.loop_dict()
    from snakeop.control.loop import LoopConfig, run_traversal
    from snakeop.control.registry import make_controller
    from snakeop.dynamics.disturbances import disturbance_from_dict
    from snakeop.dynamics.rig import Rig
    from snakeop.dynamics.scene import mjcf_hash

    scene = build_scene(scene_params(sc))
    rig = Rig(scene, seed=sc["seed"], disturbances=[disturbance_from_dict(d) for d in sc["disturbances"]])
    tr = run_traversal(rig, make_controller("impedance", scene.snake), config=LoopConfig(**cfg.loop_dict()),
                       seed=sc["seed"])
    ref = summarise(tr.log, tr.meta)
    assert row["mjcf_hash"] == mjcf_hash(scene.xml)
    for k in DETERMINISTIC[:-1]:
        assert _same(row[k], ref[k]), k
    assert row["sim_duration_s"] == pytest.approx(tr.log["t"][-1] - tr.log["t"][0] + scene.snake.control_period_s)
    # the elbow trace: amp_corr at 10 Hz
    assert len(res.traces) == 2
    with np.load(res.traces[0]) as z:
        assert z["amp_corr"].shape == (z["t"].size, 15) and np.allclose(np.diff(z["t"]), 0.1)
    # resuming writes nothing
    res2 = run_campaign(cfg)
    assert (res2.n_new, res2.n_skipped) == (0, 4)
    with ResultsStore(cfg.store_path) as st:
        assert st.count("tiny") == 4
    # reusing the name with other referee settings or another design is refused, naming the difference
    with pytest.raises(ValueError, match=r"another design: loop: stored .*\"time_limit_s\": 3\.0.*now .*4\.0"):
        run_campaign(cfg.with_(time_limit_s=4.0))
    with pytest.raises(ValueError, match="n_scenarios: stored 2, now 3"):
        run_campaign(cfg.with_(n_scenarios=3))
    with ResultsStore(cfg.store_path) as st:
        assert st.count("tiny") == 4 and st.claims() == {}


def test_bad_controller_arguments_fail_before_the_campaign_starts(tmp_path):
    cfg = tiny_config(tmp_path, controllers=("fixed",), controller_kwargs={"fixed": {"no_such_option": 1}})
    with pytest.raises(ValueError, match=r"controller 'fixed' with arguments \{\"no_such_option\": 1\}"):
        run_campaign(cfg)
    bad_ckpt = tiny_config(tmp_path, controllers=("gano",), controller_kwargs={"gano": {"checkpoint": str(tmp_path)}})
    with pytest.raises(ValueError, match=f"no checkpoint at {tmp_path}"):
        run_campaign(bad_ckpt)
    assert not Path(cfg.store_path).exists() and not Path(cfg.out_dir).exists()  # nothing written


def test_a_failing_trial_is_reported_not_stored(tmp_path):
    cfg = tiny_config(tmp_path, controllers=("fixed",))
    out = run_trial({**build_trials(cfg, sample_design(cfg.space, 2, cfg.seed))[0], "scenario": {"fixture": "x"}})
    assert out["ok"] is False and "KeyError" in out["error"]


_KILL_SCRIPT = textwrap.dedent("""
    import sys
    from snakeop.experiments.campaign import CampaignConfig, ScenarioSpace, run_campaign
    cfg = CampaignConfig(name="killed", controllers=("fixed", "impedance"), n_scenarios=3, seed=9, time_limit_s=3.0,
                         workers=1, store_path=sys.argv[1], out_dir=sys.argv[2],
                         space=ScenarioSpace(fixtures=("straight", "elbow"), length_m=0.6))
    run_campaign(cfg)
""")


def test_sigkilled_campaign_resumes_without_loss_or_duplicates(tmp_path):
    store = tmp_path / "k.sqlite"
    cfg = CampaignConfig(name="killed", controllers=("fixed", "impedance"), n_scenarios=3, seed=9, time_limit_s=3.0,
                         workers=1, store_path=str(store), out_dir=str(tmp_path / "o"),
                         space=ScenarioSpace(fixtures=("straight", "elbow"), length_m=0.6))
    ResultsStore(store).close()
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-c", _KILL_SCRIPT, str(store), cfg.out_dir], env=env)
    try:
        deadline = time.monotonic() + 120
        n = 0
        while time.monotonic() < deadline and proc.poll() is None:
            with ResultsStore(store) as st:
                n = st.count()
            if n >= 1:
                break
            time.sleep(0.02)
        assert proc.poll() is None, "the campaign finished before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    with ResultsStore(store) as st:
        n_before = st.count()
    assert 1 <= n_before < 6
    res = run_campaign(cfg)
    assert res.n_skipped == n_before and res.n_new == 6 - n_before
    with ResultsStore(store) as st:
        rows = st.rows()
    keys = [r["trial_key"] for r in rows]
    expected = {t["task_id"] for t in build_trials(cfg, sample_design(cfg.space, 3, 9))}
    assert len(keys) == len(set(keys)) == 6 and set(keys) == expected
    # rows from before and after the kill equal an uninterrupted run of the same campaign
    ref_cfg = cfg.with_(store_path=str(tmp_path / "ref.sqlite"), out_dir=str(tmp_path / "ref"))
    run_campaign(ref_cfg)
    with ResultsStore(ref_cfg.store_path) as st:
        ref = {r["trial_key"]: r for r in st.rows()}
    for r in rows:
        for k in DETERMINISTIC:
            assert _same(r[k], ref[r["trial_key"]][k]), (r["trial_key"], k)


# ---------------------------------------------------------------------------------- CLI
def test_cli_evaluate_report_and_limit(tmp_path, capsys):
    out = tmp_path / "ev"
    assert main(["evaluate", "--preset", "quick", "--scenarios", "1", "--controllers", "fixed", "--time-limit", "2",
                 "--workers", "1", "--out", str(out), "--no-progress", "--name", "cli"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["n_new"] == 1 and summary["complete"]
    with ResultsStore(out / "results.sqlite") as st:
        assert st.count("cli") == 1
    assert (out / "cli.campaign.json").exists()

    lim = tmp_path / "lim"
    assert main(["limit", "--fixtures", "straight", "--clearances", "1.4", "--population", "2", "--iterations", "1",
                 "--horizon", "2.5", "--workers", "1", "--out", str(lim), "--store", str(out / "results.sqlite"),
                 "--no-progress"]) == 0
    cells = json.loads((lim / "physical_limit.json").read_text())["cells"]
    assert len(cells) == 1 and cells[0]["ok"]
    with ResultsStore(out / "results.sqlite") as st:
        stored = st.physical_limits()
    best = cells[0]["best_speed_m_s"]
    if best > 0:
        assert stored == [{"fixture": "straight", "clearance": 1.4, "best_speed": pytest.approx(best)}]
    else:
        assert stored == [] and cells[0]["stored"] is False

    rep = tmp_path / "rep"
    assert main(["report", "--store", str(out / "results.sqlite"), "--out", str(rep), "--n-boot", "100"]) == 0
    assert (rep / "report.md").exists() and (rep / "table1.md").exists()
    assert main(["report", "--store", str(tmp_path / "none.sqlite"), "--out", str(rep)]) == 2


def test_limit_config_cells():
    cfg = LimitConfig(fixtures=("straight", "elbow"), clearances=(1.1, 1.4), length_m=0.6, bend_radius_m=0.5)
    cells = cfg.cells()
    assert [(c["fixture"], c["clearance"]) for c in cells] == [("straight", 1.1), ("straight", 1.4),
                                                               ("elbow", 1.1), ("elbow", 1.4)]
    assert all(c["length_m"] == (elbow_length_m(0.6, 0.5, 0.15) if c["fixture"] == "elbow" else 0.6) for c in cells)
    with pytest.raises(ValueError, match="horizon_s"):
        LimitConfig(horizon_s=1.0)


@pytest.mark.slow
def test_demo_fast_runs(tmp_path):
    out = tmp_path / "demo"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    proc = subprocess.run([sys.executable, "-m", "snakeop.cli", "demo", "--fast", "--out", str(out), "--workers", "1",
                           "--no-progress"], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    for fx in FIXTURES:
        assert (out / "scenes" / f"{fx}.xml").exists() and (out / "scenes" / f"{fx}.png").exists()
    assert (out / "report" / "report.md").exists() and (out / "report" / "table1.md").exists()
    assert (out / "physical_limit.json").exists()
    with ResultsStore(out / "results.sqlite") as st:
        assert st.count("demo_fast") == 2 * len(CONTROLLERS())
    assert "report:" in proc.stdout


def test_stratified_subset_covers_every_fixture_and_clearance_first():
    from snakeop.experiments.campaign import stratified_subset

    space = ScenarioSpace(length_m=0.6)
    design = sample_design(space, 60, 4)
    strata = {(s["fixture"], float(s["clearance"])) for s in design}
    sub = stratified_subset(design, len(strata))
    assert {(s["fixture"], float(s["clearance"])) for s in sub} == strata  # one of each
    bigger = stratified_subset(design, len(strata) + 5)
    assert len(bigger) == len(strata) + 5 and {s["index"] for s in sub} <= {s["index"] for s in bigger}
    assert stratified_subset(design, 10_000) == sorted(design, key=lambda s: s["index"])
