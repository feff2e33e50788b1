"""The OSQP command projection against exact references.

References used here are independent of the module: a loop-based forward kinematics
with an eigen-decomposition principal axis, central finite differences, a dense QP
built from the definitions, its KKT conditions, SciPy's SLSQP and `lsq_linear`.
"""

from __future__ import annotations

import dataclasses
import logging
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.optimize import lsq_linear, minimize

from snakeop.core.spec import SnakeSpec
from snakeop.control.projection import CommandProjector, ProjectionConfig, box_bounds, lateral_offsets

SPEC = SnakeSpec()
N = SPEC.n_joints
NP = N + 2
LIM = SPEC.joint_limit_rad
RATE = SPEC.actuator.speed_limit_rad_s * SPEC.control_period_s
TAU = SPEC.actuator.peak_torque_nm
ELL = SPEC.link_length_m
OSQP_ONLY = ProjectionConfig(solver="osqp", closed_form_shortcut=False)
# ADMM alone is accurate to about eps; where no constraint is active there is nothing
# to polish, so tests that compare such solutions to 1e-6 tighten eps.
OSQP_TIGHT = ProjectionConfig(solver="osqp", closed_form_shortcut=False, eps_abs=1e-8, eps_rel=1e-8, max_iter=20000)
ACTIVE = (0.7, 0.95)  # passage narrower than the body: the clearance binds


# ---- independent references ---------------------------------------------------------
def ref_points(q: np.ndarray) -> np.ndarray:
    """Link-end positions by walking the chain (head front at the origin, link 0 along -x)."""
    pts = [np.zeros(2)]
    heading = 0.0
    for k in range(N + 1):
        pts.append(pts[-1] + ELL * np.array([-np.cos(heading), -np.sin(heading)]))
        if k < N:
            heading += q[k]
    return np.array(pts)


def ref_lateral(q: np.ndarray) -> np.ndarray:
    """Lateral offsets from the principal axis (eigh of the covariance), axis tail -> head."""
    pts = ref_points(q)
    d = pts - pts.mean(axis=0)
    evals, evecs = np.linalg.eigh(d.T @ d)
    e1 = evecs[:, np.argmax(evals)]
    if e1 @ (pts[0] - pts[-1]) < 0:
        e1 = -e1
    e2 = np.array([-e1[1], e1[0]])
    return d @ e2


def ref_jacobian(q: np.ndarray, step: float = 1e-6) -> np.ndarray:
    jac = np.empty((NP, N))
    for i in range(N):
        dq = np.zeros(N)
        dq[i] = step
        jac[:, i] = (ref_lateral(q + dq) - ref_lateral(q - dq)) / (2 * step)
    return jac


def ref_box(q, qd, q_prev, k, c, tau=TAU):
    """The box B from its definition: hard H = angle & rate, torque T intersected or nearest."""
    h_lo = np.maximum(-LIM, q_prev - RATE)
    h_hi = np.minimum(LIM, q_prev + RATE)
    t_lo = q + (c * qd - tau) / k
    t_hi = q + (c * qd + tau) / k
    lo, hi = np.empty(N), np.empty(N)
    for i in range(N):
        a, b = max(h_lo[i], t_lo[i]), min(h_hi[i], t_hi[i])
        if a <= b:
            lo[i], hi[i] = a, b
        else:  # empty: pin to the point of H nearest T
            lo[i] = hi[i] = h_hi[i] if t_lo[i] > h_hi[i] else h_lo[i]
    return lo, hi


def dense_qp(prob, cfg=ProjectionConfig()):
    """(P, qv, A, l, u) of the projection QP over z = [x, s], built from the definitions."""
    lo, hi = ref_box(prob["q"], prob["qd"], prob["q_prev"], prob["stiffness"], prob["damping"])
    w = np.ones(N) if cfg.joint_weights is None else np.asarray(cfg.joint_weights)
    P = np.diag(np.concatenate([w, np.full(NP, cfg.slack_penalty)]))
    qv = np.concatenate([-w * prob["q_des"], np.zeros(NP)])
    y0 = ref_lateral(prob["q"])
    jac = ref_jacobian(prob["q"])
    h = max(0.5 * (prob["w_est"] - SPEC.diameter_m) - cfg.clearance_margin_m, 0.0)
    A = np.block([[np.eye(N), np.zeros((N, NP))], [jac, -np.eye(NP)]])
    base = jac @ prob["q"] - y0
    l = np.concatenate([lo, base - h])
    u = np.concatenate([hi, base + h])
    return P, qv, A, l, u


