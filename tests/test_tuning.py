"""The tuned nominal gait: its file format, the shipped asset, the registry defaults, the procedure."""

import json
import math
import tomllib

import numpy as np
import pytest

from snakeop.cli import main
from snakeop.control.fixed import OpenLoopSerpenoid
from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.control.nominal import NOMINAL_GAIT_PATH, NOMINAL_SIDECAR_PATH, shipped_nominal
from snakeop.control.registry import CONTROLLERS, REGISTRY, make_controller
from snakeop.core.contract import Observation, SceneInfo
from snakeop.core.errors import SpecError
from snakeop.core.spec import SnakeSpec
from snakeop.dynamics.disturbances import disturbance_from_dict
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.experiments.campaign import CampaignConfig, ScenarioSpace, sample_design, scene_params
from snakeop.experiments.tuning import TRAINING_DESIGN_SEEDS, NominalTuningConfig, tune_nominal
from snakeop.serpenoid import ImpedanceMap
from snakeop.serpenoid.gait import SerpenoidParams
from snakeop.serpenoid.gait_file import NominalGait, gait_from_dict, load_gait, save_gait

SPEC = SnakeSpec()
CHEAP = {"mpc_privileged": {"population": 4, "iterations": 1, "horizon_s": 0.5},
         "mpc_proprio": {"population": 4, "iterations": 1, "horizon_s": 0.5}}


def _asset():
    """The shipped gait file read as plain TOML (independent of load_gait)."""
    return tomllib.loads(NOMINAL_GAIT_PATH.read_text())


def _zero_obs(sp=SPEC):
    z = np.zeros(sp.n_joints)
    return Observation(t=0.0, q=z, qd=z, current=z, accel=np.zeros((sp.n_links, 3)),
                       pressure=np.zeros(len(sp.strip_names)), module_ok=np.ones(sp.n_links, bool))


# ---- the gait file format ---------------------------------------------------------------

def test_nominal_gait_file_round_trip_is_exact(tmp_path):
    g = NominalGait(amplitude_rad=0.1 + 0.25, omega_rad_s=math.pi / 3, phase_lag_rad=-1.5 + 1e-9,
                    offsets_rad=tuple(0.01 * k - 0.07 for k in range(15)), stiffness_nm_per_rad=6.0 + 1e-12)
    back = load_gait(save_gait(g, tmp_path / "g.toml"))
    assert type(back) is NominalGait and back == g
    assert tomllib.loads((tmp_path / "g.toml").read_text())["stiffness_nm_per_rad"] == 6.0 + 1e-12
    assert gait_from_dict(g.to_dict()) == g
    # a file without the stiffness stays a plain SerpenoidParams (the spec's servo stiffness)
    p = SerpenoidParams(amplitude_rad=0.3, omega_rad_s=2.0, phase_lag_rad=-1.0)
    back = load_gait(save_gait(p, tmp_path / "p.toml"))
    assert type(back) is SerpenoidParams and back == p
    assert "stiffness_nm_per_rad" not in (tmp_path / "p.toml").read_text()


@pytest.mark.parametrize("value, needle", [("0.0", "stiffness_nm_per_rad"), ("-3.0", "stiffness_nm_per_rad"),
                                           ("'stiff'", "must be a number"), ("nan", "stiffness_nm_per_rad")])
def test_bad_stiffness_in_a_gait_file_names_the_file(tmp_path, value, needle):
    p = tmp_path / "bad.toml"
    p.write_text(f"amplitude_rad = 0.3\nfrequency_hz = 0.5\nphase_lag_rad = -1.0\nstiffness_nm_per_rad = {value}\n")
    with pytest.raises(ValueError) as ei:
        load_gait(p)
    assert str(p) in str(ei.value) and needle in str(ei.value)


def test_a_stiffness_outside_the_servo_range_is_refused_by_the_pipeline():
    lo, hi = SPEC.actuator.stiffness_range_nm_per_rad
    g = NominalGait.of(SerpenoidParams.from_spec(SPEC), 2.0 * hi)
    ctrl = make_controller("fixed", nominal=g)
    with pytest.raises(SpecError, match="servo range"):
        ctrl.reset(SceneInfo(spec=SPEC))


# ---- the shipped asset and the registry defaults ----------------------------------------

def test_shipped_nominal_is_the_asset_file():
    a = _asset()
    g = shipped_nominal()
    assert isinstance(g, NominalGait)
    assert g.amplitude_rad == a["amplitude_rad"] and g.phase_lag_rad == a["phase_lag_rad"]
    assert g.omega_rad_s == a["omega_rad_s"] and g.stiffness_nm_per_rad == a["stiffness_nm_per_rad"]
    # and the sidecar names this gait as the verified best of its procedure
    side = json.loads(NOMINAL_SIDECAR_PATH.read_text())
    assert NominalGait.from_dict(side["best"]["gait"]) == g
    for k in ("budget", "search_scenes", "verify_scenes", "code_version", "package_versions", "verification"):
        assert side[k], k


