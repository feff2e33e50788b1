"""The CasADi OCP teacher: derivatives, dynamics consistency, errors, an end-to-end solve."""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import casadi as ca
import mujoco
import numpy as np
import pytest
from _replay import replay_check

from snakeop.control.fixed import fixed_open_space
from snakeop.dynamics import casadi_dynamics as cd
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.mpc_baselines.field_basis import PlantState
from snakeop.mpc_baselines.ocp import (
    OCPConfig,
    OCPTeacher,
    _compile_with_derivatives,
    sample_plant_state,
    state_from_plant,
)
from snakeop.mpc_baselines.teacher import LabelCheck, TeacherConfig

SMALL = OCPConfig(horizon_s=0.6, n_knots=6, skip_s=0.2, codegen=False, max_iter=15)


@pytest.fixture(scope="module")
def setup():
    scene = build_scene(SceneParams(fixture="straight", clearance=1.4, length_m=1.0))
    # a state of the open-space gait: the derivative and KKT tolerances below were measured there
    state = sample_plant_state(scene, t_s=2.0, seed=0, controller=fixed_open_space())
    teacher = OCPTeacher(scene, config=TeacherConfig(horizon_s=0.8, skip_s=0.2), ocp=SMALL)
    return scene, state, teacher


def _random_point(teacher, state, rng):
    coefs = rng.uniform(-0.5, 0.5, (3, teacher.basis.n_coef))
    sim = teacher.simulate(state, coefs)
    z = teacher._pack(sim["X"], sim["U"])
    eps, smooth = teacher.ocp.anneal[-1]
    P, _, _ = teacher.parameters(state, coefs, eps=eps, smooth=smooth)
    return z, P


def test_objective_gradient_matches_central_differences(setup):
    _, state, teacher = setup
    rng = np.random.default_rng(3)
    z, P = _random_point(teacher, state, rng)
    z = z + 1e-3 * rng.standard_normal(z.size)  # off the dynamics manifold: a generic point
    f = teacher.solver.get_function("nlp_f")
    grad = teacher.solver.get_function("nlp_grad_f")
    _, g = grad(z, P)
    g = np.asarray(g).ravel()
    assert np.all(np.isfinite(g))
    h = 1e-6
    # every coefficient, plus random directions through the whole decision vector
    nq = teacher.model.nq
    dirs = [np.eye(z.size)[2 * nq + i] for i in range(teacher.model.nc)]
    dirs += [rng.standard_normal(z.size) for _ in range(6)]
    for d in dirs:
        fd = (float(f(z + h * d, P)) - float(f(z - h * d, P))) / (2 * h)
        assert g @ d == pytest.approx(fd, rel=1e-5, abs=1e-7)


def test_constraint_jacobian_matches_central_differences(setup):
    _, state, teacher = setup
    rng = np.random.default_rng(4)
    z, P = _random_point(teacher, state, rng)
    gfun = teacher.solver.get_function("nlp_g")
    jac = teacher.solver.get_function("nlp_jac_g")
    _, J = jac(z, P)
    J = np.asarray(ca.DM(J))
    h = 1e-6
    for _ in range(4):
        d = rng.standard_normal(z.size)
        fd = (np.asarray(gfun(z + h * d, P)).ravel() - np.asarray(gfun(z - h * d, P)).ravel()) / (2 * h)
        np.testing.assert_allclose(J @ d, fd, rtol=1e-5, atol=1e-6 * (1 + np.abs(fd).max()))


def test_compiled_derivatives_match_symbolic(tmp_path, monkeypatch):
    monkeypatch.setenv("SNAKEOP_CACHE_DIR", str(tmp_path))
    x, u, p = ca.SX.sym("x", 3), ca.SX.sym("u", 2), ca.SX.sym("p", 2)
    F = ca.Function("toy_stage", [x, u, p], [ca.vertcat(ca.sin(x[0]) * u[1] * p[0], x[2] ** 2 * u[0] + p[1]),
                                             ca.sum1(x ** 3) * p[1] + ca.sumsqr(u)], ["x", "u", "p"], ["g", "f"])
    E = _compile_with_derivatives(F, key="test", n_diff=2, hessian=True)
    z = ca.MX.sym("z", 5)
    P = ca.MX.sym("P", 2)
    rng = np.random.default_rng(0)
    zv, pv = rng.standard_normal(5), rng.standard_normal(2)
    for fn in (F, E):
        g, f = fn(z[:3], z[3:], P)
        lag = f + ca.dot(ca.DM([0.7, -1.3]), g)
        J = ca.Function("J", [z, P], [ca.jacobian(g, z), ca.gradient(f, z), ca.hessian(lag, z)[0]])
        out = [np.asarray(ca.DM(o)) for o in J(zv, pv)]
        if fn is F:
            ref = out
        else:
            for a, b in zip(out, ref):
                np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