def random_problem(rng: np.random.Generator, *, squeeze: tuple[float, float] = (0.85, 1.05)) -> dict:
    """A tick with an active clearance: the passage is narrower than the current body envelope."""
    amp = rng.uniform(0.2, 0.8)
    q = np.clip(amp * np.sin(rng.uniform(0, 2 * np.pi) - 0.6 * np.arange(N)) + 0.03 * rng.standard_normal(N),
                -LIM, LIM)  # fmt: skip
    envelope = 2 * np.abs(ref_lateral(q)).max() + SPEC.diameter_m
    return dict(
        q_des=q + rng.normal(0.0, 0.06, N),
        q=q,
        qd=rng.normal(0.0, 0.5, N),
        q_prev=np.clip(q + rng.normal(0.0, 0.01, N), -LIM, LIM),
        stiffness=rng.uniform(2.0, 25.0, N),
        damping=rng.uniform(0.04, 0.4, N),
        w_est=float(envelope * rng.uniform(*squeeze)),
    )


# ---- kinematics ------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(5))
def test_lateral_offsets_match_independent_kinematics(seed):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-0.8, 0.8, N)
    y, jac = lateral_offsets(q, ELL)
    np.testing.assert_allclose(y, ref_lateral(q), atol=1e-12)
    np.testing.assert_allclose(jac, ref_jacobian(q), atol=1e-7)
    # The offsets are a property of the shape: zero-mean and uncorrelated with the axis.
    assert abs(y.sum()) < 1e-12


def test_lateral_offsets_of_a_straight_body_and_a_single_bend():
    y, jac = lateral_offsets(np.zeros(N), ELL)
    np.testing.assert_allclose(y, 0.0, atol=1e-15)
    # Bending the middle joint of a straight body by dq moves the tail half sideways.
    q = np.zeros(N)
    q[7] = 1e-3
    np.testing.assert_allclose(lateral_offsets(q, ELL)[0], jac @ q, atol=1e-8)


# ---- configuration ------------------------------------------------------------------
@pytest.mark.parametrize(
    "kw, name",
    [
        (dict(slack_penalty=0.0), "slack_penalty"),
        (dict(eps_abs=-1.0), "eps_abs"),
        (dict(max_iter=0), "max_iter"),
        (dict(torque_margin_frac=0.95), "torque_margin_frac"),
        (dict(joint_weights=(1.0, -1.0)), "joint_weights"),
        (dict(polish="yes"), "polish"),
    ],
)
def test_config_rejects_bad_values(kw, name):
    with pytest.raises(ValueError, match=name):
        ProjectionConfig(**kw)


def test_config_unknown_keys_and_weights_length():
    with pytest.raises(ValueError, match="unknown"):
        ProjectionConfig.from_dict({"eps_abs": 1e-5, "epsabs": 1e-5})
    assert ProjectionConfig.from_dict(ProjectionConfig().to_dict()) == ProjectionConfig()
    with pytest.raises(ValueError, match="joint_weights"):
        CommandProjector(SPEC, config=ProjectionConfig(joint_weights=(1.0,) * (N - 1)))


def test_wrong_shapes_raise():
    pr = CommandProjector(SPEC)
    prob = random_problem(np.random.default_rng(0))
    prob["qd"] = np.zeros(N + 1)
    with pytest.raises(ValueError, match="qd"):
        pr.project(**prob)


