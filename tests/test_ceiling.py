"""The reachable-ceiling search, its table, and the shipped table.

References independent of the code under test: the elbow's curvature 1/R (geometry),
the referee's verdict on a traversal this file drives itself (its own serpenoid
formula on a `Rig`), and the steering's known effect (the follow-the-leader term takes
a 0.7 m elbow that the same gait without it jams in).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from snakeop.analysis.ceiling import (COLUMNS, DEFAULT_PATH, CeilingRow, CeilingTable, cell_id, load_ceiling,
                                      table_supervised)
from snakeop.cli import main
from snakeop.control.nominal import shipped_nominal
from snakeop.control.referee import RefereeConfig, judge
from snakeop.control.supervisor import SafetySupervisor, SupervisorConfig
from snakeop.core.contract import Command
from snakeop.core.errors import SpecError
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.experiments import ceiling as ce
from snakeop.experiments.campaign import elbow_length_m, preset, sample_design


def _direct_traversal(params: SceneParams, p: dict, time_limit_s: float) -> tuple[str, float, float]:
    """(verdict, time of the verdict, best head_s): this file's own open-loop gait on a Rig, judged offline."""
    scene = build_scene(params)
    rig = Rig(scene, sensor_noise=False)
    sp = scene.snake
    dt = sp.control_period_s
    s = np.asarray(sp.joint_s)
    i = np.arange(sp.n_joints)
    k = math.exp(p["log_stiffness"])
    act = sp.actuator
    c = min(max(act.damping_nms_per_rad * math.sqrt(k / act.stiffness_nm_per_rad), act.damping_range_nms_per_rad[0]),
            act.damping_range_nms_per_rad[1])
    K, C = np.full(sp.n_joints, k), np.full(sp.n_joints, c)
    head = []
    for n in range(int(round(time_limit_s / dt))):
        t = n * dt
        q = min(1.0, t) * p["amplitude_rad"] * (1 + p["modulation"] * (s - 0.5)) * np.sin(
            2 * math.pi * p["frequency_hz"] * t + i * p["phase_lag_rad"])
        rig.apply(Command(np.clip(q, -sp.joint_limit_rad, sp.joint_limit_rad), K, C))
        head.append(rig.truth()["head_s"])
        if head[-1] >= rig.exit_distance_m:
            break
    verdict, tick = judge(np.array(head), exit_s=rig.exit_distance_m, dt=dt, config=RefereeConfig(time_limit_s))
    return verdict, (tick + 1) * dt, float(np.max(head[: tick + 1]))


def _params_of(row: CeilingRow) -> SceneParams:
    kw = dict(fixture=row.fixture, clearance=row.clearance, friction=row.friction, length_m=row.length_m)
    if not math.isnan(row.bend_radius_m):
        kw["bend_radius_m"] = row.bend_radius_m
    return SceneParams(**kw)


