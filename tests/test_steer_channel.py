"""The curvature channel as a learned output: a fourth operator/GRU channel b(s), its
training with channel masks, its runtime path to the travelling head offset, and the
privileged centreline expert that labels it."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from _steer import steer_checkpoint as _steer_checkpoint

from snakeop.control.steering import STEERING_SLIP_FACTOR
from snakeop.core.bounds import CorrectionBounds
from snakeop.core.contract import Observation, SceneInfo
from snakeop.core.spec import SnakeSpec
from snakeop.dynamics.passage import Arc, PassageParams, Straight
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.experiments.steer_dagger import (CentrelineSteering, SteerExpertConfig, collect_episode,
                                              distilled_training_set, steer_card, steering_scenes)
from snakeop.operator.checkpoint import load_checkpoint, save_checkpoint
from snakeop.operator.model import GaitOperator, OperatorConfig, output_channels
from snakeop.operator.policies import FieldPolicy, _gano_factory
from snakeop.operator.recurrent import RecurrentConfig, RecurrentPolicy
from snakeop.operator.runtime import FastOperator, OperatorRuntime
from snakeop.operator.train import (OperatorDataset, TrainConfig, _initial_state, composite_loss,
                                    merge_training_sets, reference_predictors, train_operator)

SPEC = SnakeSpec()
SMALL = dict(width=8, window=20, n_s=16, n_modes=6, temporal_dilations=(1, 2, 4), projection_width=8)


def _generic(cfg, seed=0):
    torch.manual_seed(seed)
    m = GaitOperator(cfg)
    with torch.no_grad():
        m.proj1.weight.normal_(0, 0.3)
        m.proj1.bias.normal_(0, 0.1)
        m.proj2.weight.normal_(0, 0.5)
        m.proj2.bias.normal_(0, 0.1)
    return m.eval()


def _windows(rng, cfg, n):
    x = rng.normal(size=(n, cfg.n_channels, cfg.n_s, cfg.window)).astype(np.float32)
    x[:, cfg.n_channels // 2:] = rng.integers(0, 2, size=x[:, cfg.n_channels // 2:].shape)
    return x


def test_steering_config_has_a_fourth_bounded_channel():
    cfg = OperatorConfig(**SMALL, steer=True, max_head_offset_rad=0.3)
    assert cfg.n_outputs == 4 and output_channels(cfg)[-1] == "head_offset_rad"
    assert cfg.bounds[3] == 0.3 and cfg.correction_bounds().head_offset_rad == 0.3
    assert OperatorConfig(**SMALL).n_outputs == 3 and OperatorConfig(**SMALL).correction_bounds() == CorrectionBounds()
    m = GaitOperator(cfg)
    x = torch.from_numpy(_windows(np.random.default_rng(0), cfg, 2))
    assert tuple(m(x).shape) == (2, 4, cfg.n_s)
    assert torch.count_nonzero(m(x)) == 0  # untrained: exactly the nominal, no bend
    g = _generic(cfg)
    assert float(g(x)[:, 3].abs().max().detach()) < 0.3  # bound · tanh
    with pytest.raises(ValueError, match="steer"):
        OperatorConfig(**SMALL, steer=1)
    rc = RecurrentConfig(n_s=16, window=20, hidden=8, steer=True)
    assert tuple(RecurrentPolicy(rc)(x).shape) == (2, 4, rc.n_joints)


def test_fast_runtime_matches_torch_with_the_fourth_channel():
    cfg = OperatorConfig(**SMALL, steer=True)
    m = _generic(cfg, seed=3)
    fast = FastOperator(m)
    rng = np.random.default_rng(1)
    seq = _windows(rng, cfg, 1)[0]
    seq = np.concatenate([seq, seq[:, :, :5]], axis=2)
    state = m.init_state(1)
    with torch.inference_mode():
        for t in range(seq.shape[2]):
            u_fast = fast.step(seq[:, :, t])
            u_t, state = m.step(torch.from_numpy(seq[None, :, :, t]), state)
            assert u_fast.shape == (4, cfg.n_s)
            np.testing.assert_allclose(u_fast, u_t[0].numpy(), atol=2e-5)


def test_masked_loss_equals_the_loss_over_the_labelled_channels():
    rng = np.random.default_rng(2)
    b4 = torch.tensor([0.45, 1.2, 1.0, 0.4])
    u = torch.from_numpy(rng.normal(size=(5, 4, 16)).astype(np.float32)) * 0.2
    t = torch.from_numpy(rng.normal(size=(5, 4, 16)).astype(np.float32)) * 0.2
    tc = TrainConfig(lambda_r=0.0)
    m = torch.tensor([[1, 1, 1, 0]] * 5, dtype=torch.float32)
    masked, terms = composite_loss(u, t, b4, ds=1 / 15, tc=tc, mask=m)
    ref, _ = composite_loss(u[:, :3], t[:, :3], b4[:3], ds=1 / 15, tc=tc)
    assert float(masked) == pytest.approx(float(ref), rel=1e-6)
    only_b = torch.tensor([[0, 0, 0, 1]] * 5, dtype=torch.float32)
    lb, _ = composite_loss(u, t, b4, ds=1 / 15, tc=tc, mask=only_b)
    assert float(lb) == pytest.approx(float((((u[:, 3] - t[:, 3]) / 0.4) ** 2).mean()), rel=1e-6)
    full, _ = composite_loss(u, t, b4, ds=1 / 15, tc=tc, mask=torch.ones(5, 4))
    plain, _ = composite_loss(u, t, b4, ds=1 / 15, tc=tc)
    assert float(full) == pytest.approx(float(plain), rel=1e-6)
    # the trivial predictors skip unlabelled channels too: the zero predictor's fit is the
    # mean square of the labelled channels only
    U = rng.normal(size=(6, 4, 16)) * 0.1
    mv = np.array([[1, 1, 1, 0]] * 3 + [[0, 0, 0, 1]] * 3, float)
    ref_pred = reference_predictors(U, U, b4.numpy(), ctx_train={}, ctx_val={}, mask_train=mv, mask_val=mv)
    z = (U / b4.numpy()[None, :, None]) ** 2
    want = np.mean([z[i, :3].mean() for i in range(3)] + [z[i, 3].mean() for i in range(3, 6)])
    assert ref_pred["zero"]["fit"] == pytest.approx(want, rel=1e-9)
    assert ref_pred["zero"]["rmse_b"] == pytest.approx(math.sqrt((U[3:, 3] ** 2).mean()), rel=1e-9)


def test_three_and_four_channel_sets_merge_with_the_missing_channel_unlabelled():
    rng = np.random.default_rng(4)
    x = rng.normal(size=(3, 12, 16, 20)).astype(np.float32)
    a = OperatorDataset(x, rng.normal(size=(3, 3, 16)), {"scene_id": np.array([1, 1, 2])})
    b = OperatorDataset(x, rng.normal(size=(3, 4, 16)), {"scene_id": np.array([3, 3, 4])})
    m = merge_training_sets(a, b)
    assert m.U.shape == (6, 4, 16)
    np.testing.assert_array_equal(m.mask(), [[1, 1, 1, 0]] * 3 + [[1, 1, 1, 1]] * 3)
    np.testing.assert_array_equal(m.U[:3, 3], 0.0)
    with pytest.raises(ValueError, match="channel_mask"):
        OperatorDataset(x, rng.normal(size=(3, 4, 16)), channel_mask=np.full((3, 4), 0.5))


def test_a_steering_model_starts_from_a_plain_checkpoint_with_its_corrections(tmp_path):
    plain = _generic(OperatorConfig(**SMALL), seed=5)
    save_checkpoint(plain, tmp_path / "plain", spec=SPEC)
    steer = GaitOperator(OperatorConfig(**SMALL, steer=True))
    steer.load_state_dict(_initial_state(steer, tmp_path / "plain", spec=SPEC))
    x = torch.from_numpy(_windows(np.random.default_rng(6), steer.config, 3))
    with torch.no_grad():
        np.testing.assert_array_equal(steer(x)[:, :3].numpy(), plain(x).numpy())
    other = GaitOperator(OperatorConfig(**(SMALL | {"width": 12}), steer=True))
    with pytest.raises(ValueError, match="architecture"):
        _initial_state(other, tmp_path / "plain", spec=SPEC)


def test_training_learns_the_curvature_channel_from_masked_labels(tmp_path):
    """A 3-channel set (corrections) and a 4-channel set (b labels only) train one model: the
    b channel follows the sign of an input feature it was labelled with."""
    cfg = OperatorConfig(**SMALL, steer=True)
    rng = np.random.default_rng(7)
    n = 96
    x = _windows(rng, cfg, n) * 0.1
    side = rng.choice([-1.0, 1.0], size=n)
    x[:, 5] = side[:, None, None]  # the pressure-imbalance channel says the side
    u = np.zeros((n, 4, cfg.n_s), np.float32)
    u[:, 3] = -0.2 * side[:, None]
    mask = np.tile([0, 0, 0, 1], (n, 1)).astype(np.float32)
    ds = OperatorDataset(x, u, {"scene_id": np.arange(n) % 8}, channel_mask=mask)
    res = train_operator(ds, cfg, seed=0, out_dir=tmp_path, train=TrainConfig(epochs=40, lr=3e-3, patience=40),
                         spec=SPEC)
    with torch.no_grad():
        pred = res.model(torch.from_numpy(x)).numpy()
    corr = np.corrcoef(pred[:, 3].mean(axis=1), u[:, 3].mean(axis=1))[0, 1]
    assert corr > 0.9
    assert load_checkpoint(res.checkpoint_dir).config.steers


def test_the_policy_hands_b_at_joint_0_to_the_pipeline_as_the_head_offset(tmp_path):
    ck = _steer_checkpoint(tmp_path, 0.5)
    pol = FieldPolicy(ck, kind="operator", spec=SPEC)
    pol.reset(SceneInfo(spec=SPEC))
    nj, nl = SPEC.n_joints, SPEC.n_links
    obs = Observation(0.0, np.zeros(nj), np.zeros(nj), np.zeros(nj), np.zeros((nl, 3)),
                      np.zeros(len(SPEC.strip_names)), np.ones(nl, bool))
    c = pol(obs)
    assert c.head_offset_rad == pytest.approx(0.5 * CorrectionBounds().head_offset_rad, rel=1e-6)
    np.testing.assert_array_equal(c.amp, 0.0)
    pipe = _gano_factory("gano_steer_test", "unused")(SPEC, checkpoint=ck)
    assert pipe.slip_factor == STEERING_SLIP_FACTOR  # the bend travels as the expert's did
    assert pipe.bounds.head_offset_rad == CorrectionBounds().head_offset_rad


@pytest.mark.parametrize("factory,row,ckpt", [("gano", "gano_ocp_turns", "gano_w48_ocp_turns"),
                                              ("recurrent", "recurrent_ocp_turns", "recurrent_ocp_turns")])
def test_a_steering_checkpoint_given_to_the_generic_factory_runs_as_its_registry_row(factory, row, ckpt):
    """NAME=FACTORY:CHECKPOINT (scripts/checkpoint_cells.py, closed_loop_profile.py) measures a
    checkpoint before it is shipped: ``gano`` / ``recurrent`` given a steering checkpoint must
    build the pipeline its registry row builds, the bend travelling at the steering slip factor
    (the generic ``recurrent`` factory once left it at the open-ground default)."""
    from snakeop.control.registry import make_controller
    from snakeop.operator.policies import asset_checkpoint

    generic, shipped = make_controller(factory, checkpoint=asset_checkpoint(ckpt)), make_controller(row)
    assert generic.slip_factor == shipped.slip_factor == STEERING_SLIP_FACTOR
    assert generic.bounds == shipped.bounds


def test_the_pipeline_takes_b_0s_bound_from_a_steering_model_and_refuses_another(tmp_path):
    from snakeop.control.pipeline import GaitPipeline
    from snakeop.operator.policies import asset_checkpoint

    ck = _steer_checkpoint(tmp_path, 0.5, max_b=0.3)
    pol = FieldPolicy(ck, kind="operator", spec=SPEC)
    assert GaitPipeline(pol).bounds.head_offset_rad == 0.3
    with pytest.raises(ValueError, match="disagree"):
        GaitPipeline(pol, bounds=CorrectionBounds())  # ΔA/Δφ/Δk agree, b_0's bound (0.4) does not
    plain = FieldPolicy(asset_checkpoint("gano_w48_boundary"), kind="operator", spec=SPEC)
    assert GaitPipeline(plain, bounds=CorrectionBounds(head_offset_rad=0.3)).bounds.head_offset_rad == 0.3
    # the bend of a policy that steers travels at the steering slip factor unless told otherwise
    from snakeop.serpenoid.steering import OPEN_GROUND_SLIP_FACTOR

    assert GaitPipeline(pol).slip_factor == STEERING_SLIP_FACTOR != OPEN_GROUND_SLIP_FACTOR
    assert GaitPipeline(plain).slip_factor == OPEN_GROUND_SLIP_FACTOR
    assert GaitPipeline(pol, slip_factor=0.3).slip_factor == 0.3
    pol.reset(SceneInfo(spec=SPEC))
    nj, nl = SPEC.n_joints, SPEC.n_links
    obs = Observation(0.0, np.zeros(nj), np.zeros(nj), np.zeros(nj), np.zeros((nl, 3)),
                      np.zeros(len(SPEC.strip_names)), np.ones(nl, bool))
    assert pol(obs).head_offset_rad == pytest.approx(0.15, rel=1e-6)  # half the model's own 0.3


def test_expert_offset_is_minus_gain_l_over_radius_inside_an_arc():
    """Joint positions placed on the arc of a passage: b_i = -g l / R (left turn, c = +1/R)."""
    R, g = 0.6, 1.3
    params = PassageParams(pieces=(Straight(0.3), Arc(math.pi / 2, R), Straight(0.3)), clearance=1.6)
    scene = build_scene(params)
    rig = Rig(scene)
    exp = CentrelineSteering(SteerExpertConfig(gain=g))
    exp.attach(rig)
    exp.reset(SceneInfo(spec=SPEC, privileged=scene))
    c = scene.centreline
    # the arc's extent on the centreline (which starts behind the body's initial pose): from
    # the passage's own pieces, the arc starts 0.3 m before the run-in's end ... located by
    # its tangent heading, which turns from 0 to pi/2 along it
    s_grid = np.linspace(c.s[0], c.s[-1], 4001)
    heading = np.array([c.point_at(s)[1] for s in s_grid])
    s0, s1 = s_grid[np.argmax(heading > 1e-6)], s_grid[np.argmax(heading > math.pi / 2 - 1e-6)]
    assert s1 - s0 == pytest.approx(math.pi / 2 * R, abs=2e-3)
    # an arc of a polyline turns by its chord angle per chord length: curvature 1/R to O(chord²)
    s_arc = s0 + np.linspace(0.05, 0.95, SPEC.n_links) * (s1 - s0)
    pts = np.array([c.point_at(s)[0] for s in s_arc[::-1]])  # the head link first
    rig.link_poses = lambda: np.column_stack([pts, np.zeros(len(pts))])
    np.testing.assert_allclose(exp.joint_offsets(), -g * SPEC.link_length_m / R, rtol=2e-3)
    assert exp.head_offset() == exp.joint_offsets()[0]  # the per-tick path projects joint 0 alone
    params_r = PassageParams(pieces=(Straight(0.3), Arc(-math.pi / 2, R), Straight(0.3)), clearance=1.6)
    scene_r = build_scene(params_r)
    exp.reset(SceneInfo(spec=SPEC, privileged=scene_r))
    assert np.allclose(scene_r.centreline.s, c.s)  # the mirror passage: the same arclengths
    pts_r = np.array([scene_r.centreline.point_at(s)[0] for s in s_arc[::-1]])
    rig.link_poses = lambda: np.column_stack([pts_r, np.zeros(len(pts_r))])
    np.testing.assert_allclose(exp.joint_offsets(), +g * SPEC.link_length_m / R, rtol=2e-3)


def test_scenes_are_seeded_and_keep_the_held_out_bends_out():
    a, b = steering_scenes(60, 3), steering_scenes(60, 3)
    assert [p.to_dict() for p in a] == [p.to_dict() for p in b]
    assert [p.to_dict() for p in a] != [p.to_dict() for p in steering_scenes(60, 4)]
    arcs = [p for p in a if isinstance(p, PassageParams)]
    elbows = [p for p in a if isinstance(p, SceneParams) and p.fixture == "elbow"]
    assert arcs and elbows and len(arcs) + len(elbows) < len(a)  # straights too
    for p in arcs:
        deg = abs(math.degrees(p.pieces[1].angle_rad))
        assert 45 <= deg <= 120 and abs(deg - 60) >= 5
    assert all(1.35 <= p.clearance <= 1.9 for p in a)


def test_a_straight_episode_is_labelled_no_bend_and_distils_the_base(tmp_path):
    from snakeop.operator.policies import asset_checkpoint

    base = asset_checkpoint("gano_w48_boundary")
    p = SceneParams(fixture="straight", clearance=1.6, friction=0.4, length_m=1.0, seed=1)
    task = {"out": str(tmp_path / "scene_00000.npz"), "scene": p, "driver_kind": "expert",
            "driver_checkpoint": str(base), "field_checkpoint": str(base), "expert": SteerExpertConfig().to_dict(),
            "every": 16, "time_limit_s": 3.0}
    s = collect_episode(task)
    # windows from the first full window (96 ticks) on, every 16th tick, over 240 ticks
    assert s["n_windows"] == len(range(96, 240, 16))
    with np.load(tmp_path / "scene_00000.npz") as z:
        X = z["X"]
        assert X.shape == (s["n_windows"], 12, 32, 96)
        np.testing.assert_array_equal(z["B"], 0.0)
    ds, info = distilled_training_set([tmp_path], base)
    assert ds.U.shape == (len(X), 4, 32) and info["n_labels"] == len(X)
    model = load_checkpoint(base).model.eval()
    with torch.no_grad():
        np.testing.assert_allclose(ds.U[:, :3], model(torch.from_numpy(X)).numpy(), atol=1e-6)
    np.testing.assert_array_equal(ds.U[:, 3], 0.0)
    # the data card of a run directory counts labels as windows, per fixture x κ x μ band
    run = tmp_path / "run"
    (run / "round0").mkdir(parents=True)
    (tmp_path / "scene_00000.npz").rename(run / "round0" / "scene_00000.npz")
    (run / "steer_dagger.json").write_text(json.dumps({"config": {"base_operator": "gano_w48_boundary"},
                                                       "code_version": "x", "rounds": [{"round": 0, "driver": "expert"}]}))
    card, md = steer_card(run)
    r0 = card["rounds"][0]
    assert r0["n_labels"] == r0["n_windows"] == len(X) and r0["bending_share"] == 0.0
    assert r0["left_share"] == r0["right_share"] == 0.0
    assert r0["cells"] == {"straight · κ 1.50-1.70 · μ 0.40-0.55": len(X)}
    assert r0["outcomes"] == {"straight": {s["outcome"]: 1}}
    assert f"| 0 | expert | – | 1 | {len(X)} | 0 % |" in md  # no mix recorded: none shown


@pytest.mark.parametrize("extra,needle", [
    (["--scenes", "10"], "--scenes needs 2"),
    (["--scenes", "a,b"], "comma-separated integers"),
    (["--base-operator", "no_such_checkpoint"], "--base-operator"),
    (["--every", "0"], "--every"),
    (["--mix", "bogus=1"], "unknown share 'bogus'"),
    (["--mix", "blocks=1.5"], "blocks=1.5 is outside its valid range"),
    (["--mix", "elbow=0.9,arc=0.3"], "must not exceed 1"),
    (["--mix", "elbow=x"], "kind=share"),
    (["--clearance-range", "1.5"], "'low,high'"),
    (["--clearance-range", "1.6,1.4"], "clearance must be"),
    (["--driver-noise", "-1"], "std_rad"),
    (["--noise-rounds", "-1"], "--noise-rounds"),
])
def test_the_cli_refuses_bad_arguments_in_one_line_before_any_work(tmp_path, capsys, extra, needle):
    from snakeop.cli import main

    out = tmp_path / "steer"
    assert main(["steer", "--out", str(out), "--rounds", "2", *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("snakeop steer: error:") and needle in err and "\n" not in err
    assert not any(out.glob("round*"))  # nothing simulated


def test_the_cli_refuses_an_output_path_that_is_a_file(tmp_path, capsys):
    from snakeop.cli import main

    f = tmp_path / "file"
    f.write_text("keep")
    assert main(["steer", "--out", str(f)]) == 2
    assert "--out" in capsys.readouterr().err and f.read_text() == "keep"


def test_the_rule_ablation_is_the_learned_corrections_with_the_rules_bend():
    from snakeop.control.steering import SteeringPolicy
    from snakeop.operator.policies import WithSteeringRule, asset_checkpoint

    ck = asset_checkpoint("gano_w48_boundary")
    both = WithSteeringRule(FieldPolicy(ck, kind="operator", spec=SPEC), SteeringPolicy(), "x")
    learned, rule = FieldPolicy(ck, kind="operator", spec=SPEC), SteeringPolicy()
    info = SceneInfo(spec=SPEC)
    for p in (both, learned, rule):
        p.reset(info)
    rng = np.random.default_rng(9)
    nj, nl = SPEC.n_joints, SPEC.n_links
    for k in range(30):
        obs = Observation(k * SPEC.control_period_s, rng.normal(0, 0.2, nj), rng.normal(0, 1, nj), rng.normal(0, 0.3, nj),
                          rng.normal(0, 1, (nl, 3)) + [0, 0, 9.81], np.abs(rng.normal(3, 3, len(SPEC.strip_names))),
                          np.ones(nl, bool))
        c, cl, cr = both(obs), learned(obs), rule(obs)
        np.testing.assert_array_equal(c.amp, cl.amp)
        np.testing.assert_array_equal(c.phase, cl.phase)
        assert c.head_offset_rad == cr.head_offset_rad and cl.head_offset_rad is None


def test_two_tiny_rounds_train_students_that_read_fields_as_they_were_recorded(tmp_path):
    """The whole loop, resumable: round 1 is driven by round 0's student, every student carries
    the base checkpoint's calibration (its windows were recorded with it), and a rerun redoes nothing."""
    import shutil

    from snakeop.core.errors import SpecError
    from snakeop.experiments.steer_dagger import run_steer_dagger
    from snakeop.operator.policies import asset_checkpoint

    base = asset_checkpoint("gano_w48_boundary")
    kw = dict(base_operator=base, rounds=2, scenes_per_round=(2, 2), every=40, time_limit_s=2.5, epochs=1,
              refine_epochs=1, workers=1, seed=5)
    rep = run_steer_dagger(tmp_path, **kw)
    assert [r["driver"] for r in rep["rounds"]] == ["expert", "operator"]
    assert rep["rounds"][1]["n_windows"] == 4 * len([n for n in range(200) if n >= 96 and n % 40 == 0])
    for r in (0, 1):
        ck = tmp_path / f"train{r}" / "operator"
        assert (ck / "calibration.json").read_bytes() == (base / "calibration.json").read_bytes()
        assert load_checkpoint(ck).config.steers
    stamp = (tmp_path / "train1" / "operator" / "weights.safetensors").stat().st_mtime_ns
    assert run_steer_dagger(tmp_path, **kw)["rounds"] == rep["rounds"]
    assert (tmp_path / "train1" / "operator" / "weights.safetensors").stat().st_mtime_ns == stamp
    assert "| 1 | operator | 1.35-1.9; 0.45 / 0.35 / 0; 2.5 s | 2 |" in (tmp_path / "DATA_CARD.md").read_text()
    # a resumed run may draw the rounds it has not started from another mix; the earlier keep theirs
    from snakeop.experiments.steer_dagger import SceneMix, scene_kind, steering_scenes

    s_mix = SceneMix(clearance=(1.5, 1.8), elbow=0.0, arc=0.0, s_bend=1.0)
    more = run_steer_dagger(tmp_path, **(kw | dict(rounds=3, scenes_per_round=(2, 2, 2))), mix=s_mix)["rounds"]
    assert more[:2] == rep["rounds"] and SceneMix.from_dict(more[2]["mix"]) == s_mix
    assert [SceneMix.from_dict(r["mix"]) for r in more[:2]] == [SceneMix()] * 2
    drawn = [json.loads(str(np.load(f)["summary"]))["scene"] for f in sorted((tmp_path / "round2").glob("scene_*"))]
    assert drawn == [p.to_dict() for p in steering_scenes(2, 5 + 2, s_mix)]
    assert all(scene_kind(p) == "s_bend" for p in steering_scenes(2, 5 + 2, s_mix))
    assert "| 2 | operator | 1.5-1.8; 0 / 0 / 1; 2.5 s | 2 |" in (tmp_path / "DATA_CARD.md").read_text()
    # a round started with one mix is not finished with another
    (tmp_path / "round2" / "scene_00001.npz").unlink()
    shutil.rmtree(tmp_path / "train2")
    report = (tmp_path / "steer_dagger.json").read_bytes()
    with pytest.raises(SpecError, match="round 2 was started with mix"):
        run_steer_dagger(tmp_path, **(kw | dict(rounds=3, scenes_per_round=(2, 2, 2))))
    assert (tmp_path / "steer_dagger.json").read_bytes() == report  # refused before any work
    with pytest.raises(SpecError, match="round 2 was started with time_limit_s 2.5"):
        run_steer_dagger(tmp_path, **(kw | dict(rounds=3, scenes_per_round=(2, 2, 2), time_limit_s=3.0)), mix=s_mix)
    assert more[2]["time_limit_s"] == 2.5 and len(list((tmp_path / "round2").glob("scene_*"))) == 1
    # round 1 retrained (here with mirror images): its self-read gain is measured again, not reused
    from snakeop.experiments.steer_dagger import self_read_gain

    shutil.rmtree(tmp_path / "train1")
    again = run_steer_dagger(tmp_path, **kw, mirror=True)["rounds"][1]
    assert again["n_windows"] == 2 * rep["rounds"][1]["n_windows"]
    assert again["self_read"]["gain"] == pytest.approx(self_read_gain(tmp_path / "train1" / "operator")["gain"])
    assert again["self_read"]["gain"] != rep["rounds"][1]["self_read"]["gain"]
    assert "mirror image" in (tmp_path / "DATA_CARD.md").read_text()