# ---- boxes -----------------------------------------------------------------------
def test_box_priority_intersection_conflict_and_zero_stiffness():
    q = np.zeros(N)
    qp = np.zeros(N)
    k = np.full(N, 10.0)
    c = np.zeros(N)
    qd = np.zeros(N)
    qd[0] = 1000.0  # torque box centred far above the rate box
    c[0] = 0.1
    qd[1] = -1000.0
    c[1] = 0.1
    k[2] = 0.0  # no torque bound through the command
    qp[3] = q[3] = LIM  # rate box clipped by the angle limit
    b_lo, b_hi, h_lo, h_hi, t_lo, t_hi = box_bounds(
        q=q, qd=qd, q_prev=qp, stiffness=k, damping=c, angle_limit_rad=LIM, rate_step_rad=RATE, torque_max_nm=TAU
    )
    assert b_lo[0] == b_hi[0] == RATE  # pinned to the hard point nearest T
    assert b_lo[1] == b_hi[1] == -RATE
    assert (b_lo[2], b_hi[2]) == (-RATE, RATE) and np.isinf(t_lo[2])
    assert (b_lo[3], b_hi[3]) == (LIM - RATE, LIM)
    # Joints whose boxes do not conflict: the torque box (+-0.25 rad) contains H.
    np.testing.assert_allclose(b_lo[4:], -RATE)
    lo, hi = ref_box(q, qd, qp, np.where(k > 0, k, 1e-300), c)
    np.testing.assert_allclose(b_lo[[0, 1, 3, 4]], lo[[0, 1, 3, 4]])
    np.testing.assert_allclose(b_hi[[0, 1, 3, 4]], hi[[0, 1, 3, 4]])


def test_conflict_reported_in_active_sets():
    pr = CommandProjector(SPEC)
    qd = np.zeros(N)
    qd[0] = 1000.0
    res = pr.project(q_des=np.zeros(N), q=np.zeros(N), qd=qd, q_prev=np.zeros(N),
                     stiffness=np.full(N, 10.0), damping=np.full(N, 0.1))  # fmt: skip
    assert res.q_cmd[0] == pytest.approx(RATE)
    act = res.active_sets()
    assert act["torque"][0] and act["rate"][0] and not act["angle"][0]
    assert not act["torque"][1:].any() and not act["rate"][1:].any()


# ---- optimality ------------------------------------------------------------------
@pytest.mark.parametrize("cfg", [ProjectionConfig(), OSQP_TIGHT], ids=["shortcut", "osqp"])
def test_feasible_command_comes_back_unchanged(cfg):
    rng = np.random.default_rng(3)
    pr = CommandProjector(SPEC, config=cfg)
    for _ in range(5):
        prob = random_problem(rng)
        prob["q_des"] = prob["q_prev"] + rng.uniform(-0.5, 0.5, N) * RATE
        prob["qd"] = np.zeros(N)
        prob["w_est"] = 2 * np.abs(ref_lateral(prob["q"])).max() + SPEC.diameter_m + 0.05
        res = pr.project(**prob)
        np.testing.assert_allclose(res.q_cmd, prob["q_des"], atol=1e-6)
        assert res.slack.max() <= 1e-6
        res = pr.project(**{**prob, "w_est": None})
        np.testing.assert_allclose(res.q_cmd, prob["q_des"], atol=1e-6)


def test_without_clearance_osqp_equals_weighted_box_least_squares():
    rng = np.random.default_rng(4)
    w = tuple(rng.uniform(0.5, 3.0, N))
    pr = CommandProjector(SPEC, config=dataclasses.replace(OSQP_TIGHT, joint_weights=w))
    for _ in range(5):
        prob = {**random_problem(rng), "w_est": None}
        prob["q_des"] = prob["q"] + rng.normal(0.0, 0.3, N)
        lo, hi = ref_box(prob["q"], prob["qd"], prob["q_prev"], prob["stiffness"], prob["damping"])
        sw = np.sqrt(np.asarray(w))
        ref = lsq_linear(np.diag(sw), sw * prob["q_des"], bounds=(lo, hi + 1e-15), tol=1e-14).x
        res = pr.project(**prob)
        assert res.source == "osqp"
        np.testing.assert_allclose(res.q_cmd, ref, atol=1e-6)


