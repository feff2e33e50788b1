"""The OCP's single-shooting method: its objective is the transcription's on the dynamics'
own solution, its gradient is exact, the numeric rollout (damped Newton, adjoint) agrees with
the CasADi graph's (rootfinders, automatic differentiation), and a solve reports what it
reached."""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import pytest

from snakeop.control.fixed import fixed_open_space
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.mpc_baselines.ocp import OCPConfig, OCPTeacher, sample_plant_state
from snakeop.mpc_baselines.teacher import TeacherConfig

SMALL = dict(horizon_s=0.6, n_knots=6, skip_s=0.2, codegen=False, max_iter=15)
# the shooting graph in CasADi's SX virtual machine costs ~2 s an objective and gradient
# here (no generated C in the tests): a few iterations of one annealing stage
SHOOT = dict(SMALL, max_iter=3, anneal=((0.01, 5e-4),), method="single_shooting")
TC = TeacherConfig(horizon_s=0.8, skip_s=0.2)


@pytest.fixture(scope="module")
def setup():
    scene = build_scene(SceneParams(fixture="straight", clearance=1.4, length_m=1.0))
    state = sample_plant_state(scene, t_s=2.0, seed=0, controller=fixed_open_space())
    shoot = OCPTeacher(scene, config=TC, ocp=OCPConfig(**SHOOT))
    trans = OCPTeacher(scene, config=TC, ocp=OCPConfig(**SMALL))
    graph = OCPTeacher(scene, config=TC, ocp=OCPConfig(**SHOOT, rollout="graph"))
    return scene, state, shoot, trans, graph


def test_the_shooting_objective_is_the_transcriptions_on_the_simulated_trajectory(setup):
    """f_shoot(c) against the NLP's f at the trajectory `simulate` integrates (its own Newton /
    KINSOL steps, where every transcription constraint vanishes)."""
    _, state, shoot, trans, graph = setup
    rng = np.random.default_rng(1)
    eps, smooth = trans.ocp.anneal[-1]
    for _ in range(3):
        coefs = rng.uniform(-0.5, 0.5, (3, trans.basis.n_coef))
        sim = trans.simulate(state, coefs)
        z = trans._pack(sim["X"], sim["U"])
        P, _, _ = trans.parameters(state, coefs, eps=eps, smooth=smooth)
        assert np.abs(np.asarray(trans.solver.get_function("nlp_g")(z, P))).max() < 1e-8
        f_nlp = float(trans.solver.get_function("nlp_f")(z, P))
        for T in (shoot, graph):  # the numeric rollout and the graph's
            f, rmax, terms, _ = T._shoot_eval(coefs.ravel(), P, grad=False)
            assert float(rmax) < 1e-8
            assert float(f) == pytest.approx(f_nlp, abs=1e-8)
            np.testing.assert_allclose(np.asarray(terms).ravel(), np.asarray(trans._terms_fn(z, P)[0]).ravel(),
                                       atol=1e-8)


@pytest.mark.parametrize("rollout", ["numeric", "graph"])
def test_the_shooting_gradient_matches_central_differences(setup, rollout):
    _, state, shoot, _, graph = setup
    T = shoot if rollout == "numeric" else graph
    rng = np.random.default_rng(2)
    coefs = rng.uniform(-0.4, 0.4, 3 * T.basis.n_coef)
    eps, smooth = T.ocp.anneal[-1]
    P, _, _ = T.parameters(state, coefs.reshape(3, -1), eps=eps, smooth=smooth)
    _, g, _ = T._shoot_eval(coefs, P, grad=True)
    g = np.asarray(g).ravel()
    h = 1e-6
    for d in [np.eye(coefs.size)[0], np.eye(coefs.size)[4]] + [rng.standard_normal(coefs.size) for _ in range(2)]:
        fd = (float(T._shoot_eval(coefs + h * d, P, grad=False)[0])
              - float(T._shoot_eval(coefs - h * d, P, grad=False)[0])) / (2 * h)
        assert g @ d == pytest.approx(fd, rel=1e-5, abs=1e-8)


def test_the_numeric_rollout_and_its_adjoint_agree_with_the_graph(setup):
    """Two implementations of J(c) and ∇J(c): numpy's damped Newton with the hand-written
    adjoint, and CasADi's rootfinders differentiated by CasADi, on the nominal (c = 0) and
    on seeded fields, each evaluated cold (no warm roots) and after a nearby field (warm)."""
    _, state, shoot, _, graph = setup
    eps, smooth = shoot.ocp.anneal[-1]
    rng = np.random.default_rng(5)
    fields = [np.zeros(3 * shoot.basis.n_coef)] + [rng.uniform(-0.2, 0.2, 3 * shoot.basis.n_coef) for _ in range(3)]
    for coefs in fields:
        P, _, _ = shoot.parameters(state, coefs.reshape(3, -1), eps=eps, smooth=smooth)
        f_ref, g_ref, r_ref = graph._shoot_eval(coefs, P, grad=True)
        assert float(r_ref) < 1e-8
        shoot._shooter._warm = None
        shoot._shoot_eval(coefs + 0.01, P, grad=False)  # the next call starts from these roots
        for _ in ("warm", "again"):
            f, g, r = shoot._shoot_eval(coefs, P, grad=True)
            assert r < 1e-8
            assert f == pytest.approx(float(f_ref), abs=1e-9)
            np.testing.assert_allclose(g, np.asarray(g_ref).ravel(), rtol=1e-6, atol=1e-9)