def test_dynamics_residual_vanishes_on_forward_integration(setup):
    """rnea − τ_servo − τ_contact = 0 along a CVODES trajectory of M a = τ − b (CRBA + QR)."""
    _, state, teacher = setup
    m = teacher.model
    rng = np.random.default_rng(5)
    coefs = rng.uniform(-0.5, 0.5, (3, teacher.basis.n_coef))
    eps, smooth = teacher.ocp.anneal[-1]
    P, q0, v0 = teacher.parameters(state, coefs, eps=eps, smooth=smooth)
    p = ca.DM(P[:m.np])
    c = ca.DM(coefs.ravel())
    q, v, a, t = ca.SX.sym("q", m.nq), ca.SX.sym("v", m.nq), ca.SX.sym("a", m.nq), ca.SX.sym("t")
    r, tau_j, _, _ = m.dyn_residual(q, v, a, t, c, p)
    tau_c, _ = m.contact_tau(q, v, p)
    tau = ca.vertcat(ca.SX.zeros(3), tau_j) + tau_c
    res_fn = ca.Function("res", [q, v, a, t], [r])
    tau_fn = ca.Function("tau", [q, v, t], [tau])
    fd = cd.forward_dynamics_fn(teacher.spec)
    xs, ts = ca.MX.sym("x", 2 * m.nq), ca.MX.sym("t")
    acc = fd(xs[:m.nq], xs[m.nq:], tau_fn(xs[:m.nq], xs[m.nq:], ts))
    grid = np.linspace(0.0, 0.2, 5)
    F = ca.integrator("F", "cvodes", {"x": xs, "t": ts, "ode": ca.vertcat(xs[m.nq:], acc)}, 0.0, grid[1:],
                      {"abstol": 1e-10, "reltol": 1e-10})
    X = np.asarray(F(x0=np.concatenate([q0, v0]))["xf"])
    assert np.abs(X[:m.nq, -1] - q0).max() > 1e-3  # it moved
    for k in range(X.shape[1]):
        qk, vk = X[:m.nq, k], X[m.nq:, k]
        ak = np.asarray(fd(qk, vk, tau_fn(qk, vk, grid[k + 1]))).ravel()
        assert np.abs(np.asarray(res_fn(qk, vk, ak, grid[k + 1]))).max() < 1e-8


def test_simulation_satisfies_transcription_and_converges(setup):
    """The OCP's own forward simulation makes every constraint vanish, and its implicit-Euler
    states approach the CVODES solution at first order as the step halves."""
    scene, state, teacher = setup
    rng = np.random.default_rng(6)
    coefs = rng.uniform(-0.5, 0.5, (3, teacher.basis.n_coef))
    sim = teacher.simulate(state, coefs)
    z = teacher._pack(sim["X"], sim["U"])
    eps, smooth = teacher.ocp.anneal[-1]
    P, _, _ = teacher.parameters(state, coefs, eps=eps, smooth=smooth)
    g = np.asarray(teacher.solver.get_function("nlp_g")(z, P)).ravel()
    assert np.abs(g).max() < 1e-8
    # convergence in h: two finer teachers over the same 0.3 s
    errs = []
    ref = None
    for n in (48, 24, 12):
        T = OCPTeacher(scene, config=TeacherConfig(horizon_s=0.8, skip_s=0.2), ocp=OCPConfig(horizon_s=0.3, n_knots=n,
                                                                                 skip_s=0.1, codegen=False))
        s = T.simulate(state, coefs)
        if ref is None:
            ref = s["X"][:, -1]
        else:
            errs.append(np.abs(s["X"][:T.model.nq, -1] - ref[:T.model.nq]).max())
    assert errs[1] > errs[0]  # coarser is worse
    assert 1.3 < errs[1] / errs[0] < 4.0  # about first order (2x per halving, against a finite reference)