@pytest.mark.parametrize("seed", range(6))
def test_solution_satisfies_kkt_conditions(seed):
    rng = np.random.default_rng(100 + seed)
    pr = CommandProjector(SPEC, config=OSQP_ONLY)
    prob = random_problem(rng, squeeze=ACTIVE)
    res = pr.project(**prob)
    assert res.source == "osqp" and res.status == "solved"
    P, qv, A, l, u = dense_qp(prob)
    z, y = res.primal, res.duals
    az = A @ z
    tol = 1e-6
    assert np.all(az >= l - tol) and np.all(az <= u + tol)  # primal feasibility
    # Dual feasibility and complementary slackness in OSQP's sign convention.
    upper = np.maximum(y, 0.0)
    lower = np.minimum(y, 0.0)
    assert np.all(upper * (u - az) <= tol) and np.all(lower * (l - az) <= tol)
    assert np.max(np.abs(P @ z + qv + A.T @ y)) <= 1e-5  # stationarity
    # The clearance really is active (so the test exercises it) and the slack is |s|.
    assert np.abs(y[N:]).max() > 1e-3
    np.testing.assert_allclose(res.slack, np.abs(z[N:]), atol=1e-12)


@pytest.mark.parametrize("seed", range(4))
def test_matches_independent_reference(seed):
    """Against the same QP with the slack eliminated, solved by L-BFGS-B and by SLSQP.

    For fixed x the optimal s_j is the distance of row j from its interval, so the QP
    equals min_x 1/2 |x - q_des|_W^2 + rho/2 sum_j dist(r_j(x), [l_j, u_j])^2 over the
    box: a smooth box-constrained problem with an exact gradient.
    """
    rng = np.random.default_rng(200 + seed)
    cfg = ProjectionConfig(solver="osqp", joint_weights=tuple(rng.uniform(0.5, 2.0, N)))
    pr = CommandProjector(SPEC, config=cfg)
    prob = random_problem(rng, squeeze=ACTIVE)
    res = pr.project(**prob)
    assert res.source == "osqp"
    P, qv, A, l, u = dense_qp(prob, cfg)
    w, rho = np.diag(P)[:N], cfg.slack_penalty
    jac, rl, ru = A[N:, :N], l[N:], u[N:]

    def f(x):
        r = jac @ x
        v = r - np.clip(r, rl, ru)
        return 0.5 * np.sum(w * (x - prob["q_des"]) ** 2) + 0.5 * rho * v @ v, w * (x - prob["q_des"]) + rho * jac.T @ v

    bounds = list(zip(l[:N], u[:N]))
    x0 = np.clip(prob["q_des"], l[:N], u[:N])
    ref = minimize(f, x0, jac=True, method="L-BFGS-B", bounds=bounds,
                   options={"ftol": 1e-16, "gtol": 1e-12, "maxiter": 10000, "maxcor": 30})  # fmt: skip
    np.testing.assert_allclose(res.q_cmd, ref.x, atol=1e-4)
    r = jac @ ref.x
    np.testing.assert_allclose(res.slack, np.abs(r - np.clip(r, rl, ru)), atol=1e-4)
    ref2 = minimize(lambda x: f(x)[0], x0, jac=lambda x: f(x)[1], method="SLSQP", bounds=bounds,
                    options={"ftol": 1e-15, "maxiter": 1000})  # fmt: skip
    np.testing.assert_allclose(res.q_cmd, ref2.x, atol=1e-4)


def test_shortcut_is_exact():
    """Where the clip is taken as the answer, OSQP on the full QP agrees with it (and the
    default solver, the exact active-set method, runs on the other ticks)."""
    rng = np.random.default_rng(7)
    fast, full = CommandProjector(SPEC), CommandProjector(SPEC, config=OSQP_ONLY)
    seen = set()
    for _ in range(20):
        prob = random_problem(rng, squeeze=(0.9, 1.05))
        a, b = fast.project(**prob), full.project(**prob)
        seen.add(a.source)
        np.testing.assert_allclose(a.q_cmd, b.q_cmd, atol=2e-5)
    assert seen == {"closed_form", "active_set"}


