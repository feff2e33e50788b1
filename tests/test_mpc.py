"""The MPC baselines: short traversals, command bounds, the proprioceptive width estimate."""

from __future__ import annotations

import math
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import pytest

from snakeop.control.fixed import fixed_open_space
from snakeop.control.nominal import open_space_nominal
from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.control.registry import CONTROLLERS, make_controller
from snakeop.dynamics import casadi_dynamics as cd
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.core.contract import SceneInfo
from snakeop.core.spec import SnakeSpec
from snakeop.mpc_baselines.mpc import (
    MPCConfig,
    PrivilegedMPC,
    ProprioceptiveMPC,
    principal_axis_width,
    mpc_privileged,
    mpc_proprio,
    proprioceptive_state,
)
from snakeop.mpc_baselines.ocp import state_from_plant
from snakeop.mpc_baselines.teacher import TeacherConfig

SMALL = TeacherConfig(horizon_s=1.0, skip_s=0.25, population=4, iterations=1)


@pytest.fixture(scope="module")
def scene():
    return build_scene(SceneParams(fixture="straight", clearance=1.4, length_m=1.0))


def _check_bounds(tr, spec):
    log = tr.log
    assert np.all(np.isfinite(log["q_cmd"]))
    assert np.all(np.abs(log["q_cmd"]) <= spec.joint_limit_rad + 1e-12)
    lo, hi = spec.actuator.stiffness_range_nm_per_rad
    assert np.all(log["stiffness"] >= lo - 1e-12) and np.all(log["stiffness"] <= hi + 1e-12)


def test_registered():
    names = CONTROLLERS()
    assert "mpc_privileged" in names and "mpc_proprio" in names
    c = make_controller("mpc_privileged", SnakeSpec(), config=MPCConfig(teacher_config=SMALL))
    assert isinstance(c.policy, PrivilegedMPC) and c.privileged is True
    p = make_controller("mpc_proprio", SnakeSpec(), config=MPCConfig(teacher_config=SMALL))
    assert isinstance(p.policy, ProprioceptiveMPC) and p.privileged is False


def _phase_field(coefs, spec, bound_rad):
    """The plan's Δφ at the joints (numpy Legendre, unit coefficient = 0.8 rad), clipped."""
    x = 2.0 * np.asarray(spec.joint_s) - 1.0
    return np.clip(np.polynomial.legendre.legval(x, np.asarray(coefs)[1]) * 0.8, -bound_rad, bound_rad)


def _check_plans_are_applied(tr, ctrl, spec):
    """From each plan's tick to the next, the phase correction sent is the last used plan's."""
    t = tr.log["t"] - spec.control_period_s  # a log row's time is the end of its tick
    starts = [p["t"] for p in ctrl.policy.plans] + [np.inf]
    current = np.zeros(spec.n_joints)
    for p, t_next in zip(ctrl.policy.plans, starts[1:]):
        if p["used"]:
            current = _phase_field(p["coefs"], spec, ctrl.bounds.phase_rad)
        sel = (t >= p["t"] - 1e-9) & (t < t_next - 1e-9)
        assert sel.any()
        np.testing.assert_allclose(tr.log["phase_corr"][sel], np.broadcast_to(current, (sel.sum(), spec.n_joints)),
                                   atol=1e-12)


def test_privileged_mpc_short_traversal(scene):
    spec = scene.snake
    # around the open-space gait, whose measured numbers follow (around the tuned nominal the
    # first plan keeps the nominal's phase: see tests/test_tuning.py for that gait)
    ctrl = mpc_privileged(scene.snake, config=MPCConfig(replan_s=1.0, teacher_config=SMALL),
                          nominal=open_space_nominal(spec))
    tr = run_traversal(Rig(scene, seed=0), ctrl, config=LoopConfig(time_limit_s=4.0))
    _check_bounds(tr, spec)
    assert len(ctrl.policy.plans) == 4  # t = 0, 1, 2, 3 s
    assert all(p["solve_s"] > 0 for p in ctrl.policy.plans)
    # the solve time is reported as inference on the re-planning ticks
    ti = tr.log["time_inference"]
    assert np.count_nonzero(ti) == 4 and np.max(ti) > 0
    # the plan's corrections are what the gait applies, and they are not the nominal gait
    assert all(p["used"] for p in ctrl.policy.plans)
    _check_plans_are_applied(tr, ctrl, spec)
    assert np.abs(_phase_field(ctrl.policy.plans[0]["coefs"], spec, ctrl.bounds.phase_rad)).max() > 0.1
    # against the open-space fixed gait on the same scene and seed: it backs up in
    # this pipe, the re-planning reference loses less ground (measured -1.1 vs -3.0 cm in 4 s)
    fixed = run_traversal(Rig(scene, seed=0), fixed_open_space(), config=LoopConfig(time_limit_s=4.0))
    assert fixed.log["head_s"][-1] < -0.01
    assert tr.log["head_s"][-1] > fixed.log["head_s"][-1] + 0.01


