"""The teacher that optimises the curvature channel with ΔA and Δφ (privileged), and the
evaluator's travelling offsets it scores them through."""

from __future__ import annotations

import math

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


def test_in_a_straight_every_gain_ties_and_the_label_does_not_bend():
    scene, rig, pipe, state = _state(STRAIGHT)
    unit = CentrelineSteering(SteerExpertConfig(gain=1.0))
    unit.attach(rig)
    unit.reset(SceneInfo(spec=scene.snake, privileged=scene))
    cfg = BendTeacherConfig(gains=(0.0, 1.0, 2.0), grid_amp=(0.0,), grid_phase=(0.0, 0.5), horizon_s=1.5, skip_s=0.5)
    lab = BendTeacher(scene, config=cfg, bounds=pipe.bounds).solve(state, unit.joint_offsets())
    assert not lab.bends and np.all(lab.offsets_rad == 0.0)
    assert lab.gain == 1.0  # a tie over gains goes to the rule's
    assert lab.n_near_optimal >= 3  # the three gains of the chosen pair are one candidate
    assert lab.check["rule_m"] == lab.check["no_bend_m"]  # no bend to steer: the same rollout


def test_the_choice_is_min_correction_then_the_rules_gain_among_near_optimal(monkeypatch):
    scene, rig, pipe, state = _state(STRAIGHT, t_s=0.5)
    cfg = BendTeacherConfig(gains=(0.0, 1.0, 2.0), grid_amp=(-0.5, 0.0), grid_phase=(0.0,), near_opt_tol_m_s=0.001,
                            horizon_s=1.0, skip_s=0.0)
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
                                dict(horizon_s=0.1)])
def test_bad_configs_are_refused(kw):
    with pytest.raises(SpecError):
        BendTeacherConfig(**kw)


def test_a_short_traversal_is_labelled_on_schedule_and_summarised():
    cfg = BendTeacherConfig(gains=(0.0, 1.0), grid_amp=(0.0,), grid_phase=(0.0,), horizon_s=1.0, skip_s=0.0)
    res = label_traversal(STRAIGHT, config=cfg, every_s=1.5, warmup_s=1.0, time_limit_s=4.2)
    assert [round(x["t_s"], 2) for x in res["labels"]] == [1.0, 2.5, 4.0]
    assert not any(x["bends"] for x in res["labels"])
    s = summarise([res])["groups"]
    assert s["straight_like"]["n_labels"] == 3 and s["straight_like"]["straight_zero_bend_share"] == 1.0
