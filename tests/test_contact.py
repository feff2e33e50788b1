"""Smooth contact models: analytic geometry, numpy ≡ CasADi, gradients, and MuJoCo."""

from __future__ import annotations

import math

import casadi as ca
import mujoco
import numpy as np
import pytest

from snakeop.dynamics import contact as ct
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.core.spec import SnakeSpec

SPEC = SnakeSpec()
R = SPEC.radius_m
MU = 0.45
AN = SPEC.friction_anisotropy
G = ct.GRAVITY_M_S2


@pytest.fixture(scope="module")
def straight():
    return build_scene(SceneParams(fixture="straight", clearance=1.4), SPEC)


@pytest.fixture(scope="module")
def elbow():
    return build_scene(SceneParams(fixture="elbow", clearance=1.4, bend_radius_m=0.5), SPEC)


def _elbow_points(scene, rng, n, near_m=None):
    """Points in the bend with their analytic clearance to the arc walls."""
    hw = 0.5 * scene.width_m
    Rb = scene.params.bend_radius_m
    centre = np.array([SPEC.body_length_m + 0.06, Rb])  # the entry straight ends at x = s_head0
    th = rng.uniform(0.05, 0.5 * math.pi - 0.05, n)
    lo, hi = Rb - hw + R, Rb + hw - R
    if near_m is not None:  # within near_m of a wall contact
        side = rng.random(n) < 0.5
        rho = np.where(side, lo + rng.uniform(-near_m, near_m, n), hi + rng.uniform(-near_m, near_m, n))
    else:
        rho = rng.uniform(lo - 0.002, hi + 0.002, n)
    P = centre + np.c_[rho * np.sin(th), -rho * np.cos(th)]
    ref = np.minimum(Rb + hw - rho, rho - (Rb - hw)) - R
    return P, ref


# ---------------------------------------------------------------------------------
# geometry
# ---------------------------------------------------------------------------------


def test_softplus_is_stable_and_exact():
    x = np.array([-800.0, -3.0, 0.0, 2.0, 800.0])
    w = 0.5
    ref = np.array([0.0, w * math.log1p(math.exp(-6.0)), w * math.log(2.0), 2.0 + w * math.log1p(math.exp(-4.0)), 800.0])
    np.testing.assert_allclose(ct.softplus(x, w), ref, rtol=1e-14, atol=1e-300)
    xs = ca.SX.sym("x")
    f = ca.Function("f", [xs], [ct.softplus(xs, w)])
    np.testing.assert_allclose([float(f(v)) for v in x], ref, rtol=1e-14, atol=1e-300)


def test_sdf_straight_channel_matches_analytic(straight):
    hw = 0.5 * straight.width_m
    rng = np.random.default_rng(0)
    P = np.c_[rng.uniform(0.2, 2.5, 300), rng.uniform(-hw + 0.002, hw - 0.002, 300)]
    d, n = ct.wall_sdf(P, straight.walls, radius=R)
    ref = hw - np.abs(P[:, 1]) - R
    near = np.abs(P[:, 1]) > 0.005  # off the centreline, where the two walls do not tie
    np.testing.assert_allclose(d[near], ref[near], atol=1e-6)
    assert np.abs(d - ref).max() < 0.37 * 3e-4 + 1e-6  # the blend bound at a tie
    np.testing.assert_allclose(n[near], np.c_[np.zeros(near.sum()), -np.sign(P[near, 1])], atol=1e-5)


def test_sdf_elbow_matches_arc_walls(elbow):
    rng = np.random.default_rng(1)
    P, ref = _elbow_points(elbow, rng, 300, near_m=0.003)
    d, n = ct.wall_sdf(P, elbow.walls, radius=R)
    # polygonal arcs (48 chords per quarter) sit ≤ R(1 − cos(π/192)) ≈ 7e-5 m off the arc
    np.testing.assert_allclose(d, ref, atol=1.2e-4)
    Rb = elbow.params.bend_radius_m
    rel = P - np.array([SPEC.body_length_m + 0.06, Rb])
    rho = np.linalg.norm(rel, axis=1, keepdims=True)
    expect = np.where(rho > Rb, -rel / rho, rel / rho)  # outer wall pushes inwards, inner outwards
    assert np.abs(n - expect).max() < 0.05  # chord normals differ by ≤ π/96 rad from radial