def test_privileged_mpc_needs_scene_and_rig(scene):
    pol = PrivilegedMPC(config=MPCConfig(teacher_config=SMALL))
    with pytest.raises(ValueError, match="privileged"):
        pol.reset(SceneInfo(spec=scene.snake))  # not handed the scene
    tr = run_traversal(Rig(scene, seed=0), make_controller("fixed"), config=LoopConfig(time_limit_s=0.1))
    assert tr.meta["privileged"] is False  # the loop hands the scene only to declared references


def test_proprio_mpc_traversal_and_width(scene):
    spec = scene.snake
    # the open-space gait presses the body on both walls, which the width estimate needs (the
    # tuned nominal's short, low wave touches them too rarely in 6 s to give a sample)
    ctrl = mpc_proprio(scene.snake, config=MPCConfig(replan_s=2.0, teacher_config=SMALL),
                       nominal=open_space_nominal(spec))
    tr = run_traversal(Rig(scene, seed=1), ctrl, config=LoopConfig(time_limit_s=6.0))
    _check_bounds(tr, spec)
    w = ctrl.policy.width_estimate_m
    assert ctrl.policy.width_samples > 0 and w is not None
    assert abs(w - scene.width_m) / scene.width_m < 0.30
    assert len(ctrl.policy.plans) >= 1


def test_principal_axis_width_exact():
    spec = SnakeSpec()
    # a straight body is exactly one diameter wide
    assert principal_axis_width(np.zeros(spec.n_joints), spec) == pytest.approx(spec.diameter_m, abs=1e-12)
    # a zig-zag: headings 0, -2a, 0, -2a, ... (±a about an axis at -a): the 17 axis points
    # alternate between two rows l sin(a) apart whose x-means coincide, so the principal
    # axis is exactly parallel to the rows
    a = 0.3
    q = np.array([(-1) ** (i + 1) * 2 * a for i in range(spec.n_joints)])
    expect = spec.link_length_m * math.sin(a) + spec.diameter_m
    assert principal_axis_width(q, spec) == pytest.approx(expect, abs=1e-12)


def test_proprioceptive_state_reconstruction(scene):
    from snakeop.serpenoid import CorrectedGait, SerpenoidParams

    spec = scene.snake
    model = scene.compile()
    q = 0.25 * np.sin(np.arange(spec.n_joints) * 0.9)
    qd = 0.1 * np.cos(np.arange(spec.n_joints))
    g = CorrectedGait(spec, SerpenoidParams.from_spec(spec))
    st = proprioceptive_state(model, scene, q, qd, g, 1.0)
    q18, v18 = state_from_plant(model, st)
    np.testing.assert_allclose(q18[3:], q, atol=1e-12)
    np.testing.assert_allclose(v18[3:], qd, atol=1e-12)
    np.testing.assert_allclose(v18[:3], 0.0, atol=1e-12)
    # the body's lateral envelope is centred on the channel centreline (y = 0)
    P, _ = cd.point_states(q18, v18, [(k, 0.0, 0.0) for k in range(spec.n_links)]
                           + [(spec.n_links - 1, -spec.link_length_m, 0.0)], spec)
    _, lat, _ = scene.centreline.project(P)
    assert lat.max() + lat.min() == pytest.approx(0.0, abs=2e-3)
    assert lat.max() - lat.min() + spec.diameter_m == pytest.approx(principal_axis_width(q, spec), abs=2e-3)


def test_privileged_mpc_with_the_ocp_teacher(scene):
    ocp = {"horizon_s": 0.6, "n_knots": 6, "skip_s": 0.2, "codegen": False, "max_iter": 5,
           "anneal": ((0.01, 5e-4),)}
    ctrl = mpc_privileged(scene.snake, config=MPCConfig(teacher="ocp", replan_s=1.0, ocp=ocp,
                                          teacher_config=TeacherConfig(horizon_s=1.0, skip_s=0.25)))
    tr = run_traversal(Rig(scene, seed=0), ctrl, config=LoopConfig(time_limit_s=1.5))
    _check_bounds(tr, scene.snake)
    assert len(ctrl.policy.plans) == 2
    # 5 IPOPT iterations cannot converge: each plan says so, and its iterate is used
    # (accept_max_iter) and applied until the next plan
    assert all(p["status"] == "failed: Maximum_Iterations_Exceeded" for p in ctrl.policy.plans)
    assert all(p["used"] and np.all(np.isfinite(p["coefs"])) for p in ctrl.policy.plans)
    _check_plans_are_applied(tr, ctrl, scene.snake)
    assert np.abs(tr.log["phase_corr"]).max() > 0.1
    # without accept_max_iter the same failed plans are refused: the gait stays nominal
    strict = mpc_privileged(scene.snake, config=MPCConfig(teacher="ocp", replan_s=1.0, ocp=ocp, accept_max_iter=False,
                                            teacher_config=TeacherConfig(horizon_s=1.0, skip_s=0.25)))
    tr2 = run_traversal(Rig(scene, seed=0), strict, config=LoopConfig(time_limit_s=1.5))
    assert [p["used"] for p in strict.policy.plans] == [False, False]
    assert np.all(tr2.log["phase_corr"] == 0.0)
    with pytest.raises(ValueError, match="unknown"):
        MPCConfig(teacher="ocp", ocp={"horizon": 1.0})