def test_infeasible_state_is_a_clear_error(setup):
    scene, state, teacher = setup
    model = teacher.mj_model
    bad = state.mj_state.copy()
    y_adr = 1 + model.jnt_qposadr[model.joint("root_y").id]
    bad[y_adr] += 0.05  # 5 cm sideways: through the wall of a 8.4 cm pipe
    with pytest.raises(ValueError, match="infeasible"):
        teacher.solve(PlantState(mj_state=bad, gait=state.gait, t=state.t), check=False)
    nan = state.mj_state.copy()
    nan[y_adr] = np.nan
    with pytest.raises(ValueError, match="not finite"):
        teacher.solve(PlantState(mj_state=nan, gait=state.gait, t=state.t), check=False)


def test_config_validation():
    with pytest.raises(ValueError, match="n_knots"):
        OCPConfig(n_knots=2)
    with pytest.raises(ValueError, match="hessian"):
        OCPConfig(hessian="bfgs")
    with pytest.raises(ValueError, match="unknown"):
        OCPConfig.from_dict({"horizon": 1.0})
    with pytest.raises(ValueError, match="skip_s"):
        OCPConfig(horizon_s=1.0, skip_s=1.0)


class _RecordingSolver:
    """Wraps a CasADi nlpsol: records each call's arguments and solution."""

    def __init__(self, solver):
        self.solver = solver
        self.calls = []

    def __call__(self, **kw):
        sol = self.solver(**kw)
        self.calls.append((kw, sol))
        return sol

    def __getattr__(self, name):
        return getattr(self.solver, name)


def _kkt_residuals(solver, kw, sol) -> dict:
    """First-order optimality of an NLP solution, evaluated with CasADi's own functions.

    min f(x) s.t. g(x) = 0, lbx <= x <= ubx: stationarity ∇f + J_gᵀλ_g + λ_x = 0,
    primal feasibility, bounds, and complementarity (λ_x > 0 only at an upper bound,
    < 0 only at a lower one: CasADi's sign convention).
    """
    x = np.asarray(sol["x"]).ravel()
    lam_x, lam_g = np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel()
    p = kw["p"]
    g = np.asarray(solver.get_function("nlp_g")(x, p)).ravel()
    _, grad_f = solver.get_function("nlp_grad_f")(x, p)
    _, jac_g = solver.get_function("nlp_jac_g")(x, p)
    stat = np.asarray(grad_f).ravel() + np.asarray(jac_g).T @ lam_g + lam_x
    lb = np.broadcast_to(np.asarray(kw["lbx"], float).ravel(), x.shape)
    ub = np.broadcast_to(np.asarray(kw["ubx"], float).ravel(), x.shape)
    gap = np.where(lam_x > 0, ub - x, np.where(lam_x < 0, x - lb, 0.0))
    return {"stationarity": float(np.abs(stat).max()), "grad_f": float(np.abs(np.asarray(grad_f)).max()),
            "primal": float(np.abs(g).max()),
            "bounds": float(max((lb - x).max(), (x - ub).max(), 0.0)),
            "complementarity": float(np.abs(lam_x * gap).max())}


