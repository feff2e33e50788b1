"""CasADi/numpy planar dynamics against Pinocchio's rnea, crba, aba and frame kinematics."""

from __future__ import annotations

import math
import shutil

import casadi as ca
import numpy as np
import pinocchio as pin
import pytest

from snakeop.dynamics import casadi_dynamics as cd
from snakeop.dynamics.pinocchio_model import build_pinocchio_model
from snakeop.core.spec import SnakeSpec

TOL = 1e-9


@pytest.fixture(scope="module")
def spec():
    return SnakeSpec()


@pytest.fixture(scope="module")
def pinm(spec):
    model, frames = build_pinocchio_model(spec)
    return model, model.createData(), frames


def _states(n, count=6, seed=0):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        q = rng.uniform(-1.2, 1.2, n)
        q[:2] = rng.uniform(-3, 3, 2)
        q[2] = rng.uniform(-math.pi, math.pi)
        yield q, rng.uniform(-3, 3, n), rng.normal(0, 5, n)


def _sym(M):
    return np.triu(M) + np.triu(M, 1).T


def test_rnea_mass_matrix_forward_dynamics_match_pinocchio(spec, pinm):
    model, data, _ = pinm
    f, Mf, fd = cd.rnea_fn(spec), cd.mass_matrix_fn(spec), cd.forward_dynamics_fn(spec)
    bf = cd.bias_fn(spec)
    for q, v, a in _states(model.nv):
        tau = pin.rnea(model, data, q, v, a)
        scale = max(1.0, np.abs(tau).max())
        np.testing.assert_allclose(np.array(f(q, v, a)).ravel(), tau, atol=TOL * scale, rtol=0)
        np.testing.assert_allclose(cd.rnea(q, v, a, spec), tau, atol=TOL * scale, rtol=0)
        np.testing.assert_allclose(np.array(bf(q, v)).ravel(), pin.rnea(model, data, q, v, 0 * a),
                                   atol=TOL * scale, rtol=0)
        M = _sym(pin.crba(model, data, q))
        np.testing.assert_allclose(np.array(Mf(q)), M, atol=TOL, rtol=0)
        np.testing.assert_allclose(cd.mass_matrix(q, spec), M, atol=TOL, rtol=0)
        a_pin = pin.aba(model, data, q, v, tau)
        np.testing.assert_allclose(np.array(fd(q, v, tau)).ravel(), a_pin, atol=TOL * max(1, np.abs(a).max()), rtol=0)


def test_mass_matrix_is_the_jacobian_of_rnea_in_a(spec):
    q, v, a = (ca.SX.sym(n, 3 + spec.n_joints) for n in "qva")
    J = ca.Function("J", [q, v], [ca.jacobian(cd.rnea(q, v, a, spec), a)])
    for qn, vn, _ in _states(3 + spec.n_joints, 3, seed=4):
        np.testing.assert_allclose(np.array(J(qn, vn)), np.array(cd.mass_matrix_fn(spec)(qn)), atol=1e-12)