def test_clearance_violation_shrinks_with_the_penalty():
    """A passage 1 cm narrower than the body, reachable within one tick: the soft rows are
    exceeded only by lambda / rho, so a 100x stiffer penalty leaves ~100x less."""
    rng = np.random.default_rng(9)
    prob = random_problem(rng)
    q = prob["q"]
    prob.update(q_prev=q, qd=np.zeros(N), stiffness=np.full(N, 25.0), q_des=q * 1.1)
    prob["w_est"] = 2 * np.abs(ref_lateral(q)).max() + SPEC.diameter_m - 0.01
    y0, jac = ref_lateral(q), ref_jacobian(q)
    excess = []
    for rho in (1e3, 1e5):
        pr = CommandProjector(SPEC, config=ProjectionConfig(solver="osqp", slack_penalty=rho, max_iter=50000))
        res = pr.project(**prob)
        assert res.source == "osqp"
        excess.append(np.abs(y0 + jac @ (res.q_cmd - q)).max() - res.half_width_m)
    clip_excess = np.abs(y0 + jac @ (np.clip(prob["q_des"], res.box_lo, res.box_hi) - q)).max() - res.half_width_m
    assert clip_excess > 0.01
    assert 0 < excess[0] < 2e-3 and 0 < excess[1] < excess[0] / 30


# ---- failures and repairs --------------------------------------------------------------
def test_fallback_on_iteration_limit_is_counted_and_logged(caplog):
    cfg = ProjectionConfig(solver="osqp", max_iter=1, check_termination=1, polish=False,
                           closed_form_shortcut=False)
    pr = CommandProjector(SPEC, config=cfg)
    prob = random_problem(np.random.default_rng(11))
    with caplog.at_level(logging.DEBUG, logger="snakeop.control.projection"):
        res = pr.project(**prob)
    lo, hi = ref_box(prob["q"], prob["qd"], prob["q_prev"], prob["stiffness"], prob["damping"])
    assert res.source == "fallback" and res.status == "max_iter_reached"
    np.testing.assert_allclose(res.q_cmd, np.clip(prob["q_des"], lo, hi), atol=1e-12)
    assert pr.n_fallbacks == 1 and pr.events[-1]["kind"] == "fallback"
    assert any("fallback" in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize("failure", ["status", "nan", "raise"])
def test_fallback_on_injected_failures(failure, monkeypatch):
    # Inject through the public wrapper's solve(), which this mode calls.
    pr = CommandProjector(SPEC, config=dataclasses.replace(OSQP_ONLY, direct_bindings=False))
    prob = random_problem(np.random.default_rng(12))

    def fake_solve(raise_error=False):
        if failure == "raise":
            raise RuntimeError("injected")
        info = SimpleNamespace(status_val=3 if failure == "status" else 1, iter=5, prim_res=1.0, dual_res=1.0)
        return SimpleNamespace(x=np.full(N + NP, np.nan if failure == "nan" else 0.0), y=np.zeros(N + NP), info=info)

    monkeypatch.setattr(pr._solver, "solve", fake_solve)
    res = pr.project(**prob)
    lo, hi = ref_box(prob["q"], prob["qd"], prob["q_prev"], prob["stiffness"], prob["damping"])
    assert res.source == "fallback" and pr.n_fallbacks == 1
    assert res.status == {"status": "primal_infeasible", "nan": "solved", "raise": "error"}[failure]
    np.testing.assert_allclose(res.q_cmd, np.clip(prob["q_des"], lo, hi), atol=1e-12)
    monkeypatch.undo()
    assert pr.project(**prob).source == "osqp"  # the solver recovers on the next tick


def test_direct_bindings_and_wrapper_agree():
    rng = np.random.default_rng(13)
    direct = CommandProjector(SPEC, config=OSQP_ONLY)
    wrapped = CommandProjector(SPEC, config=dataclasses.replace(OSQP_ONLY, direct_bindings=False))
    assert direct._direct is not None and wrapped._direct is None
    for _ in range(6):
        prob = random_problem(rng, squeeze=ACTIVE)
        a, b = direct.project(**prob), wrapped.project(**prob)
        assert a.status == b.status and a.iterations == b.iterations
        np.testing.assert_array_equal(a.q_cmd, b.q_cmd)
        np.testing.assert_array_equal(a.duals, b.duals)


def test_nan_inputs_are_repaired_as_documented():
    pr = CommandProjector(SPEC)
    q_prev = np.linspace(-0.5, 0.5, N)
    base = dict(q=q_prev.copy(), qd=np.zeros(N), q_prev=q_prev, stiffness=np.full(N, 10.0),
                damping=np.full(N, 0.12))  # fmt: skip
    res = pr.project(q_des=np.full(N, np.nan), **base, w_est=float("nan"))
    np.testing.assert_allclose(res.q_cmd, q_prev)  # NaN q_des -> q_prev; NaN width -> no clearance
    assert res.repaired and res.half_width_m is None and pr.n_repaired == 1
    q_nan = np.full(N, np.nan)
    res = pr.project(q_des=q_prev + 1.0, **{**base, "q": q_nan})
    # NaN q -> q_prev, so the torque box is centred on q_prev: +-0.25 rad wide, inside the rate box.
    np.testing.assert_allclose(res.q_cmd, np.clip(q_prev + RATE, -LIM, LIM))
    res = pr.project(q_des=q_prev, **{**base, "q_prev": np.full(N, np.nan)})
    np.testing.assert_allclose(res.q_cmd, q_prev)  # NaN q_prev -> last command


# ---- property: always finite and inside the hard and torque bounds ------------------------
_WILD = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, 1e300, -1e300, 1e6, -1e6, 1e-300, np.nan, np.inf, -np.inf]),
    st.floats(-3.0, 3.0),
)
_ARR = hnp.arrays(np.float64, N, elements=_WILD)