def test_sidecar_best_is_the_top_verified_candidate_and_scenes_are_training_draws():
    side = json.loads(NOMINAL_SIDECAR_PATH.read_text())
    rows = side["verification"]
    best = max(rows, key=lambda r: (r["success_rate"], r["mean_progress_m"]))
    assert best["candidate"] == side["best"]["candidate"]
    g = best["gait"]
    assert shipped_nominal().frequency_hz == pytest.approx(g["frequency_hz"], abs=1e-9)
    assert shipped_nominal().stiffness_nm_per_rad == g["stiffness_nm_per_rad"]
    # each row's scores are the mean of its per-scene traversals
    for r in rows:
        assert r["success_rate"] == pytest.approx(np.mean([p["success"] for p in r["per_scene"]]))
        assert r["mean_progress_m"] == pytest.approx(np.mean([p["progress_m"] for p in r["per_scene"]]))
    cfg = NominalTuningConfig.from_dict(side["config"])
    space = ScenarioSpace(length_m=cfg.length_m)
    assert side["search_scenes"] == json.loads(json.dumps(list(
        sample_design(space, cfg.n_search_scenes, TRAINING_DESIGN_SEEDS["search"]).scenarios)))
    assert side["verify_scenes"] == json.loads(json.dumps(list(
        sample_design(space, cfg.n_verify_scenes, TRAINING_DESIGN_SEEDS["verify"]).scenarios)))
    # held back: no verification scenario is a search scenario
    assert not {s["scenario_id"] for s in side["search_scenes"]} & {s["scenario_id"] for s in side["verify_scenes"]}


@pytest.mark.parametrize("name", [c for c in CONTROLLERS() if not REGISTRY[c].own_gait])
def test_every_registry_factory_defaults_to_the_shipped_nominal(name):
    a = _asset()
    ctrl = make_controller(name, **CHEAP.get(name, {}))
    scene = build_scene(SceneParams(fixture="straight", clearance=1.6, length_m=1.5)) if REGISTRY[name].privileged else None
    if scene is not None:  # the loop's order for a privileged controller: the plant, then the reset
        ctrl.attach(Rig(scene))
    ctrl.reset(SceneInfo(spec=SPEC, privileged=scene))
    p = ctrl.gait.params
    assert (p.amplitude_rad, p.omega_rad_s, p.phase_lag_rad) == (a["amplitude_rad"], a["omega_rad_s"],
                                                                 a["phase_lag_rad"])
    assert ctrl.impedance.k0 == a["stiffness_nm_per_rad"]
    k, _ = ctrl.impedance.gains(np.zeros(SPEC.n_joints))
    np.testing.assert_array_equal(k, a["stiffness_nm_per_rad"])


def test_the_fixed_baseline_sends_the_tuned_stiffness_and_the_spec_damping_ratio():
    a = _asset()
    ctrl = make_controller("fixed")
    ctrl.reset(SceneInfo(spec=SPEC))
    cmd = ctrl.step(_zero_obs())
    np.testing.assert_array_equal(cmd.stiffness, a["stiffness_nm_per_rad"])
    act = SPEC.actuator
    # zeta = c / (2 sqrt(k J)) stays the spec's nominal one: c = c0 sqrt(k / k0)
    np.testing.assert_allclose(cmd.damping, act.damping_nms_per_rad * math.sqrt(
        a["stiffness_nm_per_rad"] / act.stiffness_nm_per_rad), rtol=1e-12)


def test_fixed_open_space_runs_the_spec_default_and_takes_no_nominal():
    ctrl = make_controller("fixed_open_space")
    assert not REGISTRY["fixed_open_space"].privileged
    ctrl.reset(SceneInfo(spec=SPEC))
    p, g = ctrl.gait.params, SPEC.gait
    assert (p.amplitude_rad, p.omega_rad_s, p.phase_lag_rad) == (g.amplitude_rad, g.omega_rad_s, g.phase_lag_rad)
    assert p.offsets_rad is None
    cmd = ctrl.step(_zero_obs())
    np.testing.assert_array_equal(cmd.stiffness, SPEC.actuator.stiffness_nm_per_rad)
    np.testing.assert_allclose(cmd.damping, SPEC.actuator.damping_nms_per_rad, rtol=1e-12)
    with pytest.raises(SpecError, match="own fixed gait"):
        make_controller("fixed_open_space", nominal=shipped_nominal())


def test_campaign_default_nominal_is_the_shipped_gait_and_skips_the_reference_row():
    cfg = CampaignConfig(controllers=("fixed", "fixed_open_space", "impedance"))
    assert NominalGait.from_dict(cfg.nominal) == shipped_nominal()
    assert cfg.identity()["nominal"]["stiffness_nm_per_rad"] == _asset()["stiffness_nm_per_rad"]
    assert cfg.controller_kw("fixed")["nominal"] == shipped_nominal()
    assert cfg.controller_kw("impedance")["nominal"] == shipped_nominal()
    assert "nominal" not in cfg.controller_kw("fixed_open_space")
    # a user's plain gait still goes to every controller but the reference row
    user = SerpenoidParams(amplitude_rad=0.3, omega_rad_s=2.0, phase_lag_rad=-1.2)
    cfg = CampaignConfig(controllers=("fixed", "fixed_open_space"), nominal=user.to_dict())
    assert cfg.controller_kw("fixed")["nominal"] == user and "nominal" not in cfg.controller_kw("fixed_open_space")


