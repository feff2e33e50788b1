"""Floquet multipliers (finite differences on exact references and on MuJoCo), incremental gain."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import solve_ivp

from snakeop.analysis.stability import (
    RigPeriodMap,
    empirical_incremental_gain,
    finite_difference_jacobian,
    floquet_from_jacobian,
    floquet_multipliers,
    incremental_gain_bound,
    operator_lipschitz_estimate,
    parse_reduced,
)
from snakeop.control.fixed import fixed_open_space, OpenLoopSerpenoid
from snakeop.dynamics.scene import SceneParams
from snakeop.core.spec import SnakeSpec
from snakeop.serpenoid.corrected import sample_field


def _rk4_map(f, T: float, n_steps: int):
    """Period map of x' = f(t, x) over [0, T] by classical RK4 (its own integrator)."""
    h = T / n_steps

    def P(x0: np.ndarray) -> np.ndarray:
        x = np.array(x0, dtype=float)
        t = 0.0
        for _ in range(n_steps):
            k1 = f(t, x)
            k2 = f(t + h / 2, x + h / 2 * k1)
            k3 = f(t + h / 2, x + h / 2 * k2)
            k4 = f(t + h, x + h * k3)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            t += h
        return x

    return P


# ---- the finite-difference machinery against exact monodromy matrices ---------------------
def test_fd_jacobian_of_linear_flow_is_expm():
    A = np.array([[0.0, 1.0, 0.0], [-4.0, -0.3, 0.5], [0.0, 0.2, -1.0]])
    T = 2.0
    P = _rk4_map(lambda t, x: A @ x, T, 2000)
    J = finite_difference_jacobian(P, np.array([0.3, -0.2, 0.1]), 1e-4)
    M = scipy.linalg.expm(A * T)
    np.testing.assert_allclose(J, M, atol=1e-9)
    fl = floquet_from_jacobian(J)
    lam_exact = np.exp(np.linalg.eigvals(A) * T)
    np.testing.assert_allclose(np.sort(np.abs(fl["multipliers"])), np.sort(np.abs(lam_exact)), rtol=1e-8)
    assert fl["max_abs_nonneutral"] == pytest.approx(np.abs(lam_exact).max(), rel=1e-8)


def test_fd_monodromy_of_damped_mathieu_matches_variational_equation_and_liouville():
    a, q, zeta = 1.3, 0.4, 0.05
    T = math.pi  # period of cos 2t

    def f(t, x):
        return np.array([x[1], -2 * zeta * x[1] - (a - 2 * q * math.cos(2 * t)) * x[0]])

    P = _rk4_map(f, T, 3000)
    J = finite_difference_jacobian(P, np.zeros(2), 1e-3)  # linear: any point, any step

    def var(t, y):  # the variational equation Phi' = A(t) Phi, integrated independently
        At = np.array([[0.0, 1.0], [-(a - 2 * q * math.cos(2 * t)), -2 * zeta]])
        return (At @ y.reshape(2, 2)).ravel()

    sol = solve_ivp(var, (0.0, T), np.eye(2).ravel(), rtol=1e-12, atol=1e-13, method="DOP853")
    M = sol.y[:, -1].reshape(2, 2)
    np.testing.assert_allclose(J, M, atol=1e-9)
    # Liouville: det M = exp(int tr A) = exp(-2 zeta T); product of the multipliers
    lam = floquet_from_jacobian(J)["multipliers"]
    assert abs(np.prod(lam)) == pytest.approx(math.exp(-2 * zeta * T), rel=1e-9)


def test_fd_jacobian_validates_eps():
    with pytest.raises(ValueError, match="eps"):
        finite_difference_jacobian(lambda x: x, np.zeros(2), 0.0)


def test_floquet_split_of_block_triangular_map():
    rng = np.random.default_rng(1)
    B = 0.4 * rng.normal(size=(3, 3))
    J = np.zeros((4, 4))
    J[1:, 1:] = B
    J[0, 0] = 1.0  # a symmetry coordinate: it maps to itself ...
    J[0, 1:] = rng.normal(size=3)  # ... and drifts with the others, which never see it
    fl = floquet_from_jacobian(J, [True, False, False, False])
    np.testing.assert_allclose(fl["neutral"], [1.0])
    assert fl["neutral_coupling"] == 0.0
    assert fl["max_abs_nonneutral"] == pytest.approx(np.abs(np.linalg.eigvals(B)).max(), rel=1e-12)
    with pytest.raises(ValueError, match="neutral"):
        floquet_from_jacobian(J, [True, False])