def _effective(a, fallback, lo, hi):
    a = np.asarray(a, dtype=float)
    return np.clip(np.where(np.isfinite(a), a, fallback), lo, hi)


@pytest.mark.parametrize("cfg", [ProjectionConfig(), OSQP_ONLY], ids=["shortcut", "osqp"])
@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(q_des=_ARR, q=_ARR, qd=_ARR, q_prev=_ARR, k=_ARR, c=_ARR,
       w_est=st.one_of(st.none(), _WILD, st.floats(0.0, 0.5)))  # fmt: skip
def test_output_always_finite_and_bounded(cfg, q_des, q, qd, q_prev, k, c, w_est):
    pr = CommandProjector(SPEC, config=cfg)
    res = pr.project(q_des=q_des, q=q, qd=qd, q_prev=q_prev, stiffness=k, damping=c, w_est=w_est)
    x = res.q_cmd
    assert x.shape == (N,) and np.all(np.isfinite(x))
    assert np.all(np.abs(x) <= LIM)
    # Documented repairs (fresh projector: no last command yet).
    qp = _effective(q_prev, np.where(np.isfinite(q), q, 0.0), -LIM, LIM)
    assert np.all(np.abs(x - qp) <= RATE * (1 + 1e-12) + 1e-12)
    qe = _effective(q, qp, -1e3, 1e3)
    qde = _effective(qd, 0.0, -1e6, 1e6)
    ke = _effective(k, SPEC.actuator.stiffness_nm_per_rad, 0.0, 1e6)
    ce = _effective(c, SPEC.actuator.damping_nms_per_rad, -1e6, 1e6)
    h_lo, h_hi = np.maximum(-LIM, qp - RATE), np.minimum(LIM, qp + RATE)
    for i in np.flatnonzero(ke > 1e-9):
        t_lo = qe[i] + (ce[i] * qde[i] - TAU) / ke[i]
        t_hi = qe[i] + (ce[i] * qde[i] + TAU) / ke[i]
        tol = 1e-9 * (1.0 + abs(qe[i]) + abs(ce[i] * qde[i] / ke[i]))
        if t_lo <= h_hi[i] and t_hi >= h_lo[i]:
            assert t_lo - tol <= x[i] <= t_hi + tol
            tau = ke[i] * (x[i] - qe[i]) - ce[i] * qde[i]
            assert abs(tau) <= TAU + ke[i] * tol
        else:
            assert x[i] == (h_hi[i] if t_lo > h_hi[i] else h_lo[i])
