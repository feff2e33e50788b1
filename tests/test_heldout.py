"""The held-out campaign: shipped passages as campaign fixtures and `preset("heldout")`."""

from __future__ import annotations

import collections
import json
import math
import shutil
import tomllib

import mujoco
import numpy as np
import pytest

from snakeop.analysis.store import ResultsStore
from snakeop.cli import main
from snakeop.core.errors import SpecError
from snakeop.core.spec import SnakeSpec
from snakeop.dynamics.passage import parse_passage
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import build_scene
from snakeop.experiments import scenarios
from snakeop.experiments.campaign import (
    HELDOUT_FIXTURES,
    HELDOUT_SEED,
    PRESETS,
    build_trials,
    ScenarioSpace,
    preset,
    sample_design,
    scenario_id,
    scene_params,
)

D_M = SnakeSpec().diameter_m

# head progress to each passage's exit, summed by hand from the files' pieces (m)
EXIT_M = {
    "s_bend": 0.2 + 0.5 * math.radians(60) + 0.4 * math.radians(135) + 0.3,
    "bend_60": 0.2 + 0.55 * math.radians(60) + 0.35,
    "bend_135": 0.1 + 0.6 * math.radians(135) + 0.4,
    "narrowing": 1.5,  # exit_m
    "straight_085": 0.85,
}
# the turns of each passage (deg, + left), as the brief states them
TURNS_DEG = {"s_bend": [60, -135], "bend_60": [60], "bend_135": [-135], "narrowing": [], "straight_085": []}


@pytest.fixture(scope="module")
def design():
    cfg = preset("heldout")
    return cfg, sample_design(cfg.space, cfg.n_scenarios, cfg.seed)


def test_shipped_passages_are_the_heldout_fixtures():
    assert set(scenarios.passage_fixtures()) == set(HELDOUT_FIXTURES)
    for fx in HELDOUT_FIXTURES:
        pp = scenarios.fixture_passage(fx)
        assert pp.name == fx.split(":", 1)[1]
        turns = [round(math.degrees(p.angle_rad), 9) for p in pp.pieces if hasattr(p, "angle_rad")]
        assert turns == TURNS_DEG[pp.name]
        assert pp.exit_distance_m == pytest.approx(EXIT_M[pp.name], abs=1e-12)
    assert scenarios.fixture_passage("passage:narrowing").profile == ((0.2, 1.8), (1.2, 1.3))


def test_heldout_preset_configuration(design):
    cfg, d = design
    assert "heldout" in PRESETS
    assert (cfg.name, cfg.n_scenarios, cfg.time_limit_s, cfg.seed) == ("heldout", 20, 60.0, HELDOUT_SEED)
    assert HELDOUT_SEED not in {preset(p).seed for p in PRESETS if p != "heldout"} and HELDOUT_SEED < 7_000_000
    assert len(d) == 20 and d.n_rejected == 0
    # stratified: 20 scenarios over 5 passages, 2 κ, 2 frictions
    assert collections.Counter(s["fixture"] for s in d) == {f: 4 for f in HELDOUT_FIXTURES}
    assert collections.Counter(s["clearance"] for s in d) == {1.5: 10, 1.7: 10}
    assert collections.Counter(s["friction"] for s in d) == {0.38: 10, 0.5: 10}
    # marginally stratified, not one per cell: the 135° bend's four are three at κ 1.7, one at 1.5
    assert collections.Counter(s["clearance"] for s in d if s["fixture"] == "passage:bend_135") == {1.7: 3, 1.5: 1}
    assert {(s["sensor_condition"], s["disturbance"], s["payload_kg"]) for s in d} == {("nominal", "none", 0.0)}
    assert all(s["disturbances"] == [] and s["bend_radius_m"] is None for s in d)
    assert len(set(d.ids())) == 20


def test_heldout_design_builds_every_scene_with_the_scenario_settings(design):
    _, d = design
    for sc in d:
        name = sc["fixture"].split(":", 1)[1]
        scene = build_scene(scene_params(sc))
        assert scene.spec.modelname == f"snakeop_{name}"
        # the narrowest width is the scenario's κ times the diameter, for a profile too
        assert scene.width_m == pytest.approx(sc["clearance"] * D_M, abs=1e-12)
        assert sc["width_m"] == pytest.approx(sc["clearance"] * D_M, abs=1e-12)
        # the exit is the passage's own, and the scenario states it
        assert sc["length_m"] == pytest.approx(EXIT_M[name], abs=1e-9)
        assert Rig(scene, seed=0).exit_distance_m == pytest.approx(EXIT_M[name], abs=1e-9)
        # the liner friction is the scenario's, not the file's (0.45 or 0.32)
        model = scene.compile()
        floor = [model.geom_friction[g, 0] for g in range(model.ngeom)
                 if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE]
        assert floor == [pytest.approx(sc["friction"])]
        assert scene.passage.seed == sc["scene_seed"]