_TINY = ["ceiling", "--fixtures", "straight", "--clearances", "1.05,1.8", "--frictions", "0.68",
         "--length", "0.25", "--time-limit", "30", "--population", "4", "--iterations", "1", "--horizon", "4",
         "--verify-top", "1", "--no-progress"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("ceiling") / "ceiling.csv"
    assert main([*_TINY, "--out", str(out)]) == 0
    return out


def test_tiny_search_is_resumable(tiny, monkeypatch):
    before = tiny.read_bytes()
    meta = json.loads(tiny.with_suffix(".json").read_text())
    assert len(meta["runs"]) == 1 and meta["runs"][0]["n_new"] == 2
    assert meta["runs"][0]["package_versions"]["mujoco"] and meta["runs"][0]["code_version"]
    assert meta["runs"][0]["config"]["population"] == 4

    def no_work(*a, **k):
        raise AssertionError("a rerun over finished cells must not start a backend")

    monkeypatch.setattr(ce, "make_backend", no_work)
    cfg = ce.CeilingConfig(fixtures=("straight",), clearances=(1.05, 1.8), frictions=(0.68,), length_m=0.25,
                           time_limit_s=30.0, population=4, iterations=1, horizon_s=4.0, verify_top=1)
    res = ce.run_ceiling(cfg, csv_path=tiny)
    assert (res.n_cells, res.n_skipped, res.n_new) == (2, 2, 0)
    assert tiny.read_bytes() == before
    assert len(json.loads(tiny.with_suffix(".json").read_text())["runs"]) == 1


def test_passable_flag_agrees_with_a_direct_run(tiny):
    tab = load_ceiling(tiny)
    row = tab.lookup("straight", 1.8, 0.68)
    assert row.status == "ok" and row.n_verify == 1
    verdict, t, best = _direct_traversal(_params_of(row), row.params, row.time_limit_s)
    assert row.passable == (verdict == "success")
    assert row.passable, "κ 1.8, μ 0.68 over 0.25 m is an easy cell"
    assert row.time_to_exit_s == pytest.approx(t, abs=1e-9)
    assert row.outcome == "success" and math.isnan(row.jam_head_s)


def test_nothing_moves_at_kappa_1_05_and_the_row_says_why(tiny):
    row = load_ceiling(tiny).lookup("straight", 1.05, 0.68)
    assert row.status == "ok" and row.passable is False
    assert row.outcome == "jam"
    assert row.jam_head_s < 0.02 and row.progress_m == row.jam_head_s
    assert math.isnan(row.time_to_exit_s)
    # each verification run (the top screened, then the seeds) ends at the referee's 10 s no-progress window
    assert row.n_verify >= 2 and 10.0 * row.n_verify <= row.verify_sim_s < 11.0 * row.n_verify
    assert row.screen_speed_m_s < 0.002  # no candidate of the screen moved (m/s)
    verdict, _, best = _direct_traversal(_params_of(row), row.params, row.time_limit_s)
    assert verdict == "jam" and best == pytest.approx(row.jam_head_s, abs=1e-5)


def test_reader_round_trips_the_csv(tmp_path, tiny):
    rows = list(load_ceiling(tiny).rows.values())
    rec = rows[0].to_record()
    rec.update(cell_id=cell_id("elbow", 1.4, 0.32, 0.5), fixture="elbow", bend_radius_m="0.5", steer_gain="1.25",
               passable="True", time_to_exit_s="41.2", jam_head_s="")
    elbow = CeilingRow.from_record(rec)
    path = tmp_path / "t.csv"
    ce.append_rows(path, [r.to_record() for r in rows])
    ce.append_rows(path, [elbow.to_record()])
    assert path.read_text().splitlines()[0] == ",".join(COLUMNS)
    tab = load_ceiling(path)
    assert len(tab) == 3
    for r in rows:
        back = tab.rows[r.cell_id]
        for c in COLUMNS:
            a, b = getattr(r, c), getattr(back, c)
            assert (isinstance(a, float) and math.isnan(a) and math.isnan(b)) or a == b, c
    got = tab.lookup("elbow", 1.4, 0.32, 0.5)
    assert got.steer_gain == 1.25 and got.time_to_exit_s == 41.2 and math.isnan(got.jam_head_s)
    assert tab.passable("elbow", 1.4, 0.32, 0.5) is True
    assert tab.lookup("elbow", 1.4, 0.32, 0.7) is None
    with pytest.raises(SpecError, match="no cell"):
        tab.passable("tray", 1.4, 0.32)
    bad = tmp_path / "bad.csv"
    bad.write_text("cell_id,fixture\nx,straight\n")
    with pytest.raises(SpecError, match="columns"):
        load_ceiling(bad)


def test_centreline_curvature_of_an_elbow_is_one_over_r():
    R = 0.5
    scene = build_scene(SceneParams(fixture="elbow", clearance=1.4, length_m=1.0, bend_radius_m=R))
    s, c = ce.centreline_curvature(scene.centreline)
    arc0 = scene.centreline.s_start_head
    on_arc = (s > arc0 + 0.02) & (s < arc0 + 0.5 * math.pi * R - 0.02)
    assert on_arc.sum() > 40
    np.testing.assert_allclose(c[on_arc], 1.0 / R, rtol=1e-3)
    straight = (s < arc0 - 0.01) | (s > arc0 + 0.5 * math.pi * R + 0.01)
    np.testing.assert_allclose(c[straight], 0.0, atol=1e-12)


def test_follow_the_leader_steering_takes_an_elbow_the_plain_gait_jams_in():
    scene = build_scene(SceneParams(fixture="elbow", clearance=1.8, friction=0.24, length_m=1.25, bend_radius_m=0.7))
    gait = dict(amplitude_rad=0.25, phase_lag_rad=-1.5, frequency_hz=0.5, modulation=0.0,
                log_stiffness=math.log(10.0))
    steered = ce.verify_gait(scene, {**gait, "steer_gain": 1.0}, time_limit_s=60.0)
    plain = ce.verify_gait(scene, {**gait, "steer_gain": 0.0}, time_limit_s=60.0)
    assert steered["outcome"] == "success" and steered["time_to_exit_s"] < 60.0
    assert plain["outcome"] == "jam" and plain["progress_m"] < 0.6  # stuck in the bend (it starts at 0)


def test_shipped_table_rows_are_consistent_and_one_verifies():
    if not DEFAULT_PATH.exists():
        pytest.skip("no shipped ceiling table")
    tab = load_ceiling()
    assert len(tab) > 0
    meta = json.loads(DEFAULT_PATH.with_suffix(".json").read_text())
    assert meta["runs"] and all(r["package_versions"]["mujoco"] for r in meta["runs"])
    for r in tab.rows.values():
        if r.status != "ok":
            assert not r.passable and r.note
            continue
        assert r.passable == (r.outcome == "success")
        assert (r.time_to_exit_s <= r.time_limit_s) if r.passable else math.isnan(r.time_to_exit_s)
    # the quickest passable open-loop (non-elbow) cell and one jammed one, re-run by this file's own loop
    open_loop = [r for r in tab.rows.values() if r.status == "ok" and r.fixture in ("straight", "rubble", "tray")]
    picks = [min((r for r in open_loop if r.passable), key=lambda r: r.time_to_exit_s, default=None),
             next((r for r in open_loop if r.outcome == "jam"), None)]
    for row in (p for p in picks if p is not None):
        verdict, t, best = _direct_traversal(_params_of(row), row.params, row.time_limit_s)
        assert (verdict == "success") == row.passable, row.cell_id
        if row.passable:
            assert t == pytest.approx(row.time_to_exit_s, abs=1e-9)
        else:
            # the same gait up to floating-point association: contact-bound jams amplify 1-ulp
            # differences to ~1e-7 m, so agreement is asked to 10 µm
            assert best == pytest.approx(row.jam_head_s, abs=1e-5)


def test_bad_cells_are_one_line_errors(tmp_path, capsys):
    assert main(["ceiling", "--fixtures", "pipe", "--out", str(tmp_path / "c.csv")]) == 2
    assert "unknown fixture 'pipe'" in capsys.readouterr().err
    with pytest.raises(SpecError):
        ce.CeilingConfig(horizon_s=2.0)


def test_too_tight_elbow_is_recorded_unbuildable(tmp_path):
    cfg = ce.CeilingConfig(fixtures=("elbow",), clearances=(1.05,), frictions=(0.45,), bend_radii_m=(0.15,),
                           population=2, iterations=1, horizon_s=3.0, verify_top=1)
    res = ce.run_ceiling(cfg, csv_path=tmp_path / "c.csv")
    (row,) = res.rows
    assert row.status == "unbuildable" and not row.passable and "does not fit the bend" in row.note
    assert row.n_screen == 0 and row.n_verify == 0
    assert isinstance(load_ceiling(tmp_path / "c.csv"), CeilingTable)


def test_default_cells_cover_the_paper_campaign_design():
    cfg = preset("paper")
    design = sample_design(cfg.space, cfg.n_scenarios, cfg.seed)
    cells = {c["cell_id"]: c for c in ce.CeilingConfig().cells()}
    assert len(cells) == 3 * 6 * 5 + 6 * 5 * 3
    for sc in design:
        c = cells[cell_id(sc["fixture"], sc["clearance"], sc["friction"], sc["bend_radius_m"])]
        assert c["length_m"] == pytest.approx(sc["length_m"], abs=1e-9)
        if sc["fixture"] == "elbow":
            assert c["length_m"] == elbow_length_m(cfg.space.length_m, sc["bend_radius_m"],
                                                   cfg.space.elbow_exit_margin_m)


def test_shipped_passages_are_cells_with_their_own_exit_and_bends_are_steered():
    from snakeop.experiments.scenarios import fixture_passage

    cfg = ce.CeilingConfig(fixtures=("passage:bend_60", "passage:straight_085"), clearances=(1.7,), frictions=(0.38,),
                           population=2, iterations=1, horizon_s=3.0, verify_top=1, time_limit_s=4.0)
    cells = {c["cell_id"]: c for c in cfg.cells()}
    assert set(cells) == {"passage:bend_60/k1.7/mu0.38/R-", "passage:straight_085/k1.7/mu0.38/R-"}
    for c in cells.values():
        assert c["length_m"] == pytest.approx(fixture_passage(c["fixture"]).exit_distance_m, abs=1e-3)
        assert c["bend_radius_m"] is None
    rows = {r["cell_id"]: r for r in map(ce.search_cell, cells.values())}
    bend, straight = rows["passage:bend_60/k1.7/mu0.38/R-"], rows["passage:straight_085/k1.7/mu0.38/R-"]
    assert bend["status"] == straight["status"] == "ok"
    assert straight["steer_gain"] == 0.0  # nothing to steer along a straight centreline
    assert bend["steer_gain"] > 0.0  # the search's seeds steer with g = 1 in a bend
    with pytest.raises(SpecError, match="unknown fixture 'passage:nope'"):
        ce.CeilingConfig(fixtures=("passage:nope",))


def test_when_no_screened_gait_passes_the_seed_gaits_are_verified_too(monkeypatch):
    """The ceiling never falls below a gait the search was handed: seeds run in full last."""
    seen = []

    def failing(scene, params, *, time_limit_s, supervisor=None):
        seen.append(dict(params))
        return {"outcome": "jam", "success": False, "time_to_exit_s": math.nan, "progress_m": 0.01 * len(seen),
                "jam_head_s": 0.01 * len(seen), "sim_s": 1.0}

    monkeypatch.setattr(ce, "verify_gait", failing)
    base = dict(fixtures=("elbow",), clearances=(1.6,), frictions=(0.45,), bend_radii_m=(0.5,), population=4,
                iterations=1, horizon_s=3.0, verify_top=1)
    (task,) = ce.CeilingConfig(**base, verify_seeds=False).cells()
    row = ce.search_cell(task)
    assert row["n_verify"] == 1 and len(seen) == 1
    seen.clear()
    (task,) = ce.CeilingConfig(**base).cells()
    row = ce.search_cell(task)
    nominal = build_scene(SceneParams(fixture="elbow", clearance=1.6, friction=0.45, bend_radius_m=0.5,
                                      length_m=task["length_m"])).snake.gait
    assert row["n_verify"] == len(seen) >= 2
    assert any(p["amplitude_rad"] == pytest.approx(nominal.amplitude_rad) and p["steer_gain"] == 1.0 for p in seen)
    assert any(p["amplitude_rad"] == pytest.approx(0.25) and p["phase_lag_rad"] == pytest.approx(-1.5) for p in seen)
    tuned = shipped_nominal()  # every campaign controller's nominal is among the gaits a ceiling verifies
    assert any(p["amplitude_rad"] == pytest.approx(tuned.amplitude_rad)
               and p["frequency_hz"] == pytest.approx(tuned.omega_rad_s / (2 * math.pi))
               and math.exp(p["log_stiffness"]) == pytest.approx(tuned.stiffness_nm_per_rad) for p in seen)
    assert row["progress_m"] == pytest.approx(0.01 * len(seen))  # the best evidence is kept, whichever ran it


# --------------------------------------------------------------------------------------
# verification under the safety supervisor (`snakeop ceiling --supervised`)


def _direct_supervised(params: SceneParams, p: dict, time_limit_s: float) -> tuple[str, float, float, float]:
    """(verdict, share of ticks engaged, best head_s, time of the verdict): this file's own loop of the gait with a
    `SafetySupervisor` of its own acting as `GaitPipeline` lets it act: its amplitude scale
    multiplies the wave, its stiffness scale the stiffness, the damping follows √k; its
    progress input measured ÷ commanded amplitude (one-period running mean squares)."""
    scene = build_scene(params)
    rig = Rig(scene, sensor_noise=False)
    sp = scene.snake
    dt, act = sp.control_period_s, sp.actuator
    sup = SafetySupervisor(sp, SupervisorConfig())
    s, i = np.asarray(sp.joint_s), np.arange(sp.n_joints)
    K = np.full(sp.n_joints, math.exp(p["log_stiffness"]))
    ms_q = ms_c = 0.0
    a = dt * p["frequency_hz"]
    q_prev = np.zeros(sp.n_joints)
    obs = rig.reset()
    head, engaged = [], []
    for n in range(int(round(time_limit_s / dt))):
        t = n * dt
        ms_q += a * (np.mean(np.clip(obs.q, -math.pi, math.pi) ** 2) - ms_q)
        ms_c += a * (np.mean(q_prev ** 2) - ms_c)
        prog = None if ms_c < 1e-4 else math.sqrt(ms_q / ms_c)
        out = sup.step(obs.t, current_norm=np.abs(obs.current) / act.peak_current_a,
                       pressure_norm=obs.pressure / sp.sensors.max_safe_skin_load_n, progress=prog)
        q = min(1.0, t) * out.amp_scale * p["amplitude_rad"] * (1 + p["modulation"] * (s - 0.5)) * np.sin(
            2 * math.pi * p["frequency_hz"] * t + i * p["phase_lag_rad"])
        q = np.clip(q, -sp.joint_limit_rad, sp.joint_limit_rad)
        k = np.clip(K * out.stiffness_scale, *act.stiffness_range_nm_per_rad)
        c = np.clip(act.damping_nms_per_rad * np.sqrt(k / act.stiffness_nm_per_rad), *act.damping_range_nms_per_rad)
        rig.apply(Command(q, k, c))
        obs = rig.observe()
        q_prev = q
        head.append(rig.truth()["head_s"])
        engaged.append(out.active)
        if head[-1] >= rig.exit_distance_m:
            break
    verdict, tick = judge(np.array(head), exit_s=rig.exit_distance_m, dt=dt, config=RefereeConfig(time_limit_s))
    return verdict, float(np.mean(engaged[: tick + 1])), float(np.max(head[: tick + 1])), (tick + 1) * dt


def test_a_gait_that_passes_only_by_overloading_the_skin_is_not_passable_under_the_supervisor():
    # the shipped open-loop table passes the κ 1.2 tray with a large, short wave (A ≈ 0.87 rad) that
    # presses a skin strip past the supervisor's enter level from its first second on
    row = load_ceiling().lookup("tray", 1.2, 0.24)
    if row is None or not row.passable:
        pytest.skip("the shipped table no longer passes this cell open loop")
    scene = build_scene(_params_of(row))
    free = ce.verify_gait(scene, row.params, time_limit_s=row.time_limit_s)
    assert free["success"] and free["time_to_exit_s"] == pytest.approx(row.time_to_exit_s, abs=1e-9)
    assert free["supervisor_share"] == 0.0
    held = ce.verify_gait(scene, row.params, time_limit_s=row.time_limit_s, supervisor=SupervisorConfig())
    assert not held["success"] and held["supervisor_share"] > 0.5
    verdict, share, best, _ = _direct_supervised(_params_of(row), row.params, row.time_limit_s)
    assert verdict == held["outcome"]
    assert share == pytest.approx(held["supervisor_share"], abs=1e-9)
    assert best == pytest.approx(held["progress_m"], abs=1e-5)


def test_where_the_supervisor_never_engages_the_supervised_gait_is_the_open_loop_gait(tiny):
    row = load_ceiling(tiny).lookup("straight", 1.8, 0.68)
    scene = build_scene(_params_of(row))
    held = ce.verify_gait(scene, row.params, time_limit_s=row.time_limit_s, supervisor=SupervisorConfig())
    assert held["supervisor_share"] == 0.0
    assert held["success"] and held["time_to_exit_s"] == row.time_to_exit_s  # the same commands, bit for bit


def test_a_supervised_table_is_its_own_and_says_so(tiny, tmp_path, capsys):
    assert load_ceiling(tiny).supervised is False
    before = tiny.read_bytes()
    # extending the open-loop table with supervised rows is refused, on one line, before any work
    assert main([*_TINY, "--clearances", "1.05,1.4,1.8", "--supervised", "--out", str(tiny)]) == 2
    err = capsys.readouterr().err.strip()
    assert "verified without the supervisor" in err and "\n" not in err
    assert tiny.read_bytes() == before
    sup = tmp_path / "sup.csv"
    assert main([*_TINY, "--supervised", "--out", str(sup)]) == 0
    tab = load_ceiling(sup)
    assert tab.supervised is True
    assert json.loads(sup.with_suffix(".json").read_text())["runs"][0]["config"]["supervised"] is True
    assert tab.lookup("straight", 1.8, 0.68).passable and not tab.lookup("straight", 1.05, 0.68).passable
    with pytest.raises(SpecError, match="verified under the safety supervisor"):
        ce.run_ceiling(ce.CeilingConfig(fixtures=("straight",), clearances=(1.4,), frictions=(0.68,)), csv_path=sup)


def test_the_run_record_decides_how_a_table_was_verified(tmp_path):
    csv_path = tmp_path / "t.csv"
    assert table_supervised(csv_path) is None  # no record
    rec = csv_path.with_suffix(".json")
    rec.write_text(json.dumps({"runs": [{"config": {"population": 8}}]}))  # recorded before the option
    assert table_supervised(csv_path) is False
    rec.write_text(json.dumps({"runs": [{"config": {"supervised": True}}, {"config": {"supervised": False}}]}))
    with pytest.raises(SpecError, match="both with and without"):
        table_supervised(csv_path)
    rec.write_text("{not json")
    with pytest.raises(SpecError, match="not a ceiling run record"):
        table_supervised(csv_path)
    with pytest.raises(SpecError):
        ce.CeilingConfig(supervised="yes")


def test_the_overload_script_replays_the_tables_runs_with_the_supervisor_watching(tiny, tmp_path):
    from _scripts import run_script

    out = tmp_path / "ov.json"
    r = run_script("ceiling_overload.py", "--ceiling", str(tiny), "--out", str(out))
    assert r.returncode == 0, r.stderr
    d = json.loads(out.read_text())
    row = load_ceiling(tiny).lookup("straight", 1.8, 0.68)
    (cell,) = d["cells"]  # the one passable cell
    assert cell["cell_id"] == row.cell_id and cell["outcome"] == "success"
    assert cell["time_to_exit_s"] == cell["table_time_to_exit_s"] == row.time_to_exit_s  # the same commands
    assert cell["supervisor_share"] == 0.0 and cell["over_safe_load_share"] == 0.0  # a wide pipe: nothing to watch
    for args, said in ((["--ceiling", str(tmp_path / "none.csv")], "no such file"),
                       (["--ceiling", str(tiny), "--fixtures", "tray"], "no passable cell")):
        r = run_script("ceiling_overload.py", *args, "--out", str(tmp_path / "x.json"))
        assert r.returncode == 2 and said in r.stderr and r.stderr.strip().count("\n") == 0, r.stderr


def test_shipped_supervised_table_is_the_same_cells_and_its_verdicts_replay():
    from snakeop.analysis.ceiling import SUPERVISED_PATH

    if not SUPERVISED_PATH.exists():
        pytest.skip("no shipped supervised ceiling table")
    held, free = load_ceiling(SUPERVISED_PATH), load_ceiling()
    assert held.supervised is True and free.supervised is False
    assert set(held.rows) == set(free.rows)
    for r in held.rows.values():
        assert r.status == "ok" and r.passable == (r.outcome == "success")
    # its quickest passable open-space cell, and a jam in a cell the open-loop table passes,
    # replayed by this file's own supervised loop
    open_space = [r for r in held.rows.values() if r.fixture in ("straight", "rubble", "tray")]
    quick = min((r for r in open_space if r.passable), key=lambda r: r.time_to_exit_s)
    lost = next(r for r in open_space if r.outcome == "jam" and free.rows[r.cell_id].passable)
    for row in (quick, lost):
        verdict, share, best, t = _direct_supervised(_params_of(row), row.params, row.time_limit_s)
        assert verdict == row.outcome, row.cell_id
        if row.passable:
            assert t == pytest.approx(row.time_to_exit_s, abs=1e-9)
        else:
            assert best == pytest.approx(row.jam_head_s, abs=1e-5) and share > 0.5


def test_a_seed_tables_passing_gait_is_the_cells_first_warm_start(tiny, tmp_path, monkeypatch):
    seen = {}
    real = ce.search_cell

    def spy(task, **kw):
        seen[task["cell_id"]] = task["warm"]
        return real(task, **kw)

    monkeypatch.setattr(ce, "search_cell", spy)
    cfg = ce.CeilingConfig(fixtures=("straight",), clearances=(1.05, 1.8), frictions=(0.68,), length_m=0.25,
                           time_limit_s=30.0, population=4, iterations=1, horizon_s=4.0, verify_top=1,
                           supervised=True, seed_table=str(tiny))
    ce.run_ceiling(cfg, csv_path=tmp_path / "s.csv", workers=1)
    free = load_ceiling(tiny)
    assert seen[cell_id("straight", 1.8, 0.68)][0] == free.lookup("straight", 1.8, 0.68).params
    assert seen[cell_id("straight", 1.05, 0.68)] == []  # the seed table did not pass it: nothing handed on
    meta = json.loads((tmp_path / "s.json").read_text())
    assert meta["runs"][0]["config"]["seed_table"] == str(tiny)
    with pytest.raises(SpecError, match="no such file"):
        ce.CeilingConfig(seed_table=str(tmp_path / "none.csv"))