def test_kinematics_match_pinocchio_frames(spec, pinm):
    model, data, frames = pinm
    fk = cd.planar_fk(spec)
    names = list(frames.strip) + ["head_tip"]
    fids = [frames.strip[n] for n in names[:-1]] + [frames.head_tip]
    pts = []
    for fid in fids:
        fr = model.frames[fid]
        link = list(frames.link_joint).index(fr.parentJoint)
        pts.append((link, fr.placement.translation[0], fr.placement.translation[1]))
    pv = cd.point_velocity(spec, pts)
    pf = cd.point_force_fn(spec, pts)
    rng = np.random.default_rng(7)
    for q, v, _ in _states(model.nv, 4, seed=3):
        pin.forwardKinematics(model, data, q, v)
        pin.updateFramePlacements(model, data)
        pin.computeJointJacobians(model, data, q)
        F = np.array(fk(q))
        assert F.shape == (spec.n_links, 3)
        for k in range(spec.n_links):
            oMf = data.oMf[frames.link[k]]
            np.testing.assert_allclose(F[k, :2], oMf.translation[:2], atol=TOL)
            th = math.atan2(oMf.rotation[1, 0], oMf.rotation[0, 0])
            assert abs(math.remainder(F[k, 2] - th, 2 * math.pi)) < TOL
        P, V = (np.array(x) for x in pv(q, v))
        Pn, Vn = cd.point_states(q, v, pts, spec)
        Fw = rng.normal(size=(len(pts), 2))
        tau_ref = np.zeros(model.nv)
        for i, fid in enumerate(fids):
            np.testing.assert_allclose(P[i], data.oMf[fid].translation[:2], atol=TOL)
            vel = pin.getFrameVelocity(model, data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED).linear
            np.testing.assert_allclose(V[i], vel[:2], atol=TOL)
            J = pin.getFrameJacobian(model, data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
            tau_ref += J[:2].T @ Fw[i]
        np.testing.assert_allclose(Pn, P, atol=1e-14)
        np.testing.assert_allclose(Vn, V, atol=1e-13)
        np.testing.assert_allclose(np.array(pf(q, Fw)).ravel(), tau_ref, atol=TOL)


def test_numpy_path_is_batched(spec):
    n = 3 + spec.n_joints
    rng = np.random.default_rng(2)
    Q, V, A = rng.uniform(-1, 1, (3, 4, n)), rng.uniform(-1, 1, (3, 4, n)), rng.normal(size=(3, 4, n))
    T, M = cd.rnea(Q, V, A, spec), cd.mass_matrix(Q, spec)
    assert T.shape == (3, 4, n) and M.shape == (3, 4, n, n)
    pts = cd.capsule_points(spec, per_link=3)
    P, W = cd.point_states(Q, V, pts, spec)
    assert P.shape == (3, 4, len(pts), 2)
    for i, j in [(0, 0), (2, 3)]:
        np.testing.assert_allclose(T[i, j], np.array(cd.rnea_fn(spec)(Q[i, j], V[i, j], A[i, j])).ravel(), atol=1e-12)
        np.testing.assert_allclose(M[i, j], np.array(cd.mass_matrix_fn(spec)(Q[i, j])), atol=1e-12)
        Pc, Wc = cd.point_velocity(spec, pts)(Q[i, j], V[i, j])
        np.testing.assert_allclose(P[i, j], np.array(Pc), atol=1e-13)
        np.testing.assert_allclose(W[i, j], np.array(Wc), atol=1e-13)


def test_point_velocity_is_the_time_derivative_of_position(spec):
    n = 3 + spec.n_joints
    rng = np.random.default_rng(5)
    q, v = rng.uniform(-1, 1, n), rng.uniform(-1, 1, n)
    pts = cd.capsule_points(spec, per_link=2) + ((5, -0.03, 0.027),)
    h = 1e-6
    Pp, _ = cd.point_states(q + h * v, v, pts, spec)
    Pm, _ = cd.point_states(q - h * v, v, pts, spec)
    _, V = cd.point_states(q, v, pts, spec)
    np.testing.assert_allclose(V, (Pp - Pm) / (2 * h), atol=1e-8)


def test_functions_are_cached_per_spec(spec):
    assert cd.rnea_fn(spec) is cd.rnea_fn(SnakeSpec())
    other = SnakeSpec(link_mass_kg=0.4)
    assert cd.rnea_fn(other) is not cd.rnea_fn(spec)
    assert cd.spec_hash(other) != cd.spec_hash(spec)
    M = np.array(cd.mass_matrix_fn(other)(np.zeros(3 + other.n_joints)))
    assert M[0, 0] == pytest.approx(other.total_mass_kg)


def test_bad_inputs_raise(spec):
    with pytest.raises(ValueError, match="q must have"):
        cd.rnea(np.zeros(5), np.zeros(18), np.zeros(18), spec)
    with pytest.raises(ValueError, match="link index"):
        cd.point_states(np.zeros(18), np.zeros(18), [(16, 0.0, 0.0)], spec)
    with pytest.raises(ValueError, match="per_link"):
        cd.capsule_points(spec, per_link=0)


@pytest.mark.skipif(shutil.which("gcc") is None, reason="no C compiler")
def test_codegen_matches_sx(spec, tmp_path):
    f = cd.rnea_fn(spec)
    ext = cd.compile_function(f, key=cd.spec_hash(spec), cache_dir=tmp_path, flags=("-O1",))
    again = cd.compile_function(f, key=cd.spec_hash(spec), cache_dir=tmp_path, flags=("-O1",))
    assert len(list(tmp_path.glob("*.so"))) == 1  # the second call reused the cached build
    for q, v, a in _states(3 + spec.n_joints, 2, seed=9):
        ref = np.array(f(q, v, a)).ravel()
        np.testing.assert_allclose(np.array(ext(q, v, a)).ravel(), ref, atol=1e-12)
        np.testing.assert_allclose(np.array(again(q, v, a)).ravel(), ref, atol=1e-12)


def test_generalized_force_matches_jacobian_transpose(spec):
    n = 3 + spec.n_joints
    rng = np.random.default_rng(11)
    pts = cd.capsule_points(spec, per_link=2) + ((3, -0.04, 0.03),)
    pf = cd.point_force_fn(spec, pts)
    Q, F = rng.uniform(-1, 1, (3, n)), rng.normal(size=(3, len(pts), 2))
    T = cd.generalized_force(Q, pts, F, spec)
    for i in range(3):
        np.testing.assert_allclose(T[i], np.array(pf(Q[i], F[i])).ravel(), atol=1e-12)
    q, Fs = ca.SX.sym("q", n), ca.SX.sym("F", len(pts), 2)
    g = ca.Function("g", [q, Fs], [cd.generalized_force(q, pts, Fs, spec)])
    np.testing.assert_allclose(np.array(g(Q[0], F[0])).ravel(), T[0], atol=1e-12)
