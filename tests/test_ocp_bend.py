"""The curvature channel in the CasADi OCP: the travelling offsets of the smooth model against
the gait, progress along the local tangents, derivatives, the MuJoCo check and polish, errors."""

from __future__ import annotations

import copy
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import casadi as ca
import numpy as np
import pytest
from _replay import replay_progress

from snakeop.control.fixed import fixed_serpenoid
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.experiments.bend_teacher import Traversal
from snakeop.experiments.ocp_bend import STAGES, summarise_stages
from snakeop.mpc_baselines.ocp import OCPConfig, OCPTeacher, sample_plant_state
from snakeop.mpc_baselines.teacher import TeacherConfig

SMALL = dict(horizon_s=0.6, n_knots=6, skip_s=0.2, codegen=False, max_iter=15)
TC = TeacherConfig(horizon_s=0.8, skip_s=0.2)
ELBOW = SceneParams(fixture="elbow", clearance=1.6, friction=0.45, seed=3)


@pytest.fixture(scope="module")
def elbow():
    """The rule drives into the elbow; one capture at 8 s, with the bend travelling down the body."""
    trav = Traversal(ELBOW)
    state, unit = next(trav.captures(every_s=100.0, warmup_s=8.0, time_limit_s=9.0))
    teacher = OCPTeacher(trav.scene, config=TC, ocp=OCPConfig(**SMALL, bend=True), gait_template=trav.pipe.gait,
                         nominal_stiffness_nm_per_rad=trav.pipe.impedance.k0)
    return trav, state, unit, teacher


def test_the_elbow_state_has_a_bend_in_its_body(elbow):
    _, state, unit, _ = elbow
    # the premise of the tests below: the rule's bend and the gait's travelling offsets are not zero
    assert np.abs(unit).max() > 0.1
    assert np.abs(state.gait.travel).max() > 0.1


def test_the_models_travelling_offsets_follow_the_gaits_held_target(elbow):
    """q* of the smooth model against `CorrectedGait.step` with the target g u held, tick by tick.

    Amplitude and phase are set on their targets, so only the travelling offsets move. The
    model's rate limiter is `_ramp` (r(e, s) = e / (1 + (e/s)^4)^(1/4)), which departs from
    min(|e|, s) by at most (1 - 2^(-1/4)) min(|e|, s) < 0.16 |e|, and is exact once the
    ramp is done; its clip to the room beside the wave is a softplus of width 5 mrad."""
    trav, state, unit, teacher = elbow
    m = teacher.model
    g = copy.deepcopy(state.gait)
    nj = m.nj
    g.amp[:] = g.params.amplitude_rad
    g.psi[:] = np.arange(nj) * g.params.phase_lag_rad
    st = copy.deepcopy(state)
    st.gait = g
    gain = 1.6
    coefs = np.zeros((3, teacher.basis.n_coef))
    eps, smooth = teacher.ocp.anneal[-1]
    P, _, _ = teacher.parameters(st, coefs, eps=eps, smooth=smooth, unit_offsets_rad=unit)
    t = ca.SX.sym("t")
    qs, _, _, _ = m.gait_target(t, ca.DM(np.concatenate([coefs.ravel(), [gain]])), ca.DM(P[:m.np]))
    f = ca.Function("q", [t], [qs])
    dt = trav.scene.snake.control_period_s
    ref = copy.deepcopy(g)
    err = []
    for k in range(120):
        q_gait = ref.step(dt, travel_offsets=gain * unit)
        err.append(np.abs(np.asarray(f((k + 1) * dt)).ravel() - q_gait))
    err = np.array(err)
    e0 = np.abs(gain * unit - g.travel)  # the ramp's size per joint (no joint is at its room here)
    assert e0.max() > 0.05  # the target moves the offsets
    assert np.all(err <= 0.16 * e0[None, :] + 4e-3)
    # done ramping (0.5 rad/s for at most 0.16 rad): the model holds the gait's offsets
    assert err[-40:].max() < 4e-3


def test_in_a_straight_the_local_tangent_progress_is_the_com_progress():
    """With the channel on, progress is each link along its own tangent; in a straight every
    tangent is the head's and the mean link displacement is the CoM's: both models agree."""
    scene = build_scene(SceneParams(fixture="straight", clearance=1.4, length_m=1.0))
    scene_state = sample_plant_state(scene, t_s=2.0, seed=0, controller=fixed_serpenoid())
    plain = OCPTeacher(scene, config=TC, ocp=OCPConfig(**SMALL))
    bent = OCPTeacher(scene, config=TC, ocp=OCPConfig(**SMALL, bend=True))
    nj = scene.snake.n_joints
    coefs = np.random.default_rng(2).uniform(-0.5, 0.5, (3, plain.basis.n_coef))
    np.testing.assert_allclose(bent.link_tangents(np.zeros(3 + nj) + np.r_[0.3, 0.0, 0.0, np.zeros(nj)]),
                               np.tile([1.0, 0.0], (scene.snake.n_links, 1)), atol=1e-12)
    a = plain.simulate(scene_state, coefs)
    b = bent.simulate(scene_state, coefs, gain=0.7, unit_offsets_rad=np.zeros(nj))
    np.testing.assert_allclose(b["X"][:2 * plain.model.nq], a["X"][:2 * plain.model.nq], atol=1e-10)
    assert b["com_speed"] == pytest.approx(a["com_speed"], abs=1e-10)
    za, zb = plain._pack(a["X"], a["U"]), bent._pack(b["X"], b["U"])
    eps, smooth = plain.ocp.anneal[-1]
    Pa, _, _ = plain.parameters(scene_state, coefs, eps=eps, smooth=smooth)
    Pb, _, _ = bent.parameters(scene_state, coefs, eps=eps, smooth=smooth, unit_offsets_rad=np.zeros(nj))
    np.testing.assert_allclose(np.asarray(bent._terms_fn(zb, Pb)[0]), np.asarray(plain._terms_fn(za, Pa)[0]),
                               atol=1e-9)