def test_narrowing_profile_scaled_to_its_narrowest_kappa():
    sc = _one("passage:narrowing", 1.5)
    scene = build_scene(scene_params(sc))
    # 1.8 → 1.3 scaled by 1.5 / 1.3: 2.0769… → 1.5, breakpoints where the file has them
    assert scene.width_at(0.2) == pytest.approx(1.8 * 1.5 / 1.3 * D_M, abs=1e-9)
    assert scene.width_at(1.2) == pytest.approx(1.5 * D_M, abs=1e-12)
    assert scene.width_at(0.7) == pytest.approx(0.5 * (1.8 * 1.5 / 1.3 + 1.5) * D_M, abs=1e-9)
    assert scene.width_at(1.45) == pytest.approx(1.5 * D_M, abs=1e-12)


def test_scene_params_round_trips(design):
    _, d = design
    for sc in d:
        back = json.loads(json.dumps(sc))  # as the design file and the store hold it
        assert scenario_id(back) == sc["scenario_id"]
        got = scene_params(back)
        assert got == scene_params(sc)
        # an independent reading of the file with the scenario's settings put in by hand
        name = sc["fixture"].split(":", 1)[1]
        raw = tomllib.loads((scenarios.PASSAGE_DIR / f"{name}.toml").read_text())
        raw.update(friction=sc["friction"], seed=sc["scene_seed"])
        if isinstance(raw["clearance"], list):
            k = sc["clearance"] / min(c for _, c in raw["clearance"])
            raw["clearance"] = [[s, c * k] for s, c in raw["clearance"]]
        else:
            raw["clearance"] = sc["clearance"]
        want = parse_passage(raw)
        assert got.with_(clearance=want.clearance) == want
        assert np.allclose(np.array(got.profile), np.array(want.profile), rtol=0, atol=1e-9)
        assert build_scene(got).xml == build_scene(scene_params(back)).xml


def test_paper_fixtures_unchanged_beside_passages():
    space = ScenarioSpace(fixtures=("elbow", "straight", "passage:s_bend"), clearances=(1.4,), frictions=(0.45,),
                          sensor_conditions=("nominal",), disturbances=("none",), disturbance_weights=None,
                          length_m=0.6)
    d = sample_design(space, 6, 3)
    for sc in d:
        if sc["fixture"] == "elbow":
            assert sc["bend_radius_m"] in space.bend_radii_m and "passage_sha256" not in sc
            assert type(scene_params(sc)).__name__ == "SceneParams"
        elif sc["fixture"] == "straight":
            assert sc["bend_radius_m"] is None and sc["length_m"] == 0.6 and "passage_sha256" not in sc
        else:
            assert sc["bend_radius_m"] is None and sc["length_m"] == pytest.approx(EXIT_M["s_bend"], abs=1e-9)


def test_unknown_passage_and_changed_file(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="unknown fixture 'passage:nope'"):
        ScenarioSpace(fixtures=("passage:nope",))
    with pytest.raises(SpecError, match="no shipped passage"):
        scene_params(dict(_one("passage:bend_60", 1.5), fixture="passage:../passages/bend_60"))
    sc = _one("passage:bend_60", 1.5)
    copy = tmp_path / "passages"
    shutil.copytree(scenarios.PASSAGE_DIR, copy)
    monkeypatch.setattr(scenarios, "PASSAGE_DIR", copy)
    scene_params(sc)  # same text: fine
    (copy / "bend_60.toml").write_text((copy / "bend_60.toml").read_text().replace("radius_m = 0.55", "radius_m = 0.6"))
    with pytest.raises(SpecError, match="has changed since this scenario was drawn"):
        scene_params(sc)