def test_select_walls_keeps_the_answer(elbow):
    rng = np.random.default_rng(2)
    P, _ = _elbow_points(elbow, rng, 20)
    P = P[0] + rng.normal(0, 0.02, (5, 2))  # a cluster
    sub = ct.select_walls(elbow.walls, P, margin_m=0.05)
    assert 1 <= len(sub) < len(elbow.walls)
    np.testing.assert_allclose(ct.wall_sdf(P, sub, radius=R)[0], ct.wall_sdf(P, elbow.walls, radius=R)[0], atol=1e-12)


# ---------------------------------------------------------------------------------
# numpy ≡ casadi, and gradients
# ---------------------------------------------------------------------------------


def _casadi_models(walls, symbolic_walls: bool):
    P, V = ca.SX.sym("P", 4, 2), ca.SX.sym("V", 4, 2)
    th = ca.SX.sym("th", 4)
    W = ca.SX.sym("W", walls.shape[0], 5) if symbolic_walls else walls
    d, n = ct.wall_sdf(P, W, radius=R)
    F, fn, _ = ct.wall_force(P, V, W, radius=R, mu_wall=0.56)
    Fg = ct.ground_friction(V, th, 1.2, mu=MU, anisotropy=AN)
    Fc = ct.ground_friction(V, th, 1.2, mu=MU, anisotropy=AN, law="componentwise")
    ins = [P, V, th] + ([W] if symbolic_walls else [])
    outs = [d, n, F, fn, Fg, Fc]
    jac = [ca.jacobian(ca.vec(o), ca.vertcat(ca.vec(P), ca.vec(V), th)) for o in (d, F, Fg, Fc)]
    return ca.Function("m", ins, outs + jac)


def _numpy_models(walls, P, V, th):
    d, n = ct.wall_sdf(P, walls, radius=R)
    F, fn, _ = ct.wall_force(P, V, walls, radius=R, mu_wall=0.56)
    Fg = ct.ground_friction(V, th, 1.2, mu=MU, anisotropy=AN)
    Fc = ct.ground_friction(V, th, 1.2, mu=MU, anisotropy=AN, law="componentwise")
    return d, n, F, fn, Fg, Fc


@pytest.mark.parametrize("symbolic_walls", [False, True])
def test_numpy_equals_casadi_and_gradients_match_finite_differences(elbow, symbolic_walls):
    rng = np.random.default_rng(3)
    walls = ct.select_walls(elbow.walls, _elbow_points(elbow, rng, 1)[0], margin_m=0.15)
    f = _casadi_models(walls, symbolic_walls)
    for _ in range(4):
        P, _ = _elbow_points(elbow, rng, 4, near_m=0.002)  # some points in contact, some not
        V = rng.normal(0, 0.05, (4, 2))
        th = rng.uniform(-math.pi, math.pi, 4)
        args = [P, V, th] + ([walls] if symbolic_walls else [])
        out = [np.array(o) for o in f(*args)]
        ref = _numpy_models(walls, P, V, th)
        for o, r_ in zip(out[:6], ref):
            np.testing.assert_allclose(o.reshape(np.shape(r_)), r_, rtol=1e-12, atol=1e-12)
        # central differences of the numpy version against the CasADi jacobians
        x0 = np.concatenate([P.ravel(order="F"), V.ravel(order="F"), th])
        h = 1e-7

        def unpack(x):
            return x[:8].reshape(4, 2, order="F"), x[8:16].reshape(4, 2, order="F"), x[16:]

        for k, idx in enumerate((0, 2, 4, 5)):
            J = out[6 + k]
            Jfd = np.zeros_like(J)
            for j in range(x0.size):
                e = np.zeros_like(x0)
                e[j] = h
                hi = _numpy_models(walls, *unpack(x0 + e))[idx]
                lo = _numpy_models(walls, *unpack(x0 - e))[idx]
                Jfd[:, j] = (np.asarray(hi).ravel(order="F") - np.asarray(lo).ravel(order="F")) / (2 * h)
            scale = max(1.0, np.abs(J).max())
            np.testing.assert_allclose(J, Jfd, atol=2e-5 * scale, rtol=0)