def test_the_gain_is_a_decision_with_exact_derivatives(elbow):
    """Objective gradient (the gain's coordinate and random directions) against central
    differences, and the exact Hessian of the Lagrangian against differences of its gradient."""
    trav, state, unit, _ = elbow
    T = OCPTeacher(trav.scene, config=TC, ocp=OCPConfig(**SMALL, bend=True, hessian="exact"),
                   gait_template=trav.pipe.gait, nominal_stiffness_nm_per_rad=trav.pipe.impedance.k0)
    rng = np.random.default_rng(11)
    coefs = rng.uniform(-0.3, 0.3, (3, T.basis.n_coef))
    sim = T.simulate(state, coefs, gain=1.3, unit_offsets_rad=unit)
    z = T._pack(sim["X"], sim["U"]) + 1e-3 * rng.standard_normal(T.nz)
    eps, smooth = T.ocp.anneal[-1]
    P, _, _ = T.parameters(state, coefs, eps=eps, smooth=smooth, unit_offsets_rad=unit)
    nq, nf = T.model.nq, T.model.n_field
    ig = 2 * nq + nf
    assert T.lbz[ig] == 0.0 and T.ubz[ig] == T.ocp.gain_max
    assert z[ig] == pytest.approx(1.3, abs=5e-3)
    f = T.solver.get_function("nlp_f")
    _, grad = T.solver.get_function("nlp_grad_f")(z, P)
    grad = np.asarray(grad).ravel()
    h = 1e-6
    for d in [np.eye(T.nz)[ig]] + [rng.standard_normal(T.nz) for _ in range(3)]:
        fd = (float(f(z + h * d, P)) - float(f(z - h * d, P))) / (2 * h)
        assert grad @ d == pytest.approx(fd, rel=1e-5, abs=1e-7)
    assert abs(grad[ig]) > 1e-4  # the gain moves the objective in a bend
    lam_f, lam_g = 0.9, rng.standard_normal(T.ng)
    H = np.asarray(ca.DM(T.solver.get_function("nlp_hess_l")(z, P, lam_f, lam_g)))
    H = H + H.T - np.diag(np.diag(H))
    jac_g = T.solver.get_function("nlp_jac_g")

    def grad_lag(zz):
        g = np.asarray(T.solver.get_function("nlp_grad_f")(zz, P)[1]).ravel()
        return lam_f * g + np.asarray(ca.DM(jac_g(zz, P)[1])).T @ lam_g

    for d in [np.eye(T.nz)[ig], rng.standard_normal(T.nz)]:
        fd = (grad_lag(z + h * d) - grad_lag(z - h * d)) / (2 * h)
        np.testing.assert_allclose(H @ d, fd, rtol=1e-4, atol=1e-5 * (1 + np.abs(fd).max()))


def test_a_solve_returns_a_bounded_gain_and_checks_it_against_an_independent_replay(elbow):
    trav, state, unit, teacher = elbow
    res = teacher.solve(state, unit_offsets_rad=unit)
    assert 0.0 <= res.gain <= teacher.ocp.gain_max
    np.testing.assert_allclose(res.offsets_rad, res.gain * unit, rtol=0, atol=0)
    assert res.coefs.shape == (3, teacher.basis.n_coef)
    c = res.check
    H = c.horizon_s
    assert H == pytest.approx(TC.check_factor * TC.horizon_s)
    sc, zero = trav.scene, np.zeros_like(res.coefs)
    label = replay_progress(sc, state, res.coefs, H, travel_offsets=res.offsets_rad)
    rule = replay_progress(sc, state, zero, H, travel_offsets=unit)
    no_bend = replay_progress(sc, state, zero, H, travel_offsets=np.zeros_like(unit))
    assert c.progress_label == pytest.approx(label, abs=3e-3)
    assert c.progress_rule == pytest.approx(rule, abs=3e-3)
    assert c.progress_no_bend == pytest.approx(no_bend, abs=3e-3)
    assert c.progress_nominal == pytest.approx(max(rule, no_bend), abs=3e-3)
    assert rule > no_bend + 0.01  # in the bend the rule's offsets pay (measured 0.05 m over 1.6 s)
    d = res.to_dict()
    assert d["gain"] == res.gain and len(d["offsets_rad"]) == unit.size