@pytest.mark.parametrize("name,kind,source", [("gano_w48_steer", "operator", "distillation"),
                                              ("recurrent_steer", "recurrent", "distillation"),
                                              ("gano_w48_steer_dart", "operator", "zero (ΔA, Δφ, Δk)"),
                                              ("recurrent_steer_dart", "recurrent", "zero (ΔA, Δφ, Δk)"),
                                              ("gano_w48_steer_bend", "operator", "zero without a bend"),
                                              ("recurrent_steer_bend", "recurrent", "zero without a bend")])
def test_shipped_steering_checkpoints_record_their_data_and_read_fields_as_recorded(name, kind, source):
    from snakeop.operator.policies import asset_checkpoint

    path = asset_checkpoint(name)
    ck = load_checkpoint(path, spec=SPEC)
    assert ck.kind == kind and ck.config.steers and ck.config.window == 96
    data = json.loads((path / "config.json").read_text())["extra"]["data"]
    # one privileged label per window, from DAgger rounds on the steering scenes
    assert data["n_labels"] == data["n_windows"] >= 8000 and data["rounds"][:2] == ["round0", "round1"]
    assert data["label_source"].startswith("privileged centreline expert")
    assert source in data["label_source"]
    base = asset_checkpoint("gano_w48_boundary")
    assert (path / "calibration.json").read_bytes() == (base / "calibration.json").read_bytes()
    pol = FieldPolicy(path, kind=kind, spec=SPEC, backend="fast" if kind == "operator" else "torch")
    assert pol.steers and pol.bounds.head_offset_rad == ck.config.max_head_offset_rad