# ---------------------------------------------------------------------------------
# friction laws
# ---------------------------------------------------------------------------------


@pytest.mark.parametrize("law", ct.FRICTION_LAWS)
def test_ground_friction_limits_and_dissipation(law):
    N = 2.0
    th = 0.7
    t, n = np.array([math.cos(th), math.sin(th)]), np.array([-math.sin(th), math.cos(th)])
    for v, mu_expect in ((0.3 * t, MU / AN), (-0.3 * n, MU)):
        F = ct.ground_friction(v, th, N, mu=MU, anisotropy=AN, eps_m_s=1e-4, law=law)
        np.testing.assert_allclose(F, -mu_expect * N * v / np.linalg.norm(v), rtol=1e-6)
    rng = np.random.default_rng(4)
    V = rng.normal(0, 0.2, (50, 2))
    F = ct.ground_friction(V, th, N, mu=MU, anisotropy=AN, eps_m_s=1e-6, law=law)
    assert np.all(np.sum(F * V, axis=1) < 0)  # always dissipative
    ft, fn = F @ t, F @ n
    if law == "elliptic":  # on the friction ellipse
        np.testing.assert_allclose((ft / (MU / AN)) ** 2 + (fn / MU) ** 2, N ** 2, rtol=1e-6)
    np.testing.assert_allclose(ct.ground_friction(np.zeros(2), th, N, mu=MU, anisotropy=AN, law=law), 0.0)


def _capsule_on_floor(psi: float):
    ell = SPEC.link_length_m
    xml = f"""<mujoco><option timestep="{SPEC.physics_dt_s}" cone="elliptic" integrator="implicitfast"/>
<worldbody><geom name="floor" type="plane" size="0 0 0.05" friction="{MU} 0.005 0.0001" priority="1"/>
<body name="link" pos="0 0 {R}">
<joint name="x" type="slide" axis="1 0 0"/><joint name="y" type="slide" axis="0 1 0"/>
<joint name="z" type="slide" axis="0 0 1"/>
<geom name="capsule" type="capsule" fromto="0 0 0 {-ell * math.cos(psi)} {-ell * math.sin(psi)} 0" size="{R}"
      mass="{SPEC.link_mass_kg}" friction="0.1 0.005 0.0001"/></body></worldbody>
<actuator><velocity joint="x" kv="300"/><velocity joint="y" kv="300"/></actuator>
<contact><pair geom1="floor" geom2="capsule" condim="3" friction="{MU / AN} {MU} 0.0001 0.0001 0.0001"
      solref="{SPEC.contact_timeconst_s} {SPEC.contact_dampratio}"/></contact></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    return m, mujoco.MjData(m)


PSI = 0.4
_T = np.array([math.cos(PSI), math.sin(PSI)])
_N = np.array([-math.sin(PSI), math.cos(PSI)])


@pytest.fixture(scope="module")
def capsule():
    m, d = _capsule_on_floor(PSI)
    for _ in range(1500):
        mujoco.mj_step(m, d)
    return m, d, float(d.qpos[2])


@pytest.mark.parametrize("direction,speed", [("along", 0.1), ("along", 0.3), ("across", 0.1), ("across", 0.3)])
@pytest.mark.parametrize("law", ct.FRICTION_LAWS)
def test_ground_friction_matches_mujoco_instantaneous(capsule, direction, speed, law):
    """At a resting contact given a slip velocity, MuJoCo's friction ÷ its normal force."""
    m, d, z_eq = capsule
    v = speed * (_T if direction == "along" else _N)
    d.qpos[:] = [0.0, 0.0, z_eq]
    d.qvel[:] = [v[0], v[1], 0.0]
    d.ctrl[:] = v  # the velocity servos exert nothing at their target
    mujoco.mj_forward(m, d)
    assert d.ncon == 2 and abs(d.qfrc_actuator).max() < 1e-12
    N = float(d.qfrc_constraint[2])
    F_mj = d.qfrc_constraint[:2]
    F = ct.ground_friction(v, PSI, N, mu=MU, anisotropy=AN, eps_m_s=5e-3, law=law)
    assert np.linalg.norm(F - F_mj) <= 0.05 * np.linalg.norm(F_mj)