def test_the_polish_line_search_picks_the_best_step_and_can_return_to_the_rule(elbow):
    trav, state, unit, teacher = elbow
    res = teacher.solve(state, unit_offsets_rad=unit, check=False)
    bad = copy.copy(res)
    bad.coefs = np.zeros_like(res.coefs)
    bad.coefs[0, 0] = -teacher.config.coef_bound  # ΔA -0.45 rad: the wave all but stops
    bad.gain = 0.0  # and no bend
    p = teacher.polish(state, bad, unit_offsets_rad=unit)
    v = np.asarray(p.extra["polish"]["speeds_m_s"])
    lam = p.extra["polish"]["lambda"]
    assert p.teacher == "ocp+polish"
    # λ = 0 is the rule, on the nominal wave; the bad proposal is slower at every step towards it
    assert v[0] == pytest.approx(v.max(), abs=1e-3) and lam == 0.0
    assert np.all(p.coefs == 0.0) and p.gain == 1.0
    np.testing.assert_array_equal(p.offsets_rad, unit)
    # each end step's speed (after the skip) against the independent replay of λ c, 1 + λ (g - 1)
    for k in (0, len(v) - 1):
        lk = p.extra["polish"]["steps"][k]
        kw = dict(travel_offsets=(1.0 + lk * (bad.gain - 1.0)) * unit)
        rep = (replay_progress(trav.scene, state, lk * bad.coefs, TC.horizon_s, **kw)
               - replay_progress(trav.scene, state, lk * bad.coefs, TC.skip_s, **kw)) / (TC.horizon_s - TC.skip_s)
        assert v[k] == pytest.approx(rep, abs=2e-3)
    assert v[-1] < v[0] - 0.005
    with pytest.raises(ValueError, match="steps"):
        teacher.polish(state, res, unit_offsets_rad=unit, steps=(0.0, 1.5))


def test_the_channel_and_its_bend_must_match(elbow):
    trav, state, unit, teacher = elbow
    with pytest.raises(ValueError, match="needs unit_offsets_rad"):
        teacher.solve(state, check=False)
    with pytest.raises(ValueError, match="finite"):
        teacher.solve(state, unit_offsets_rad=np.full_like(unit, np.nan), check=False)
    with pytest.raises(ValueError, match="finite"):
        teacher.solve(state, unit_offsets_rad=unit[:-1], check=False)
    plain = OCPTeacher(trav.scene, config=TC, ocp=OCPConfig(**SMALL), gait_template=trav.pipe.gait,
                       nominal_stiffness_nm_per_rad=trav.pipe.impedance.k0)
    with pytest.raises(ValueError, match="no curvature channel"):
        plain.solve(state, unit_offsets_rad=unit, check=False)
    for bad in (dict(gain_max=0.0), dict(gain_max=4.0), dict(w_gain=-1.0), dict(bend=1)):
        with pytest.raises(ValueError):
            OCPConfig(**bad)
    # the channel's OCP freezes the travelling rate limit too: a gait with another is refused
    other = copy.deepcopy(state)
    other.gait.max_travel_rate *= 2.0
    with pytest.raises(ValueError, match="rate limits/saturation different"):
        teacher.solve(other, unit_offsets_rad=unit, check=False)


def test_the_stage_summary_counts_acceptance_by_the_same_check():
    def lab(bends, checks, gains):
        row = {"bends": bends}
        for st, (lm, rm, nb), g in zip(STAGES, checks, gains):
            row[st] = {"gain": g, "status": "solved", "solve_time_s": 1.0, "lambda": 0.5,
                       "check": {"label_m": lm, "rule_m": rm, "no_bend_m": nb}}
        return row

    res = [{"labels": [lab(True, [(0.10, 0.09, 0.0), (0.105, 0.09, 0.0), (0.12, 0.09, 0.0)], [2.0, 1.5, 1.5]),
                       lab(True, [(0.05, 0.09, 0.0), (0.09, 0.09, 0.0), (0.2, 0.09, 0.0)], [0.5, 1.0, 2.0]),
                       lab(False, [(0.1, 0.1, 0.1)] * 3, [1.0, 1.0, 1.0])]}]
    s = summarise_stages(res)["stages"]
    assert s["bend"]["ocp"]["accepted"] == 0.5 and s["bend"]["ocp"]["accepted_1cm"] == 0.5
    assert s["bend"]["ocp+polish"]["accepted"] == 1.0 and s["bend"]["ocp+polish"]["accepted_1cm"] == 0.5
    assert s["bend"]["grid"]["accepted_1cm"] == 1.0
    assert s["bend"]["ocp"]["gain_agrees_with_grid"] == 0.5  # 2.0 vs 1.5 agree; 0.5 vs 2.0 do not
    assert s["bend"]["ocp"]["mean_label_minus_rule_m"] == pytest.approx(-0.015)
    assert s["straight"]["grid"]["n"] == 1 and s["straight"]["ocp"]["accepted"] == 1.0