@pytest.fixture(scope="module")
def straight_observations():
    """Observations of a real traversal (fixed gait, κ 1.6 straight, noisy sensors, 4 s)."""
    from snakeop.control.fixed import fixed_serpenoid
    from snakeop.control.loop import LoopConfig, run_traversal

    rig = Rig(build_scene(SceneParams(clearance=1.6, length_m=1.5), SPEC), seed=4)
    log = run_traversal(rig, fixed_serpenoid(), config=LoopConfig(time_limit_s=4.0), seed=4).log
    return [Observation(log["t"][k], log["obs_q"][k], log["obs_qd"][k], log["obs_current"][k], log["obs_accel"][k],
                        log["obs_pressure"][k], np.ones(SPEC.n_links, bool)) for k in range(len(log["t"]))]


# (checkpoint, base, kind, rounds trained on, labels = windows, scenes): docs/analysis/ocp_steer_card.md
# (rounds 0-1: 250 scenes, 16 047 windows) and ocp_turns_card.md (rounds 0-3: 490 scenes, 33 307 windows; the
# clearance-head student trained on the same rounds once more, its ΔA/Δφ/Δk from gano_w48_ocp_kappa)
TWO_STAGE_STEERING = [("gano_w48_ocp_steer", "gano_w48_ocp", "operator", 2, 16047, 250),
                      ("recurrent_ocp_steer", "recurrent_ocp", "recurrent", 2, 16047, 250),
                      ("gano_w48_ocp_turns", "gano_w48_ocp", "operator", 4, 33307, 490),
                      ("recurrent_ocp_turns", "recurrent_ocp", "recurrent", 4, 33307, 490),
                      ("gano_w48_ocp_turns_kappa", "gano_w48_ocp_kappa", "operator", 4, 33307, 490)]