def test_ground_friction_oblique_slip_follows_the_elliptic_law(capsule):
    m, d, z_eq = capsule
    for w in ((1.0, 1.0), (1.0, 3.0)):
        vb = np.array(w) / np.linalg.norm(w) * 0.3
        v = vb[0] * _T + vb[1] * _N
        d.qpos[:] = [0.0, 0.0, z_eq]
        d.qvel[:] = [v[0], v[1], 0.0]
        d.ctrl[:] = v  # the velocity servos exert nothing at their target
        mujoco.mj_forward(m, d)
        N, F_mj = float(d.qfrc_constraint[2]), d.qfrc_constraint[:2].copy()
        Fe = ct.ground_friction(v, PSI, N, mu=MU, anisotropy=AN, law="elliptic")
        Fc = ct.ground_friction(v, PSI, N, mu=MU, anisotropy=AN, law="componentwise")
        assert np.linalg.norm(Fe - F_mj) <= 0.05 * np.linalg.norm(F_mj)
        assert np.linalg.norm(Fc - F_mj) > 0.05 * np.linalg.norm(F_mj)  # why elliptic is the default


@pytest.mark.parametrize("direction", ["along", "across"])
def test_ground_friction_matches_mujoco_sliding_average(direction):
    """Servo-driven steady sliding: the time-mean friction is μ_i · weight.

    (MuJoCo's sliding contact chatters vertically, with the normal force peaking at
    several weights; its time mean is the weight, so N = m g in the smooth model is right.)
    """
    m, d = _capsule_on_floor(PSI)
    v = 0.1 * (_T if direction == "along" else _N)
    d.ctrl[:] = v
    F, V = [], []
    for i in range(1600):
        mujoco.mj_step(m, d)
        if i >= 400:
            F.append(d.qfrc_constraint[:2].copy())
            V.append(d.qvel[:2].copy())
    F_mean, V_mean = np.mean(F, axis=0), np.mean(V, axis=0)
    ref = ct.ground_friction(V_mean, PSI, SPEC.link_mass_kg * G, mu=MU, anisotropy=AN, eps_m_s=5e-3)
    assert np.linalg.norm(F_mean - ref) <= 0.05 * np.linalg.norm(ref)


# ---------------------------------------------------------------------------------
# walls
# ---------------------------------------------------------------------------------


def test_identify_wall_contact_recovers_mujoco_soft_contact_law():
    fit = ct.identify_wall_contact(SPEC)
    m, tc, dr = SPEC.link_mass_kg, SPEC.contact_timeconst_s, SPEC.contact_dampratio
    # MuJoCo: f = m_eff·d·(b δ̇ + k d δ), k = 1/(d_max² tc² dr²), b = 2/(d_max tc), d → d_max
    assert fit.stiffness_n_per_m == pytest.approx(m / (tc * tc * dr * dr), rel=0.05)
    assert fit.damping_ns_per_m == pytest.approx(2 * m / tc, rel=0.05)
    assert fit.rms_residual_n < 0.01 * fit.max_force_n
    heavier = ct.identify_wall_contact(SPEC, mass_kg=2 * m)
    assert heavier.stiffness_n_per_m == pytest.approx(2 * fit.stiffness_n_per_m, rel=0.02)


def test_wall_force_with_fitted_law_reproduces_mujoco_press():
    fit = ct.identify_wall_contact(SPEC)
    m, d = ct._press_model(SPEC, SPEC.link_mass_kg, 0.45)
    wall = np.array([[0.0, -0.01, 0.0, 0.5, 0.01]])  # the press model's wall, face at y = 0
    for depth, speed in ((0.0015, 0.02), (0.0025, 0.05), (0.002, 0.0)):
        d.qpos[0], d.qvel[0] = R - depth, -speed
        mujoco.mj_forward(m, d)
        F, fn, clr = ct.wall_force(np.array([[0.0, R - depth]]), np.array([[0.0, -speed]]), wall,
                                   radius=R, mu_wall=0.45, params=fit.params)
        assert clr[0] == pytest.approx(-depth, abs=1e-6)
        assert fn[0] == pytest.approx(d.qfrc_constraint[0], rel=0.05)
        np.testing.assert_allclose(F[0], [0.0, fn[0]], atol=1e-9)


