"""The teacher that optimises the curvature channel with ΔA, Δφ and Δk (privileged), the
evaluator's travelling offsets it scores them through, and its labels as training data."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from snakeop.control.pipeline import GaitPipeline
from snakeop.core.contract import SceneInfo
from snakeop.core.errors import SpecError
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.experiments.bend_teacher import BendTeacher, BendTeacherConfig, label_traversal, summarise
from snakeop.experiments.steer_dagger import CentrelineSteering, SteerExpertConfig
from snakeop.mpc_baselines.field_basis import FieldBasis, FieldEvaluator, PlantState


def _state(params: SceneParams, t_s: float = 2.0):
    scene = build_scene(params)
    rig = Rig(scene, seed=params.seed)
    pipe = GaitPipeline(CentrelineSteering(SteerExpertConfig()), slip_factor=SteerExpertConfig().slip_factor)
    pipe.attach(rig)
    obs = rig.reset(seed=params.seed)
    pipe.reset(SceneInfo(spec=scene.snake, privileged=scene), seed=params.seed)
    while rig.t < t_s:
        rig.apply(pipe.step(obs))
        obs = rig.observe()
    return scene, rig, pipe, PlantState.capture(rig, pipe.gait, nominal_stiffness_nm_per_rad=pipe.impedance.k0)


STRAIGHT = SceneParams(fixture="straight", clearance=1.7, friction=0.4, length_m=1.0, seed=3)


def test_a_held_travelling_offset_adds_exactly_to_the_servo_targets_once_ramped():
    scene, _, _, state = _state(STRAIGHT)
    ev = FieldEvaluator(scene, basis=FieldBasis(n_coef=1), max_batch=2)
    sp = scene.snake
    b = np.linspace(-0.05, 0.05, sp.n_joints)
    n = int(round(3.0 / sp.control_period_s))
    corr = np.zeros((2, 3, sp.n_joints))
    u = ev.controls(state, corr, n, travel_offsets=np.stack([np.zeros(sp.n_joints), b]))[:, ::sp.substeps]
    ramp = int(math.ceil(0.05 / (state.gait.max_travel_rate * sp.control_period_s))) + 2
    # the wave is additive in the offset (no joint near the knee here): q(b) - q(0) = b after the rate limit
    assert np.max(np.abs(u[0])) < state.gait.limits.knee * state.gait.limits.limit_rad - 0.06
    np.testing.assert_allclose(u[1, ramp:] - u[0, ramp:], np.broadcast_to(b, u[1, ramp:].shape), atol=1e-12)
    # and None is the plain teacher's call (no travelling target)
    u0 = ev.controls(state, corr, n)[:, ::sp.substeps]
    np.testing.assert_array_equal(u0[0], u[0])


def test_in_a_straight_only_the_rules_gain_is_scored_and_the_label_does_not_bend():
    scene, rig, pipe, state = _state(STRAIGHT)
    unit = CentrelineSteering(SteerExpertConfig(gain=1.0))
    unit.attach(rig)
    unit.reset(SceneInfo(spec=scene.snake, privileged=scene))
    cfg = BendTeacherConfig(gains=(0.0, 1.0, 2.0), grid_amp=(0.0,), grid_phase=(0.0, 0.5), grid_impedance=(0.0,),
                            horizon_s=1.5, skip_s=0.5)
    lab = BendTeacher(scene, config=cfg, bounds=pipe.bounds).solve(state, unit.joint_offsets())
    assert not lab.bends and np.all(lab.offsets_rad == 0.0)
    assert lab.gain == 1.0  # no bend: only the rule's gain is scored
    assert lab.n_near_optimal <= 2  # the grid's two candidates, once each
    assert lab.check["rule_m"] == lab.check["no_bend_m"]  # no bend to steer: the same rollout


def test_the_choice_is_min_correction_then_the_rules_gain_among_near_optimal(monkeypatch):
    scene, rig, pipe, state = _state(STRAIGHT, t_s=0.5)
    cfg = BendTeacherConfig(gains=(0.0, 1.0, 2.0), grid_amp=(-0.5, 0.0), grid_phase=(0.0,), grid_impedance=(0.0,),
                            near_opt_tol_m_s=0.001, horizon_s=1.0, skip_s=0.0)
    t = BendTeacher(scene, config=cfg, bounds=pipe.bounds)
    # designed speeds per gain for the grid pairs (ΔA -0.5, 0) and (0, 0): the best is g 2 with
    # ΔA < 0; near it (within 1 mm/s): g 0 and g 2 with ΔA = 0 -> the smaller correction first,
    # then the gain nearest the rule's (a tie here: 0 and 2), then the faster (g 2)
    table = {0.0: [0.010, 0.0193], 1.0: [0.012, 0.015], 2.0: [0.020, 0.0195]}
    real = t.evaluator.evaluate

    def fake(state, C, *, horizon_s, skip_s=0.0, travel_offsets=None):
        if horizon_s != cfg.horizon_s:
            return real(state, C, horizon_s=horizon_s, skip_s=skip_s, travel_offsets=travel_offsets)
        g = float(np.max(np.abs(travel_offsets[0]))) / 0.01 if np.any(travel_offsets) else 0.0
        return {"speed_m_s": np.array(table[round(g)])}

    monkeypatch.setattr(t.evaluator, "evaluate", fake)
    lab = t.solve(state, np.full(scene.snake.n_joints, 0.01))
    assert (lab.delta_amp_rad, lab.gain, lab.speed_m_s) == (0.0, 2.0, 0.0195)
    assert lab.n_near_optimal == 3 and lab.rule_speed_m_s == 0.015
    np.testing.assert_allclose(lab.offsets_rad, 0.02)
    table[1.0] = [0.012, 0.0191]  # now the rule's gain is near-optimal with ΔA = 0: it is the label
    lab = t.solve(state, np.full(scene.snake.n_joints, 0.01))
    assert (lab.delta_amp_rad, lab.gain) == (0.0, 1.0) and lab.n_near_optimal == 4


@pytest.mark.parametrize("kw", [dict(gains=()), dict(gains=(-1.0,)), dict(grid_amp=(2.0,)), dict(skip_s=5.0),
                                dict(horizon_s=0.1), dict(grid_impedance=()), dict(grid_impedance=(1.5,))])
def test_bad_configs_are_refused(kw):
    with pytest.raises(SpecError):
        BendTeacherConfig(**kw)


def test_a_short_traversal_is_labelled_on_schedule_and_summarised():
    cfg = BendTeacherConfig(gains=(0.0, 1.0), grid_amp=(0.0,), grid_phase=(0.0,), grid_impedance=(0.0,), horizon_s=1.0,
                            skip_s=0.0)
    res = label_traversal(STRAIGHT, config=cfg, every_s=1.5, warmup_s=1.0, time_limit_s=4.2)
    assert [round(x["t_s"], 2) for x in res["labels"]] == [1.0, 2.5, 4.0]
    assert not any(x["bends"] for x in res["labels"])
    s = summarise([res])["groups"]
    assert s["straight_like"]["n_labels"] == 3 and s["straight_like"]["straight_zero_bend_share"] == 1.0


def test_impedance_is_searched_with_the_bend_and_the_smallest_correction_wins(monkeypatch):
    scene, rig, pipe, state = _state(STRAIGHT, t_s=0.5)
    cfg = BendTeacherConfig(gains=(1.0,), grid_amp=(0.0,), grid_phase=(0.0,), grid_impedance=(-0.5, 0.0, 0.5),
                            near_opt_tol_m_s=0.001, horizon_s=1.0, skip_s=0.0)
    t = BendTeacher(scene, config=cfg, bounds=pipe.bounds)
    assert cfg.n_candidates == 3 and t._grid.shape == (3, 3)
    speeds = {-0.5: 0.010, 0.0: 0.012, 0.5: 0.020}  # the stiffer wave is clearly faster
    seen = []
    real = t.evaluator.evaluate

    def fake(state, C, *, horizon_s, skip_s=0.0, travel_offsets=None):
        if horizon_s != cfg.horizon_s:
            return real(state, C, horizon_s=horizon_s, skip_s=skip_s, travel_offsets=travel_offsets)
        dk = C[:, 2, 0] * t.basis.scale[2] / pipe.bounds.impedance
        seen.append(np.round(dk, 9).tolist())
        return {"speed_m_s": np.array([speeds[round(float(x), 1)] for x in dk])}

    monkeypatch.setattr(t.evaluator, "evaluate", fake)
    lab = t.solve(state, np.zeros(scene.snake.n_joints))
    assert sorted(seen[0]) == [-0.5, 0.0, 0.5]
    assert lab.delta_impedance == pytest.approx(0.5 * pipe.bounds.impedance) and lab.speed_m_s == 0.020
    speeds[0.0] = 0.0195  # now Δk = 0 is near-optimal: the least correction is the label
    lab = t.solve(state, np.zeros(scene.snake.n_joints))
    assert lab.delta_impedance == 0.0 and lab.n_near_optimal == 2


def test_label_fields_are_the_label_and_a_rejected_label_is_the_rule():
    from snakeop.experiments.bend_teacher import BendLabel, label_fields

    unit = np.linspace(0.0, 0.1, 15)
    w = np.zeros((8, 15))
    w[np.arange(8), np.arange(0, 15, 2)] = 1.0  # grid point j reads joint 2j
    lab = BendLabel(gain=1.5, delta_amp_rad=-0.1, delta_phase_rad=0.2, delta_impedance=0.3, offsets_rad=1.5 * unit,
                    unit_offsets_rad=unit, speed_m_s=0.02, rule_speed_m_s=0.01, n_near_optimal=1,
                    check={"label_m": 0.05, "rule_m": 0.04, "no_bend_m": 0.01, "horizon_s": 6.0}, solve_time_s=1.0)
    assert lab.accepted
    u = label_fields(lab, w)
    np.testing.assert_allclose(u[:3, 0], [-0.1, 0.2, 0.3], rtol=1e-6)
    np.testing.assert_allclose(u[3], 1.5 * unit[::2], rtol=1e-6)
    lab.check["label_m"] = 0.03  # worse than the rule on the continuation: rejected
    assert not lab.accepted
    u = label_fields(lab, w)
    assert np.all(u[:3] == 0.0)
    np.testing.assert_allclose(u[3], unit[::2], rtol=1e-6)


def test_a_student_driven_traversal_records_windows_before_each_label(tmp_path):
    from snakeop.experiments.bend_teacher import bend_training_set, run_bend_teacher
    from snakeop.operator.policies import asset_checkpoint

    ckpt = asset_checkpoint("gano_w48_steer_dart")
    cfg = BendTeacherConfig(gains=(1.0,), grid_amp=(0.0,), grid_phase=(0.0,), grid_impedance=(0.0, 0.5), horizon_s=1.0,
                            skip_s=0.0)
    scene = SceneParams(fixture="elbow", clearance=1.6, friction=0.4, length_m=1.5, seed=4)
    summary = run_bend_teacher(tmp_path, [scene], config=cfg, every_s=1.0, warmup_s=1.5, time_limit_s=3.6, workers=1,
                               driver=ckpt, record=ckpt)
    assert summary["driver"] == "gano_w48_steer_dart"
    meta = __import__("json").loads((tmp_path / "scene_00000.json").read_text())
    assert [round(x["t_s"], 2) for x in meta["labels"]] == [1.5, 2.5, 3.5]  # the 96-tick window is full after 1.2 s
    ds, info = bend_training_set([tmp_path])
    assert info["n_labels"] == 3 and info["n_scenes"] == 1
    assert info["n_accepted"] == sum(lab["accepted"] for lab in meta["labels"])
    assert ds.X.shape[1:] == (12, 32, 96) and ds.U.shape == (3, 4, 32)
    for lab, u in zip(meta["labels"], ds.U):
        want = (lab["delta_impedance"] if lab["accepted"] else 0.0)
        assert u[2, 0] == pytest.approx(want)
    with pytest.raises(SpecError, match="no recorded"):
        bend_training_set([tmp_path / "nothing"])


def _fake_round(d, n_scenes, n, rng, fixture="elbow"):
    import json as _json

    d.mkdir(parents=True)
    for i in range(n_scenes):
        summary = {"scene": {"clearance": 1.4 + 0.1 * i, "friction": 0.4}, "fixture": fixture}
        np.savez(d / f"scene_{i:05d}.npz", X=rng.normal(size=(n, 12, 32, 96)).astype(np.float32),
                 B=rng.normal(0, 0.05, (n, 32)).astype(np.float32), t=np.arange(n, dtype=float),
                 summary=np.array(_json.dumps(summary)))


def _fake_bend(d, n_scenes, n, rng):
    import json as _json

    d.mkdir(parents=True)
    for i in range(n_scenes):
        labels = [{"accepted": bool(k % 2)} for k in range(n)]
        (d / f"scene_{i:05d}.json").write_text(_json.dumps({"labels": labels, "fixture": "arc",
                                                          "scene": {"clearance": 1.6, "friction": 0.3}}))
        np.savez(d / f"scene_{i:05d}.npz", X=rng.normal(size=(n, 12, 32, 96)).astype(np.float32),
                 U=rng.normal(0, 0.05, (n, 4, 32)).astype(np.float32))


@pytest.mark.parametrize("init, base", [("gano_w48_steer_dart", "gano_w48_boundary"),
                                        ("recurrent_steer_dart", "recurrent_boundary")])
def test_refining_on_bend_labels_weights_them_to_their_share(tmp_path, init, base):
    import json as _json

    from snakeop.experiments.bend_teacher import train_on_bend_labels
    from snakeop.operator.checkpoint import load_checkpoint
    from snakeop.operator.policies import asset_checkpoint

    rng = np.random.default_rng(0)
    _fake_round(tmp_path / "round0", 4, 6, rng)
    _fake_bend(tmp_path / "bend", 2, 3, rng)
    info = train_on_bend_labels(tmp_path / "out", steer_rounds=[tmp_path / "round0"], bend_dirs=[tmp_path / "bend"],
                                init_from=asset_checkpoint(init), base_operator=asset_checkpoint(base), epochs=1,
                                bend_share=0.25)
    assert (info["n_bend_labels"], info["n_bend_accepted"], info["n_windows"]) == (6, 2, 30)
    assert info["bend_weight"] * 6 == pytest.approx(0.25 / 0.75 * 24)  # bend : rounds = 1 : 3 in total weight
    assert info["round_corrections"] == "unlabelled"
    kind = "operator" if init.startswith("gano") else "recurrent"
    ck = load_checkpoint(tmp_path / "out" / kind)
    assert ck.kind == kind and ck.config.steers and ck.meta["extra"]["data"]["n_bend_labels"] == 6
    assert (tmp_path / "out" / kind / "calibration.json").exists()
    assert _json.loads((tmp_path / "out" / f"bend_train_{kind}.json").read_text())["epochs"] == 1
    with pytest.raises(SpecError):
        train_on_bend_labels(tmp_path / "o2", steer_rounds=[tmp_path / "round0"], bend_dirs=[tmp_path / "bend"],
                             init_from=asset_checkpoint(init), base_operator=asset_checkpoint(base), bend_share=1.0)
    with pytest.raises(SpecError, match="round_corrections"):
        train_on_bend_labels(tmp_path / "o4", steer_rounds=[tmp_path / "round0"], bend_dirs=[tmp_path / "bend"],
                             init_from=asset_checkpoint(init), base_operator=asset_checkpoint(base),
                             round_corrections="guess")
    with pytest.raises(SpecError, match="no curvature channel"):
        train_on_bend_labels(tmp_path / "o3", steer_rounds=[tmp_path / "round0"], bend_dirs=[tmp_path / "bend"],
                             init_from=asset_checkpoint(base), base_operator=asset_checkpoint(base))


@pytest.mark.parametrize("mode, want", [("unlabelled", [0, 0]), ("zero", [1, 1]), ("straight_zero", [0, 1])])
def test_the_rounds_corrections_are_masked_as_asked(tmp_path, monkeypatch, mode, want):
    """Round windows with a bend (|b| > 1 mrad) and without: which carry ΔA/Δφ/Δk labels."""
    import snakeop.experiments.bend_teacher as bt
    from snakeop.operator.policies import asset_checkpoint

    rng = np.random.default_rng(1)
    _fake_round(tmp_path / "round0", 2, 4, rng)
    for f in sorted((tmp_path / "round0").glob("*.npz")):  # scene 0 bends everywhere, scene 1 nowhere
        z = dict(np.load(f))
        z["B"] = np.full_like(z["B"], 0.05 if f.stem.endswith("0") else 0.0)
        np.savez(f, **z)
    _fake_bend(tmp_path / "bend", 1, 2, rng)
    seen = {}

    def fake_train(ds, cfg, *, out_dir, **kw):
        seen["ds"] = ds
        (Path(out_dir) / "operator").mkdir(parents=True)

    monkeypatch.setattr(bt, "train_operator", fake_train)
    bt.train_on_bend_labels(tmp_path / "out", steer_rounds=[tmp_path / "round0"], bend_dirs=[tmp_path / "bend"],
                            init_from=asset_checkpoint("gano_w48_steer_dart"),
                            base_operator=asset_checkpoint("gano_w48_boundary"), round_corrections=mode)
    m = seen["ds"].mask()
    assert m.shape == (10, 4) and np.all(m[:, 3] == 1)  # b(s) is always labelled
    assert np.all(m[:4, :3] == want[0]) and np.all(m[4:8, :3] == want[1])  # bend windows, then straight ones
    assert np.all(m[8:] == 1)  # the bend teacher labels every channel


@pytest.mark.parametrize("name", ["gano_w48_steer_bend", "recurrent_steer_bend"])
def test_the_shipped_bend_refinements_record_their_bend_labels(name):
    import json as _json

    from snakeop.operator.policies import asset_checkpoint

    data = _json.loads((asset_checkpoint(name) / "config.json").read_text())["extra"]["data"]
    # docs/analysis/bend_dagger.json: 292 labels on 24 scenes, 284 accepted
    assert (data["n_bend_labels"], data["n_bend_accepted"], data["round_corrections"]) == (292, 284, "straight_zero")
    assert data["rounds"] == ["round0", "round1", "round2", "bd"] and data["bend_share"] == 0.25
    summary = _json.loads((Path(__file__).resolve().parents[1] / "docs" / "analysis" / "bend_dagger.json").read_text())
    assert (summary["n_labels"], summary["n_accepted"]) == (data["n_bend_labels"], data["n_bend_accepted"])