@pytest.mark.parametrize("name,base,kind,n_rounds,n_labels,n_scenes", TWO_STAGE_STEERING)
def test_the_two_stage_steering_students_keep_their_base_corrections(name, base, kind, n_rounds, n_labels, n_scenes,
                                                                     straight_observations):
    """`gano_ocp_steer` / `recurrent_ocp_steer` (steering DAgger rounds 0-1 from the two-stage students)
    and `gano_ocp_turns` / `recurrent_ocp_turns` (the same run's rounds 0-3), their ΔA/Δφ/Δk labelled by
    the base's own output. On the same real windows (a straight, where the expert's label is b = 0)
    the student's corrections follow its base's: much closer to them than the nominal wave (zero)
    is, and its head offset stays small against the channel's bound."""
    from snakeop.operator.policies import asset_checkpoint

    path = asset_checkpoint(name)
    ck, ck_base = load_checkpoint(path, spec=SPEC), load_checkpoint(asset_checkpoint(base), spec=SPEC)
    assert ck.kind == ck_base.kind == kind and ck.config.steers and not ck_base.config.steers
    assert ck.config.window == ck_base.config.window  # the student starts from its base, window and all
    data = json.loads((path / "config.json").read_text())["extra"]["data"]
    # the collected rounds it learned from, one label per window
    assert data["base_checkpoint"] == base and data["rounds"] == [f"round{r}" for r in range(n_rounds)]
    assert data["n_labels"] == data["n_windows"] == n_labels and data["n_scenes"] == n_scenes
    assert "distillation" in data["label_source"]
    assert (path / "calibration.json").read_bytes() == (asset_checkpoint(base) / "calibration.json").read_bytes()
    backend = "fast" if kind == "operator" else "torch"
    pol = FieldPolicy(path, kind=kind, spec=SPEC, backend=backend)
    ref = FieldPolicy(asset_checkpoint(base), kind=kind, spec=SPEC, backend=backend)
    pol.reset(SceneInfo(SPEC), seed=4), ref.reset(SceneInfo(SPEC), seed=4)
    got, want, b0 = [], [], []
    for k, o in enumerate(straight_observations):
        c, r = pol(o), ref(o)
        if k >= ck.config.window:  # full windows only
            got.append(np.concatenate([c.amp, c.phase, c.impedance]))
            want.append(np.concatenate([r.amp, r.phase, r.impedance]))
            b0.append(c.head_offset_rad)
    got, want = np.array(got), np.array(want)
    assert len(got) > 60
    rms_base = float(np.sqrt(np.mean(want ** 2)))
    assert rms_base > 0.02  # the base corrects: there is something to keep
    assert float(np.sqrt(np.mean((got - want) ** 2))) < 0.5 * rms_base
    assert float(np.max(np.abs(b0))) < 0.5 * pol.bounds.head_offset_rad