def test_wall_force_direction_friction_and_release(straight):
    hw = 0.5 * straight.width_m
    p = np.array([[1.0, hw - R + 0.002], [1.0, -(hw - R + 0.002)], [1.0, 0.0]])  # left, right in contact; centre free
    v = np.array([[0.2, 0.0], [0.2, 0.0], [0.2, 0.0]])
    F, fn, clr = ct.wall_force(p, v, straight.walls, radius=R, mu_wall=0.56)
    np.testing.assert_allclose(clr[:2], -0.002, atol=1e-6)
    assert fn[0] > 1.0 and fn[1] > 1.0 and fn[2] < 1e-12 * fn[0]
    assert F[0, 1] < 0 < F[1, 1]  # pushed back into the channel
    np.testing.assert_allclose(F[:2, 0], -0.56 * fn[:2], rtol=1e-3)  # liner friction opposes the slip
    # a contact separating fast never pulls
    F2, fn2, _ = ct.wall_force(p[:1], np.array([[0.0, -5.0]]), straight.walls, radius=R, mu_wall=0.56)
    assert fn2[0] >= 0.0 and fn2[0] < 0.05


# ---------------------------------------------------------------------------------
# the whole snake
# ---------------------------------------------------------------------------------


def test_snake_contact_tau_sliding_straight_snake():
    n = 3 + SPEC.n_joints
    q = np.zeros(n)
    q[2] = 0.3
    W = SPEC.total_mass_kg * G
    for vel, mu_eff in (((math.cos(0.3), math.sin(0.3)), MU / AN), ((-math.sin(0.3), math.cos(0.3)), MU)):
        v = np.zeros(n)
        v[:2] = 0.2 * np.array(vel)
        tau = ct.snake_contact_tau(q, v, SPEC, mu_floor=MU, eps_m_s=1e-5)
        np.testing.assert_allclose(tau[:2], -mu_eff * W * np.array(vel), rtol=1e-6)
    # numpy ≡ casadi, with walls
    rng = np.random.default_rng(5)
    scene = build_scene(SceneParams(fixture="straight", clearance=1.1), SPEC)
    q = np.zeros(n)
    q[0], q[1] = 1.3, 0.004
    q[3:] = rng.normal(0, 0.05, SPEC.n_joints)
    v = rng.normal(0, 0.1, n)
    qs, vs = ca.SX.sym("q", n), ca.SX.sym("v", n)
    f = ca.Function("t", [qs, vs], [ct.snake_contact_tau(qs, vs, SPEC, mu_floor=MU, walls=scene.walls)])
    ref = ct.snake_contact_tau(q, v, SPEC, mu_floor=MU, walls=scene.walls)
    np.testing.assert_allclose(np.array(f(q, v)).ravel(), ref, rtol=1e-10, atol=1e-10)


def test_bad_parameters_raise():
    with pytest.raises(ValueError, match="stiffness_n_per_m"):
        ct.WallContactParams(stiffness_n_per_m=-1.0)
    with pytest.raises(ValueError, match="anisotropy"):
        ct.ground_friction(np.zeros(2), 0.0, 1.0, mu=0.4, anisotropy=0.5)
    with pytest.raises(ValueError, match="law"):
        ct.ground_friction(np.zeros(2), 0.0, 1.0, mu=0.4, anisotropy=3.0, law="pyramid")
    with pytest.raises(ValueError, match="walls is empty"):
        ct.wall_sdf(np.zeros((1, 2)), np.zeros((0, 5)), radius=R)
    with pytest.raises(ValueError, match="speeds_m_s"):
        ct.identify_wall_contact(SPEC, speeds_m_s=(0.1,))