def test_open_loop_gait_uses_the_nominal_stiffness_at_the_spec_damping_ratio():
    g = NominalGait.of(SerpenoidParams.from_spec(SPEC), 5.0)
    ctrl = OpenLoopSerpenoid(gait=g)
    ctrl.reset(SceneInfo(spec=SPEC))
    cmd = ctrl.step(_zero_obs())
    np.testing.assert_array_equal(cmd.stiffness, 5.0)
    imp = ImpedanceMap(SPEC)
    np.testing.assert_allclose(imp.damping_ratio_of(cmd.stiffness, cmd.damping), imp.damping_ratio, rtol=1e-12)


# ---- the tuned gait against the open-space default --------------------------------------

def _progress(ctrl_name, scenario, time_limit_s):
    scene = build_scene(scene_params(scenario))
    seed = int(scenario["seed"])
    rig = Rig(scene, seed=seed, disturbances=[disturbance_from_dict(d) for d in scenario["disturbances"]])
    tr = run_traversal(rig, make_controller(ctrl_name, scene.snake), config=LoopConfig(time_limit_s=time_limit_s),
                       seed=seed)
    return float(tr.log["head_s"][-1])


# two held-back training scenes (verification design, non-elbow), 20 s each
HELD_BACK = (1, 5)  # rubble κ 1.8 and straight κ 1.6 (tuning verified both at 1 m in ~21-24 s)
MARGIN_M = 0.3


def test_tuned_gait_beats_the_open_space_default_on_held_back_training_scenes():
    design = sample_design(ScenarioSpace(length_m=1.0), 8, TRAINING_DESIGN_SEEDS["verify"]).scenarios
    for i in HELD_BACK:
        sc = design[i]
        assert sc["fixture"] != "elbow"
        tuned, open_space = _progress("fixed", sc, 20.0), _progress("fixed_open_space", sc, 20.0)
        assert tuned > open_space + MARGIN_M, (sc["fixture"], sc["clearance"], tuned, open_space)


# ---- the procedure ------------------------------------------------------------------------

TINY = NominalTuningConfig(n_search_scenes=2, n_verify_scenes=1, population=4, iterations=2, horizon_s=4.0,
                           skip_s=1.0, n_verify=1, time_limit_s=3.0)


def test_tune_nominal_resumes_from_its_checkpoint_and_states_its_budget(tmp_path):
    ck = tmp_path / "ck.json"
    a = tune_nominal(TINY, checkpoint=ck)
    state = json.loads(ck.read_text())
    assert len(state["cem"]) == TINY.iterations and len(state["verify"]) == TINY.n_verify + 1
    b = tune_nominal(TINY, checkpoint=ck)  # everything is in the checkpoint: same answer, nothing re-run
    assert b["best"] == a["best"] and b["verification"] == a["verification"] and b["cem"] == a["cem"]
    sp = a["budget"]["spent"]
    assert sp["rollouts"] == TINY.population * TINY.iterations * TINY.n_search_scenes == a["budget"]["stated"]["rollouts"]
    assert sp["traversals"] == (TINY.n_verify + 1) * TINY.n_verify_scenes
    assert {r["candidate"] for r in a["verification"]} == {"search_0", "open_space_default"}
    with pytest.raises(SpecError, match="another tuning config"):
        tune_nominal(NominalTuningConfig.from_dict({**TINY.to_dict(), "cem_seed": 1}), checkpoint=ck)


@pytest.mark.parametrize("kw, needle", [({"search_seed": 5}, "training design seed"),
                                        ({"verify_seed": TRAINING_DESIGN_SEEDS["search"]}, "must differ"),
                                        ({"population": 2}, "population"),
                                        ({"stiffness_nm_per_rad": (5.0, 2.0)}, "low < high")])
def test_tuning_config_refuses_campaign_seeds_and_bad_boxes(kw, needle):
    with pytest.raises(SpecError, match=needle):
        NominalTuningConfig(**kw)


def test_tune_cli_writes_a_loadable_gait_file_and_its_sidecar(tmp_path, capsys):
    out = tmp_path / "tune"
    args = ["tune", "--search-scenes", "2", "--verify-scenes", "1", "--population", "4", "--iterations", "1",
            "--horizon", "5", "--verify", "1", "--time-limit", "3", "--out", str(out), "--no-progress"]
    assert main(args) == 0
    g = load_gait(out / "nominal_gait.toml")
    side = json.loads((out / "nominal_gait.json").read_text())
    assert isinstance(g, NominalGait) and g == NominalGait.from_dict(side["best"]["gait"])
    assert side["config"]["population"] == 4 and (out / "tune_checkpoint.json").exists()
    assert "nominal gait" in capsys.readouterr().out


def test_tune_cli_refuses_a_bad_budget_in_one_line(tmp_path, capsys):
    assert main(["tune", "--population", "2", "--out", str(tmp_path / "t")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("snakeop tune: error:") and "population" in err and "\n" not in err