def test_mirrored_training_windows_turn_the_other_way_and_keep_their_scene(tmp_path):
    from snakeop.operator.fields import mirror_window
    from snakeop.operator.policies import asset_checkpoint

    rng = np.random.default_rng(3)
    rd = tmp_path / "round0"
    rd.mkdir()
    for i, n in enumerate((3, 2)):  # two scenes, 5 windows, every one bending left (b < 0)
        summary = {"fixture": "elbow", "scene": {"clearance": 1.6, "friction": 0.4}, "outcome": "jam", "t_s": 1.0,
                   "wall_s": 1.0}
        np.savez(rd / f"scene_{i:05d}.npz", X=rng.normal(0, 0.3, (n, 12, 32, 96)).astype(np.float32),
                 B=-(0.1 + 0.05 * rng.uniform(size=(n, 32))).astype(np.float32), summary=json.dumps(summary))
    base = asset_checkpoint("gano_w48_boundary")
    plain, info0 = distilled_training_set([rd], base)
    ds, info = distilled_training_set([rd], base, mirror=True)
    assert (info0["n_windows"], info["n_windows"], info["n_labels"], info["mirror"]) == (5, 10, 5, True)
    np.testing.assert_array_equal(ds.X[:5], plain.X)
    np.testing.assert_array_equal(ds.X[5:], mirror_window(plain.X))
    np.testing.assert_array_equal(ds.U[5:, 3], -plain.U[:, 3])  # b(s) negated: the right turns
    assert (ds.U[5:, 3] > 0).all()
    # ΔA, Δφ, Δk: the base student's own output on the mirrored window
    model = load_checkpoint(base).model.eval()
    with torch.no_grad():
        np.testing.assert_allclose(ds.U[5:, :3], model(torch.from_numpy(mirror_window(plain.X))).numpy(), atol=1e-6)
    # a mirror window stays in its scene's validation group
    np.testing.assert_array_equal(ds.context["scene_id"][5:], plain.context["scene_id"])
    # the data card counts the recorded labels by side: every one turns left
    (tmp_path / "steer_dagger.json").write_text(json.dumps({"config": {"base_operator": "gano_w48_boundary"},
                                                            "code_version": "x", "rounds": [{"round": 0, "driver": "expert"}]}))
    card, md = steer_card(tmp_path)
    r0 = card["rounds"][0]
    assert (r0["left_share"], r0["right_share"], r0["bending_share"], r0["n_reversing_scenes"]) == (1.0, 0.0, 1.0, 0)
    assert "| 0 | expert | – | 2 | 5 | 100 % | 100 % / 0 % | 0 |" in md