def test_contact_effective_mass():
    n = 3 + SPEC.n_joints
    q = np.zeros(n)
    q[2] = 0.9
    axis = (math.cos(0.9), math.sin(0.9))
    # an axial push on a straight snake moves it as one rigid body
    for link in (0, 7, 15):
        m_ax = ct.contact_effective_mass(q, (link, -0.03, 0.0), axis, SPEC)
        assert m_ax == pytest.approx(SPEC.total_mass_kg, rel=1e-12)
        m_lat = ct.contact_effective_mass(q, (link, -0.04, 0.0), (-axis[1], axis[0]), SPEC)
        assert 0.0 < m_lat < SPEC.total_mass_kg
    with pytest.raises(ValueError, match="direction"):
        ct.contact_effective_mass(q, (0, 0.0, 0.0), (0.0, 0.0), SPEC)


def test_wall_params_from_dict_rejects_unknown_keys():
    p = ct.WallContactParams.from_dict({"stiffness_n_per_m": 9000.0})
    assert p.stiffness_n_per_m == 9000.0 and p.damping_ns_per_m == ct.WallContactParams().damping_ns_per_m
    with pytest.raises(ValueError, match="stiffnes"):
        ct.WallContactParams.from_dict({"stiffnes": 1.0})


def _model_gait_speed(law: str, t_end: float = 3.0) -> float:
    """Open-floor default gait under the smooth model (servo PD + floor friction), m/s over 1..t_end s."""
    from scipy.integrate import solve_ivp

    from snakeop.dynamics import casadi_dynamics as cd

    n, g, act = 3 + SPEC.n_joints, SPEC.gait, SPEC.actuator
    qs, vs = ca.SX.sym("q", n), ca.SX.sym("v", n)
    rhs_fn = ca.Function("c", [qs, vs], [ct.snake_contact_tau(qs, vs, SPEC, mu_floor=MU, eps_m_s=0.01, law=law)
                                         - cd.rnea(qs, vs, ca.SX.zeros(n), SPEC), cd.mass_matrix(qs, SPEC)])
    lags = np.arange(SPEC.n_joints) * g.phase_lag_rad

    def rhs(t, x):
        q, v = x[:n], x[n:]
        tau = np.zeros(n)
        target = g.amplitude_rad * np.sin(g.omega_rad_s * t + lags)
        tau[3:] = np.clip(act.stiffness_nm_per_rad * (target - q[3:]) - act.damping_nms_per_rad * v[3:],
                          -act.peak_torque_nm, act.peak_torque_nm)
        f, M = rhs_fn(q, v)
        return np.r_[v, np.linalg.solve(np.array(M), tau + np.array(f).ravel())]

    sol = solve_ivp(rhs, (0.0, t_end), np.zeros(2 * n), method="LSODA", rtol=1e-6, atol=1e-8, t_eval=[1.0, t_end])
    return float(sol.y[0, 1] - sol.y[0, 0]) / (t_end - 1.0)


def _rig_gait_speed(t_end: float = 3.0) -> float:
    scene = build_scene(SceneParams(walls=False, friction=MU), SPEC)
    m = scene.compile()
    d = mujoco.MjData(m)
    g = SPEC.gait
    lags = np.arange(SPEC.n_joints) * g.phase_lag_rad
    x1 = None
    while d.time < t_end:
        d.ctrl[:] = g.amplitude_rad * np.sin(g.omega_rad_s * d.time + lags)
        mujoco.mj_step(m, d)
        if x1 is None and d.time >= 1.0:
            x1 = float(d.qpos[0])
    return (float(d.qpos[0]) - x1) / (t_end - 1.0)


@pytest.mark.slow
def test_open_floor_gait_speed_model_vs_rig():
    """The default gait on open floor: smooth model (N = m g per link) vs the MuJoCo rig.

    Measured (CPU, this spec): rig 0.26 m/s, elliptic model 0.21 m/s, componentwise 0.10 m/s.
    The rig's floor contacts chatter (its sliding contacts lift: ~2/3 of steps have no floor
    contact, normal-force peaks ~4 weights), which redistributes the weight along the body;
    a 30 % band records today's agreement and flags any drift of the rig or the model.
    """
    rig = _rig_gait_speed()
    ell = _model_gait_speed("elliptic")
    comp = _model_gait_speed("componentwise")
    assert rig > 0.05 and ell > 0.05  # both move head first
    assert abs(ell - rig) <= 0.3 * rig
    assert abs(ell - rig) < abs(comp - rig)