def test_end_to_end_solve_returns_coefficients_and_status(setup, monkeypatch):
    scene, state, teacher = setup
    rec = _RecordingSolver(teacher.solver)
    monkeypatch.setattr(teacher, "solver", rec)
    res = teacher.solve(state, warm=np.zeros((3, teacher.basis.n_coef)))
    assert res.teacher == "ocp"
    assert res.coefs.shape == (3, teacher.basis.n_coef) and np.all(np.isfinite(res.coefs))
    # 15 iterations per annealing stage cannot reach a KKT point from the nominal gait
    # (measured: both stages hit the cap, stationarity residual 42): the result must say
    # so, and the final iterate must indeed not satisfy first-order optimality
    assert res.iterations == len(SMALL.anneal) * SMALL.max_iter
    assert res.status == "failed: Maximum_Iterations_Exceeded" and not res.converged
    kkt = _kkt_residuals(rec.solver, *rec.calls[-1])
    assert kkt["stationarity"] > 1e-2 or kkt["primal"] > 1e-4
    assert np.isfinite(res.objective)
    # the MuJoCo check's numbers, against an independent replay of the same fields
    assert isinstance(res.check, LabelCheck)
    tc = teacher.config
    rep = replay_check(scene, state, res.coefs, tc.check_factor * tc.horizon_s, tc.const_amp_grid)
    assert res.check.accepted == (rep["label"] > max(rep["nominal"], rep["best_const"]))
    assert res.check.progress_label == pytest.approx(rep["label"], abs=3e-3)
    assert res.check.progress_nominal == pytest.approx(rep["nominal"], abs=3e-3)
    assert res.check.progress_best_const == pytest.approx(rep["best_const"], abs=3e-3)
    # a starved solve is recorded as a failure, with its (non-zero) iterate, not a zero target
    starved = OCPTeacher(teacher.scene, config=teacher.config, ocp=OCPConfig(**{**SMALL.__dict__, "max_iter": 1}))
    r1 = starved.solve(state, warm=np.full((3, teacher.basis.n_coef), 0.2), check=False)
    assert r1.status.startswith("failed: ")
    assert not r1.converged and np.any(r1.coefs != 0)


@pytest.mark.slow
def test_a_solved_ocp_satisfies_the_kkt_conditions(setup, monkeypatch):
    scene, state, _ = setup
    T = OCPTeacher(scene, config=TeacherConfig(horizon_s=0.8, skip_s=0.2),
                   ocp=OCPConfig(**{**SMALL.__dict__, "max_iter": 200}))
    rec = _RecordingSolver(T.solver)
    monkeypatch.setattr(T, "solver", rec)
    res = T.solve(state, warm=np.zeros((3, T.basis.n_coef)), check=False)
    assert res.status == "solved" and res.converged
    kkt = _kkt_residuals(rec.solver, *rec.calls[-1])
    # IPOPT's tol (1e-8) bounds the *scaled* optimality error; unscaled, stationarity is
    # small relative to the gradient (measured 1.1e-7 to 2.4e-5 with |∇f| ~ 5 across
    # plant versions), dynamics defects 6.7e-9; bounds hold exactly
    assert kkt["stationarity"] < 1e-5 * max(1.0, kkt["grad_f"])
    assert kkt["primal"] < 1e-6
    assert kkt["bounds"] <= 1e-9
    assert kkt["complementarity"] < 1e-6


def test_state_mapping_roundtrip(setup):
    _, state, teacher = setup
    q, v = state_from_plant(teacher.mj_model, state)
    assert q.shape == (18,) and v.shape == (18,)
    # the smooth model's head is where MuJoCo's is
    d = mujoco.MjData(teacher.mj_model)
    mujoco.mj_setState(teacher.mj_model, d, state.mj_state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    mujoco.mj_forward(teacher.mj_model, d)
    head = d.site_xpos[teacher.mj_model.site("head_tip").id, :2]
    np.testing.assert_allclose(teacher._head_xy(q), head, atol=1e-9)


def test_exact_hessian_of_lagrangian_matches_differences_of_its_gradient(setup):
    scene, state, _ = setup
    T = OCPTeacher(scene, config=TeacherConfig(horizon_s=0.8, skip_s=0.2),
                   ocp=OCPConfig(**{**SMALL.__dict__, "hessian": "exact"}))
    rng = np.random.default_rng(7)
    z, P = _random_point(T, state, rng)
    lam_f, lam_g = 1.3, rng.standard_normal(T.ng)
    H = np.asarray(ca.DM(T.solver.get_function("nlp_hess_l")(z, P, lam_f, lam_g)))
    H = H + H.T - np.diag(np.diag(H))  # the solver gets the upper triangle
    grad_f, jac_g = T.solver.get_function("nlp_grad_f"), T.solver.get_function("nlp_jac_g")

    def grad_lag(zz):
        g = np.asarray(grad_f(zz, P)[1]).ravel()
        J = np.asarray(ca.DM(jac_g(zz, P)[1]))
        return lam_f * g + J.T @ lam_g

    h = 1e-6
    for _ in range(3):
        d = rng.standard_normal(z.size)
        fd = (grad_lag(z + h * d) - grad_lag(z - h * d)) / (2 * h)
        np.testing.assert_allclose(H @ d, fd, rtol=1e-4, atol=1e-5 * (1 + np.abs(fd).max()))
