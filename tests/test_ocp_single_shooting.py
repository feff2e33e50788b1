"""The OCP's single-shooting method: its objective is the transcription's on the dynamics'
own solution, its gradient is exact, and a solve reports what it reached."""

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
    return scene, state, shoot, trans


def test_the_shooting_objective_is_the_transcriptions_on_the_simulated_trajectory(setup):
    """f_shoot(c) against the NLP's f at the trajectory `simulate` integrates (its own Newton /
    KINSOL steps, where every transcription constraint vanishes)."""
    _, state, shoot, trans = setup
    rng = np.random.default_rng(1)
    eps, smooth = trans.ocp.anneal[-1]
    for _ in range(3):
        coefs = rng.uniform(-0.5, 0.5, (3, trans.basis.n_coef))
        sim = trans.simulate(state, coefs)
        z = trans._pack(sim["X"], sim["U"])
        P, _, _ = trans.parameters(state, coefs, eps=eps, smooth=smooth)
        assert np.abs(np.asarray(trans.solver.get_function("nlp_g")(z, P))).max() < 1e-8
        f_nlp = float(trans.solver.get_function("nlp_f")(z, P))
        f, rmax, terms, _ = shoot._shoot_fn(coefs.ravel(), P)
        assert float(rmax) < 1e-8
        assert float(f) == pytest.approx(f_nlp, abs=1e-8)
        np.testing.assert_allclose(np.asarray(terms).ravel(), np.asarray(trans._terms_fn(z, P)[0]).ravel(),
                                   atol=1e-8)


def test_the_shooting_gradient_matches_central_differences(setup):
    _, state, shoot, _ = setup
    rng = np.random.default_rng(2)
    coefs = rng.uniform(-0.4, 0.4, 3 * shoot.basis.n_coef)
    eps, smooth = shoot.ocp.anneal[-1]
    P, _, _ = shoot.parameters(state, coefs.reshape(3, -1), eps=eps, smooth=smooth)
    _, g, _ = shoot._shoot_grad(coefs, P)
    g = np.asarray(g).ravel()
    h = 1e-6
    for d in [np.eye(coefs.size)[0], np.eye(coefs.size)[4]] + [rng.standard_normal(coefs.size) for _ in range(2)]:
        fd = (float(shoot._shoot_fn(coefs + h * d, P)[0]) - float(shoot._shoot_fn(coefs - h * d, P)[0])) / (2 * h)
        assert g @ d == pytest.approx(fd, rel=1e-5, abs=1e-8)


def test_a_shooting_solve_improves_the_objective_and_reports_its_status(setup):
    scene, state, _, _ = setup
    # the phase wrap is a parameter fixed from the start (zero) when no re-solve moves it
    shoot = OCPTeacher(scene, config=TC, ocp=OCPConfig(**SHOOT, wrap_resolve=False))
    zero = np.zeros((3, shoot.basis.n_coef))
    res = shoot.solve(state, warm=zero, check=False)
    assert res.extra["method"] == "single_shooting"
    eps, smooth = shoot.ocp.anneal[-1]
    P, _, _ = shoot.parameters(state, zero, eps=eps, smooth=smooth)
    f0 = float(shoot._shoot_fn(zero.ravel(), P)[0])
    assert res.objective < f0 - 1e-3
    assert float(shoot._shoot_fn(res.coefs.ravel(), P)[0]) == pytest.approx(res.objective, abs=1e-12)
    assert np.all(np.abs(res.coefs) <= shoot.config.coef_bound + 1e-12)
    # every stage's record, and the status of the last
    stages = [s for s in res.extra["stages"] if "stage" in s]
    assert [s["stage"] for s in stages][-len(shoot.ocp.anneal):] == list(range(len(shoot.ocp.anneal)))
    assert res.converged == stages[-1]["success"]
    assert res.iterations == sum(s["iter"] for s in stages)
    assert 1 <= res.iterations <= SHOOT["max_iter"] * len(SHOOT["anneal"])  # L-BFGS-B honours max_iter
    # one iteration per stage cannot converge, and says so
    starved = OCPTeacher(scene, config=TC, ocp=OCPConfig(**{**SHOOT, "max_iter": 1}))
    r1 = starved.solve(state, warm=zero, check=False)
    assert r1.status.startswith("failed: ") and not r1.converged


def test_the_shooting_method_carries_the_curvature_channel(setup):
    scene, state, _, _ = setup
    T = OCPTeacher(scene, config=TC, ocp=OCPConfig(**{**SHOOT, "max_iter": 2}, bend=True))
    unit = np.linspace(0.0, 0.05, scene.snake.n_joints)
    res = T.solve(state, unit_offsets_rad=unit, warm=np.zeros((3, T.basis.n_coef)))
    assert 0.0 <= res.gain <= T.ocp.gain_max
    np.testing.assert_array_equal(res.offsets_rad, res.gain * unit)
    assert res.check.progress_rule is not None
    with pytest.raises(ValueError, match="method"):
        OCPConfig(method="multiple_shooting")


def test_where_the_fast_rollout_stalls_the_robust_one_takes_over(setup):
    """A seeded field on which Newton from the previous root stalls at one step (found with
    rng 1, third draw, as in the transcription test above): the fast graph leaves a residual,
    the robust graph does not, and `_shoot_eval` returns the robust value with its gradient."""
    _, state, shoot, _ = setup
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