def test_parse_reduced():
    assert parse_reduced("auto", SceneParams()) == ("y", "heading", "shape", "body_velocity", "joint_velocity")
    assert parse_reduced("auto", SceneParams(walls=False)) == ("shape", "body_velocity", "joint_velocity")
    assert parse_reduced("shape+x", SceneParams()) == ("x", "shape")
    with pytest.raises(ValueError, match="unknown group"):
        parse_reduced("shape+pose", SceneParams())


# ---- MuJoCo --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def open_ground_map():
    # the open-space gait (the measured multipliers below are its own)
    return RigPeriodMap(SceneParams(walls=False, length_m=3.0), fixed_open_space, n_settle_cycles=8,
                        reduced="x+y+heading+shape+velocity")


def test_reduced_coordinates_round_trip_and_map_is_deterministic(open_ground_map):
    pm = open_ground_map
    x = pm.x_ref + np.linspace(-1e-3, 1e-3, pm.x_ref.size)
    pm._restore()
    pm._write(x)
    np.testing.assert_allclose(pm._reduce(), x, atol=1e-14)
    a, b = pm(pm.x_ref), pm(pm.x_ref)
    np.testing.assert_array_equal(a, b)


def test_open_ground_floquet_neutral_directions_and_eps_robustness(open_ground_map):
    pm = open_ground_map
    r1 = floquet_multipliers(eps=(1e-5, 1e-4), period_map=pm)
    r2 = floquet_multipliers(eps=(1e-4, 1e-3), period_map=pm)
    # converged orbit, controller state time-periodic on it
    assert r1.orbit_residual < 1e-5
    assert r1.supervisor_active_frac == 0.0 and r1.projection_active_frac == 0.0
    # x, y, heading are symmetries on open ground: unit multipliers, no feedback into the rest
    assert r1.neutral.sum() == 3
    np.testing.assert_allclose(np.abs(r1.neutral_multipliers), 1.0, atol=1e-3)
    assert r1.neutral_coupling < 1e-6
    # the orbit is stable, and its multipliers do not depend on the step (10x)
    assert r1.max_abs_nonneutral < 1.0
    assert abs(r1.max_abs_nonneutral - r2.max_abs_nonneutral) <= 0.1 * r1.max_abs_nonneutral
    # the full spectrum is the union of the blocks
    full = np.sort(np.abs(r1.multipliers))
    blocks = np.sort(np.abs(np.concatenate([r1.nonneutral_multipliers, r1.neutral_multipliers])))
    np.testing.assert_allclose(full, blocks, atol=1e-4)  # the unit eigenvalue is defective (Jordan)


def test_straight_pipe_axial_translation_is_neutral():
    # a gait that fits the kappa = 1.8 pipe settles onto a periodic orbit
    pm = RigPeriodMap(SceneParams(clearance=1.8, length_m=3.0),
                      lambda: OpenLoopSerpenoid(amplitude_rad=0.2, phase_lag_rad=-1.2), n_settle_cycles=6,
                      reduced="x+y+heading+shape")
    assert pm.coordinates[:3] == ("x", "y", "heading")
    assert pm.neutral.tolist()[:3] == [True, False, False]
    r = floquet_multipliers(period_map=pm)
    np.testing.assert_allclose(np.abs(r.neutral_multipliers), 1.0, atol=1e-6)
    assert r.neutral_coupling < 1e-6
    assert r.orbit_residual < 1e-3


def test_rig_period_map_validates():
    with pytest.raises(ValueError, match="period_s"):
        RigPeriodMap(SceneParams(walls=False), fixed_open_space, n_settle_cycles=1, period_s=0.01)
    with pytest.raises(ValueError, match="n_settle_cycles"):
        RigPeriodMap(SceneParams(walls=False), fixed_open_space, n_settle_cycles=0)