def test_cli_heldout_evaluate_then_report(tmp_path, capsys):
    out = tmp_path / "ho"
    assert main(["evaluate", "--preset", "heldout", "--scenarios", "2", "--controllers", "fixed", "--time-limit", "3",
                 "--workers", "1", "--out", str(out), "--no-progress"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["n_new"] == 2 and summary["complete"]
    with ResultsStore(out / "results.sqlite") as st:
        rows = st.rows(campaign="heldout")
    assert len(rows) == 2
    for r in rows:
        name = r["fixture"].split(":", 1)[1]
        assert r["fixture"] in HELDOUT_FIXTURES
        assert r["width_m"] == pytest.approx(r["clearance"] * D_M)
        assert r["sim_duration_s"] == pytest.approx(3.0)
        # progress is measured against the passage's own exit
        assert r["distance_m"] / r["progress_frac"] == pytest.approx(EXIT_M[name], rel=1e-9)
    rep = tmp_path / "rep"
    assert main(["report", "--store", str(out / "results.sqlite"), "--out", str(rep), "--n-boot", "100"]) == 0
    text = (rep / "report.md").read_text()
    assert all(r["fixture"] in text for r in rows)


def _one(fixture: str, kappa: float) -> dict:
    space = ScenarioSpace(fixtures=(fixture,), clearances=(kappa,), frictions=(0.38,), sensor_conditions=("nominal",),
                          disturbances=("none",), disturbance_weights=None)
    return dict(sample_design(space, 1, 11)[0])


def test_heldout_refuses_a_length(capsys):
    with pytest.raises(ValueError, match="each passage has its own exit"):
        preset("heldout", length_m=1.0)
    assert main(["evaluate", "--preset", "heldout", "--length", "1.0", "--controllers", "fixed"]) == 2
    assert "each passage has its own exit" in capsys.readouterr().err


def test_time_per_metre_gives_each_scenario_a_limit_in_proportion_to_its_exit(design):
    _, d = design
    cfg = preset("heldout", time_per_m_s=60.0)
    for sc in d:
        name = sc["fixture"].split(":", 1)[1]
        # the rig's own exit distance, and the hand-summed one, agree with the campaign's
        rig = Rig(build_scene(scene_params(sc)), seed=int(sc["seed"]))
        assert scenarios.exit_distance_m(sc) == pytest.approx(rig.exit_distance_m, abs=1e-9)
        assert cfg.loop_for(sc)["time_limit_s"] == pytest.approx(60.0 * EXIT_M[name], abs=1e-3)
        assert preset("heldout").loop_for(sc)["time_limit_s"] == 60.0
    # the S-bend and the 135° bend get about twice the paper preset's 60 s for its 1 m exits
    assert {round(cfg.loop_for(s)["time_limit_s"]) for s in d if s["fixture"] == "passage:s_bend"} == {118}
    tasks = build_trials(cfg.with_(controllers=("fixed",)), d)
    assert sorted({t["loop"]["time_limit_s"] for t in tasks}) == sorted({round(60.0 * v, 3) for v in EXIT_M.values()})
    # the campaign's identity changes with it, and without it stays what earlier stores hold
    assert cfg.identity()["loop"]["time_per_m_s"] == 60.0
    assert "time_per_m_s" not in preset("heldout").identity()["loop"]
    with pytest.raises(ValueError, match="time_per_m_s"):
        preset("heldout", time_per_m_s=0.0)
    # the paper fixtures' exits too: 1 m, and an elbow's own length (1.25 m for the widest bends)
    paper = preset("paper", time_per_m_s=60.0)
    pd = sample_design(paper.space, paper.n_scenarios, paper.seed)
    picks = [next(s for s in pd if s["fixture"] == f) for f in ("straight", "rubble", "tray")]
    picks += [next(s for s in pd if s["fixture"] == "elbow" and scenarios.exit_distance_m(s) == e) for e in (1.0, 1.25)]
    for sc in picks:
        rig = Rig(build_scene(scene_params(sc)), seed=int(sc["seed"]))
        assert scenarios.exit_distance_m(sc) == pytest.approx(rig.exit_distance_m, abs=1e-9)
        assert paper.loop_for(sc)["time_limit_s"] == pytest.approx(60.0 * rig.exit_distance_m, abs=1e-3)


def test_cli_time_per_metre_runs_each_trial_to_its_own_limit(tmp_path, capsys):
    out = tmp_path / "ho"
    assert main(["evaluate", "--preset", "heldout", "--scenarios", "2", "--controllers", "fixed", "--time-per-m", "2",
                 "--workers", "1", "--out", str(out), "--no-progress"]) == 0
    assert "2 s per metre of each exit" in capsys.readouterr().err
    with ResultsStore(out / "results.sqlite") as st:
        rows = st.rows(campaign="heldout")
    assert len(rows) == 2
    for r in rows:
        limit = 2.0 * EXIT_M[r["fixture"].split(":", 1)[1]]
        assert r["success"] == 0 and r["config"]["loop"]["time_limit_s"] == pytest.approx(limit, abs=1e-3)
        assert r["sim_duration_s"] == pytest.approx(limit, abs=0.02)
    # resuming the same store under a flat limit is refused before any traversal
    assert main(["evaluate", "--preset", "heldout", "--scenarios", "2", "--controllers", "fixed", "--time-limit", "3",
                 "--workers", "1", "--out", str(out), "--no-progress"]) == 2
    assert "another design" in capsys.readouterr().err
    assert main(["evaluate", "--preset", "heldout", "--controllers", "fixed", "--time-limit", "3",
                 "--time-per-m", "2", "--out", str(tmp_path / "x")]) == 2
    assert "not both" in capsys.readouterr().err and not (tmp_path / "x").exists()
