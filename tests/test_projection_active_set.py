"""The exact active-set projection (``ProjectionConfig(solver="active_set")``).

References: the dense QP built from the definitions in ``test_projection`` (its KKT
conditions, to 1e-9 rather than OSQP's 1e-6) and OSQP solved to 1e-10.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_projection import ACTIVE, N, SPEC, dense_qp, random_problem

from snakeop.control.projection import CommandProjector, ProjectionConfig

EXACT = ProjectionConfig(solver="active_set", closed_form_shortcut=False)
OSQP_TIGHT = ProjectionConfig(closed_form_shortcut=False, eps_abs=1e-10, eps_rel=1e-10, max_iter=100_000)


def assert_kkt(res, prob, cfg, tol=1e-8):
    """The dense reference QP's KKT conditions at the returned primal and duals (OSQP's sign
    convention). The reference Jacobian is a central difference (error ~1e-10), hence 1e-8."""
    P, qv, A, l, u = dense_qp(prob, cfg)
    z, y = res.primal, res.duals
    az = A @ z
    assert np.all(az >= l - tol) and np.all(az <= u + tol)
    assert np.all(np.maximum(y, 0.0) * (u - az) <= tol) and np.all(np.minimum(y, 0.0) * (l - az) <= tol)
    assert np.max(np.abs(P @ z + qv + A.T @ y)) <= 1e-7


@pytest.mark.parametrize("seed", range(8))
def test_active_set_meets_the_kkt_conditions_exactly(seed):
    rng = np.random.default_rng(300 + seed)
    cfg = dataclasses.replace(EXACT, joint_weights=tuple(rng.uniform(0.5, 2.0, N))) if seed % 2 else EXACT
    pr = CommandProjector(SPEC, config=cfg)
    prob = random_problem(rng, squeeze=ACTIVE)
    res = pr.project(**prob)
    assert res.source == "active_set" and res.status == "solved" and pr.n_solves == 0
    assert_kkt(res, prob, cfg)
    assert np.abs(res.duals[N:]).max() > 1e-3  # the clearance is active
    np.testing.assert_allclose(res.slack, np.abs(res.primal[N:]), atol=1e-15)


@pytest.mark.parametrize("seed", range(4))
def test_active_set_holds_a_pinned_joint_and_meets_the_kkt_conditions(seed):
    """A joint whose torque interval misses its hard interval has a one-point box; the
    box-QP solve (which needs lower < upper) holds it there and solves the others."""
    rng = np.random.default_rng(400 + seed)
    pr = CommandProjector(SPEC, config=EXACT)
    prob = random_problem(rng, squeeze=ACTIVE)
    pinned = rng.choice(N, size=1 + seed % 3, replace=False)
    prob["qd"] = prob["qd"].copy()
    prob["qd"][pinned] = 1e4 * np.sign(rng.normal(size=pinned.size))  # torque centre far outside H
    res = pr.project(**prob)
    assert res.source == "active_set" and res.status == "solved"
    assert np.array_equal(np.flatnonzero(res.box_lo == res.box_hi), np.sort(pinned))
    assert_kkt(res, prob, EXACT)
    np.testing.assert_array_equal(res.q_cmd[pinned], res.box_lo[pinned])


def test_active_set_agrees_with_tight_osqp_over_a_closed_loop():
    rng = np.random.default_rng(17)
    exact, ref = CommandProjector(SPEC, config=EXACT), CommandProjector(SPEC, config=OSQP_TIGHT)
    q_prev = np.zeros(N)
    worst = 0.0
    for _ in range(60):
        prob = random_problem(rng, squeeze=(0.7, 1.1))
        prob["q_prev"] = np.clip(q_prev, -SPEC.joint_limit_rad, SPEC.joint_limit_rad)
        a, b = exact.project(**prob), ref.project(**prob)
        worst = max(worst, float(np.abs(a.q_cmd - b.q_cmd).max()))
        q_prev = a.q_cmd
    assert worst < 1e-7
    assert exact.n_active_set == 60 and exact.n_fallbacks == 0


def test_without_clearance_active_set_is_the_weighted_clip():
    rng = np.random.default_rng(18)
    pr = CommandProjector(SPEC, config=EXACT)
    prob = {**random_problem(rng), "w_est": None}
    prob["q_des"] = prob["q"] + rng.normal(0.0, 0.5, N)
    res = pr.project(**prob)
    assert res.source == "active_set" and res.half_width_m is None
    np.testing.assert_array_equal(res.q_cmd, np.clip(prob["q_des"], res.box_lo, res.box_hi))
    # stationarity of the box-only QP: W (x - q_des) + y = 0
    np.testing.assert_allclose(res.q_cmd - prob["q_des"] + res.duals[:N], 0.0, atol=1e-15)


def test_active_set_hands_an_unsettled_tick_to_osqp():
    rng = np.random.default_rng(19)
    one = CommandProjector(SPEC, config=dataclasses.replace(EXACT, active_set_max_iter=1))
    sources = set()
    for _ in range(30):
        prob = random_problem(rng, squeeze=ACTIVE)
        sources.add(one.project(**prob).source)
    # one step settles some ticks; the others go to OSQP (and its own fallback), never
    # an unchecked active-set answer
    assert "osqp" in sources and sources <= {"active_set", "osqp", "fallback"}
    assert one.n_solves + one.n_active_set == 30


def test_solver_name_is_validated():
    with pytest.raises(ValueError, match="solver"):
        ProjectionConfig(solver="qpoases")
    assert ProjectionConfig.from_dict(ProjectionConfig(solver="active_set").to_dict()).solver == "active_set"