# ---- incremental gain ---------------------------------------------------------------------
def test_incremental_gain_bound_formula():
    sp = SnakeSpec()
    grid = np.linspace(0.0, 1.0, 32)
    b = incremental_gain_bound(sp, s_grid=grid)
    # independent sampling matrix from sample_field on unit fields
    S = sample_field(np.eye(32), grid, np.asarray(sp.joint_s)).T
    np.testing.assert_allclose(S.sum(axis=1), 1.0)
    a_max = min(1.125, 0.5 + 0.45)  # sat limit 0.9 * 2.5 / 2 = 1.125 rad; A + max dA
    assert b.a_max_rad == pytest.approx(a_max)
    c = np.maximum(1.0, a_max * np.arange(15))
    assert b.gain == pytest.approx(np.linalg.svd(c[:, None] * S, compute_uv=False)[0], rel=1e-12)
    assert b.gain <= b.product_bound * (1 + 1e-12)


def test_empirical_gain_below_bound_and_bound_not_vacuous():
    e = empirical_incremental_gain(n_states=3, n_random=4, seed=3)
    assert e.max_ratio <= e.bound * (1 + 1e-5)
    assert e.max_local_gain <= e.bound * (1 + 1e-5)
    assert e.max_ratio >= 0.95 * e.bound  # the adversarial state nearly attains it
    e2 = empirical_incremental_gain(n_states=3, n_random=4, seed=3, adversarial=False)
    assert e2.max_ratio <= e.bound * (1 + 1e-5)
    assert e2.max_ratio > 0.05 * e.bound


def test_large_signal_bound_from_rate_limits():
    from snakeop.core.bounds import CorrectionBounds
    from snakeop.serpenoid import CorrectedGait, SerpenoidParams

    sp = SnakeSpec()
    b = CorrectionBounds()
    ig = incremental_gain_bound(sp)
    rng = np.random.default_rng(0)
    import copy as _copy

    g = CorrectedGait(sp, SerpenoidParams.from_spec(sp), max_amp_rate=b.amp_rate_rad_s,
                      max_phase_rate=b.phase_rate_rad_s, max_delta_amp=b.amp_rad, max_delta_phase=b.phase_rad)
    for _ in range(30):
        g.step(sp.control_period_s, rng.uniform(-0.45, 0.45, 15), rng.uniform(-1.2, 1.2, 15))
        g1, g2 = _copy.deepcopy(g), _copy.deepcopy(g)
        q1 = g1.step(sp.control_period_s, rng.uniform(-0.45, 0.45, 15), rng.uniform(-1.2, 1.2, 15))
        q2 = g2.step(sp.control_period_s, rng.uniform(-0.45, 0.45, 15), rng.uniform(-1.2, 1.2, 15))
        assert np.linalg.norm(q1 - q2) <= ig.large_signal_bound_rad


# ---- operator Lipschitz --------------------------------------------------------------------
def test_operator_lipschitz_linear_module_is_spectral_norm():
    torch = pytest.importorskip("torch")
    torch.manual_seed(0)
    B, C, S, T = 3, 2, 6, 4

    class Lin(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = torch.nn.Linear(C * S * T, 3 * S, bias=True)

        def forward(self, x):
            return self.lin(x.flatten(1)).view(x.shape[0], 3, S)

    m = Lin().double()
    x = torch.randn(B, C, S, T, dtype=torch.float64)
    est = operator_lipschitz_estimate(m, x, n_iter=500, tol=1e-12)
    exact = float(torch.linalg.matrix_norm(m.lin.weight.detach(), ord=2))
    assert est.max_gain == pytest.approx(exact, rel=1e-6)
    np.testing.assert_allclose(est.per_sample, exact, rtol=1e-6)


def test_operator_lipschitz_nonlinear_module_matches_dense_jacobian():
    torch = pytest.importorskip("torch")
    torch.manual_seed(1)
    C, S, T = 2, 5, 3

    class Tiny(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = torch.nn.Conv2d(C, 4, kernel_size=(3, T), padding=(1, 0))
            self.out = torch.nn.Conv1d(4, 3, kernel_size=1)

        def forward(self, x):
            h = torch.tanh(self.conv(x)).squeeze(-1)  # (B, 4, S)
            return 0.5 * torch.tanh(self.out(h))

    m = Tiny().double()
    m.train()
    x = torch.randn(2, C, S, T, dtype=torch.float64)
    est = operator_lipschitz_estimate(m, x, n_iter=500, tol=1e-13)
    assert m.training  # restored
    for b in range(2):
        Jd = torch.autograd.functional.jacobian(lambda z: m(z), x[b:b + 1]).reshape(3 * S, C * S * T)
        s1 = float(torch.linalg.matrix_norm(Jd, ord=2))
        assert est.per_sample[b] == pytest.approx(s1, rel=1e-6)