def test_the_data_card_names_the_blocks_share_and_counts_block_walled_bends_apart(tmp_path):
    rd = tmp_path / "round0"
    rd.mkdir()
    summary = {"fixture": "arc_blocks", "scene": {"clearance": 1.6, "friction": 0.45}, "outcome": "success",
               "t_s": 2.0, "wall_s": 1.0}
    np.savez(rd / "scene_00000.npz", X=np.zeros((3, 12, 32, 96), np.float32),
             B=np.full((3, 32), 0.1, np.float32), summary=json.dumps(summary))
    mix = {"clearance": [1.4, 1.9], "elbow": 0.15, "arc": 0.35, "s_bend": 0.35, "blocks": 0.5}
    (tmp_path / "steer_dagger.json").write_text(json.dumps({
        "config": {"base_operator": "gano_w48_ocp"}, "code_version": "x",
        "rounds": [{"round": 0, "driver": "operator", "mix": mix, "time_limit_s": 45.0}]}))
    card, md = steer_card(tmp_path)
    assert "| 0 | operator | 1.4-1.9; 0.15 / 0.35 / 0.35, 0.5 of the bends walled with blocks; 45 s | 1 | 3 |" in md
    assert "| arc_blocks · κ 1.50-1.70 · μ 0.40-0.55 | 3 |" in md