def test_a_shooting_solve_improves_the_objective_and_reports_its_status(setup):
    scene, state, _, _, _ = setup
    # the phase wrap is a parameter fixed from the start (zero) when no re-solve moves it
    shoot = OCPTeacher(scene, config=TC, ocp=OCPConfig(**SHOOT, wrap_resolve=False))
    zero = np.zeros((3, shoot.basis.n_coef))
    res = shoot.solve(state, warm=zero, check=False)
    assert res.extra["method"] == "single_shooting"
    eps, smooth = shoot.ocp.anneal[-1]
    P, _, _ = shoot.parameters(state, zero, eps=eps, smooth=smooth)
    f0 = float(shoot._shoot_eval(zero.ravel(), P, grad=False)[0])
    assert res.objective < f0 - 1e-3
    assert float(shoot._shoot_eval(res.coefs.ravel(), P, grad=False)[0]) == pytest.approx(res.objective, abs=1e-12)
    assert np.all(np.abs(res.coefs) <= shoot.config.coef_bound + 1e-12)
    # every stage's record, and the status of the last
    stages = [s for s in res.extra["stages"] if "stage" in s]
    assert [s["stage"] for s in stages][-len(shoot.ocp.anneal):] == list(range(len(shoot.ocp.anneal)))
    assert res.converged == stages[-1]["success"]
    # the numeric rollout's Newton work is recorded per stage: every start evaluates r once
    # before iterating, so there are more evaluations than iterations, one start per step at least
    newton = stages[-1]["newton"]
    n_knots = shoot.ocp.n_knots
    assert newton["iters"] > 0 and newton["evals"] >= newton["iters"] + n_knots * stages[-1]["n_evals"]
    assert res.iterations == sum(s["iter"] for s in stages)
    assert 1 <= res.iterations <= SHOOT["max_iter"] * len(SHOOT["anneal"])  # L-BFGS-B honours max_iter
    # one iteration per stage cannot converge, and says so
    starved = OCPTeacher(scene, config=TC, ocp=OCPConfig(**{**SHOOT, "max_iter": 1}))
    r1 = starved.solve(state, warm=zero, check=False)
    assert r1.status.startswith("failed: ") and not r1.converged


def test_the_shooting_method_carries_the_curvature_channel(setup):
    scene, state, _, _, _ = setup
    T = OCPTeacher(scene, config=TC, ocp=OCPConfig(**{**SHOOT, "max_iter": 2}, bend=True))
    unit = np.linspace(0.0, 0.05, scene.snake.n_joints)
    res = T.solve(state, unit_offsets_rad=unit, warm=np.zeros((3, T.basis.n_coef)))
    assert 0.0 <= res.gain <= T.ocp.gain_max
    np.testing.assert_array_equal(res.offsets_rad, res.gain * unit)
    assert res.check.progress_rule is not None
    with pytest.raises(ValueError, match="method"):
        OCPConfig(method="multiple_shooting")
    with pytest.raises(ValueError, match="rollout"):
        OCPConfig(method="single_shooting", rollout="unrolled")


def test_where_the_fast_rollout_stalls_the_robust_one_takes_over(setup):
    """A seeded field on which Newton from the previous root stalls at one step (found with
    rng 1, third draw, as in the transcription test above): the fast graph leaves a residual,
    the robust graph does not, and `_shoot_eval` returns the robust value with its gradient.
    The numeric rollout's damped Newton converges at every step there, to the same value."""
    _, state, numeric, _, shoot = setup
    rng = np.random.default_rng(1)
    coefs = [rng.uniform(-0.5, 0.5, (3, shoot.basis.n_coef)) for _ in range(3)][2].ravel()
    eps, smooth = shoot.ocp.anneal[-1]
    P, _, _ = shoot.parameters(state, coefs.reshape(3, -1), eps=eps, smooth=smooth)
    _, r_fast, _, _ = shoot._shoot_fast[0](coefs, P)
    f_rob, r_rob, _, _ = shoot._shoot_fn(coefs, P)
    assert float(r_fast) > 1e-3 and float(r_rob) < 1e-8
    f, g, r = shoot._shoot_eval(coefs, P, grad=True)
    assert float(f) == float(f_rob) and float(r) < 1e-8
    np.testing.assert_array_equal(np.asarray(g), np.asarray(shoot._shoot_grad(coefs, P)[1]))
    numeric._shooter._warm = None
    sh = numeric._shooter(coefs, P, grad=True)
    assert sh.rmax < 1e-8 and sh.stats["restarts"] == 0
    assert sh.f == pytest.approx(float(f_rob), abs=1e-9)
    np.testing.assert_allclose(sh.grad, np.asarray(g).ravel(), rtol=1e-6, atol=1e-9)
