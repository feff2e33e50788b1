"""The simulator's fast paths against independent references, and the sim benchmark's profile.

The speed work (docs/performance.md) must not change what the rig computes: the sparse
constraint Jacobian against MuJoCo's dense one, the per-tick wall forces against
``mj_contactForce``, link headings against the body quaternions, the centreline
projection against a per-segment loop.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from snakeop.core.contract import Command
from snakeop.dynamics.actuator import MotorModel
from snakeop.dynamics.rig import Rig, _as_slice
from snakeop.dynamics.scene import SceneParams, build_scene


def _serpenoid_commands(spec, n_ticks: int) -> np.ndarray:
    t = np.arange(n_ticks)[:, None] * spec.control_period_s
    i = np.arange(spec.n_joints)[None, :]
    return 0.5 * np.sin(2 * math.pi * 0.5 * t - 0.6 * i)


@pytest.mark.parametrize("fixture", ["elbow", "rubble"])
def test_sparse_jacobian_gives_the_dense_trajectory(fixture):
    scene = build_scene(SceneParams(fixture=fixture, clearance=1.2, length_m=2.0))
    m = scene.compile()
    assert m.opt.jacobian == mujoco.mjtJacobian.mjJAC_SPARSE
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC  # pyramidal cones bias isotropic friction
    ctrl = _serpenoid_commands(scene.snake, 120)
    out = []
    for jac in (mujoco.mjtJacobian.mjJAC_SPARSE, mujoco.mjtJacobian.mjJAC_DENSE):
        m.opt.jacobian = jac
        d = mujoco.MjData(m)
        for q in ctrl:
            d.ctrl[:] = q
            mujoco.mj_step(m, d, nstep=scene.snake.substeps)
        assert d.ncon > 0
        out.append(d.qpos.copy())
    np.testing.assert_allclose(out[0], out[1], atol=1e-9)


def test_wall_forces_match_mj_contact_force():
    scene = build_scene(SceneParams(fixture="straight", clearance=1.05, length_m=1.5))
    rig = Rig(scene, seed=0, sensor_noise=False)
    sp = rig.spec
    k = np.full(sp.n_joints, sp.actuator.stiffness_nm_per_rad)
    c = np.full(sp.n_joints, sp.actuator.damping_nms_per_rad)
    seen = 0.0
    for q in _serpenoid_commands(sp, 80):
        rig.apply(Command(q, k, c))
        m, d = rig.model, rig.data
        ref = np.zeros(sp.n_links)
        f6 = np.zeros(6)
        for i in range(d.ncon):
            g1, g2 = (m.geom(int(g)).name for g in d.contact.geom[i])
            link = next((int(n[7:]) for n in (g1, g2) if n.startswith("capsule")), None)
            other = g2 if g1.startswith("capsule") else g1
            if link is None or other == "floor" or other.startswith("capsule"):
                continue
            mujoco.mj_contactForce(m, d, i, f6)
            ref[link] += f6[0]  # normal component in the contact frame
        np.testing.assert_allclose(rig.wall_forces(), ref, rtol=1e-12, atol=1e-12)
        seen = max(seen, ref.max())
    assert seen > 1.0  # the body was pressed against the walls


def test_link_poses_match_the_body_quaternions():
    scene = build_scene(SceneParams(fixture="elbow", clearance=1.4, length_m=2.0))
    rig = Rig(scene, seed=1)
    sp = rig.spec
    k = np.full(sp.n_joints, sp.actuator.stiffness_nm_per_rad)
    c = np.full(sp.n_joints, sp.actuator.damping_nms_per_rad)
    for q in _serpenoid_commands(sp, 40):
        rig.apply(Command(q, k, c))
    poses = rig.link_poses()
    for j, b in enumerate(rig.link_body_ids):
        w, _, _, z = rig.data.xquat[b]
        assert poses[j, :2] == pytest.approx(rig.data.xpos[b, :2], abs=1e-15)
        dyaw = (poses[j, 2] - 2 * math.atan2(z, w) + math.pi) % (2 * math.pi) - math.pi
        assert abs(dyaw) < 1e-9


def test_project_point_matches_a_per_segment_loop():
    scene = build_scene(SceneParams(fixture="elbow", clearance=1.4, length_m=2.5))
    cl = scene.centreline
    rng = np.random.default_rng(0)
    lo, hi = cl.points.min(axis=0) - 0.1, cl.points.max(axis=0) + 0.1
    for x, y in rng.uniform(lo, hi, (200, 2)):
        best = None
        for k in range(len(cl.points) - 1):
            a, b = cl.points[k], cl.points[k + 1]
            d = b - a
            t = min(max(((x - a[0]) * d[0] + (y - a[1]) * d[1]) / (d @ d), 0.0), 1.0)
            px, py = a + t * d
            dist = math.hypot(x - px, y - py)
            if best is None or dist < best[0] - 1e-15:
                L = math.hypot(*d)
                lat = (d[0] * (y - py) - d[1] * (x - px)) / L
                best = (dist, cl.s[k] + t * (cl.s[k + 1] - cl.s[k]), lat, math.atan2(d[1], d[0]))  # s: arc length
        s, lat, head = cl.project_point(float(x), float(y))
        assert (s, lat, head) == pytest.approx(best[1:], abs=1e-12)


def test_as_slice_only_for_contiguous_runs():
    assert _as_slice(np.array([4, 5, 6])) == slice(4, 7)
    idx = np.array([1, 3, 4])
    assert _as_slice(idx) is idx
    a = np.arange(10.0)
    assert np.array_equal(a[_as_slice(np.arange(2, 9))], a[np.arange(2, 9)])


def test_bench_sim_profile_adds_up():
    from snakeop.experiments.bench import bench_sim

    out = bench_sim(duration_s=0.5, fixtures=("straight",))
    fx = out["fixtures"]["straight"]
    prof = fx["profile"]
    parts = ("physics_us", "rig_apply_python_us", "rig_observe_us", "rig_truth_us", "controller_us",
             "loop_logging_referee_us")
    assert sum(prof[p] for p in parts) == pytest.approx(prof["tick_us"], abs=0.5)
    physics = prof["physics_constraint_solve_us"] + prof["physics_collision_us"] + prof["physics_other_us"]
    assert physics == pytest.approx(prof["physics_us"], abs=0.5)
    assert fx["sim_s"] == pytest.approx(0.5, abs=0.0125)
    assert prof["mean_contacts"] > 0 and prof["nv"] == 19


def test_truth_contact_forces_match_mj_contact_force_in_rubble():
    """`Rig.truth`'s one-pass wall and floor sums against MuJoCo's own contact forces.

    The rubble has loose blocks resting on the floor (block-floor contacts, which belong
    to no link) and link contacts with the floor, walls and blocks.
    """
    scene = build_scene(SceneParams(fixture="rubble", clearance=1.2, length_m=2.0))
    rig = Rig(scene, seed=0, sensor_noise=False)
    sp = rig.spec
    k = np.full(sp.n_joints, sp.actuator.stiffness_nm_per_rad)
    c = np.full(sp.n_joints, sp.actuator.damping_nms_per_rad)
    f6 = np.zeros(6)
    seen = {"wall": 0.0, "floor": 0.0, "unowned": 0}
    for q in _serpenoid_commands(sp, 60):
        rig.apply(Command(q, k, c))
        m, d = rig.model, rig.data
        ref = {"wall": np.zeros(sp.n_links), "floor": np.zeros(sp.n_links)}
        for i in range(d.ncon):
            names = [m.geom(int(g)).name for g in d.contact.geom[i]]
            links = [int(nm[7:]) for nm in names if nm.startswith("capsule")]
            others = [nm for nm in names if not nm.startswith("capsule")]
            if len(links) != 1:
                seen["unowned"] += len(links) == 0
                continue
            mujoco.mj_contactForce(m, d, i, f6)
            ref["floor" if others[0] == "floor" else "wall"][links[0]] += f6[0]
        tr = rig.truth()
        np.testing.assert_allclose(tr["wall_force"], ref["wall"], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(tr["floor_force"], ref["floor"], rtol=1e-12, atol=1e-12)
        seen["wall"] = max(seen["wall"], ref["wall"].max())
        seen["floor"] = max(seen["floor"], ref["floor"].max())
    assert seen["wall"] > 0.1 and seen["floor"] > 0.1 and seen["unowned"] > 0


def test_motor_model_follows_its_temperature_through_state_restores():
    """The motor's cached per-temperature terms against the module formulas, evaluated here."""
    scene = build_scene(SceneParams(walls=False))
    rig = Rig(scene, seed=0)
    a, n = rig.spec.actuator, rig.spec.n_joints
    motor = rig.motor
    with pytest.raises(ValueError):
        motor.temp_c[0] = 99.0  # read-only: a new temperature is a new array

    def expected(temp):
        dT = temp - a.ambient_temp_c
        r = a.winding_resistance_ohm * (1 + a.resistance_tempco_per_k * dT)
        tpa = a.gear_ratio * a.efficiency * a.torque_constant_nm_per_a * np.maximum(
            0.2, 1 - a.torque_constant_tempco_per_k * dT)
        lim = np.minimum(a.peak_torque_nm, tpa * (a.peak_current_a - a.no_load_current_a))
        return r, tpa, lim

    tau, qd = np.linspace(-2, 2, n), np.linspace(1, -1, n)
    snap = None
    for step in range(200):
        motor.extra_heat_w[:] = 30.0
        i = motor.current(tau, qd)
        motor.advance(i, 0.05)
        if step == 50:
            snap = rig.get_state()
    for m in (motor, None):
        if m is None:  # back to the tick-50 snapshot: the cached terms must follow
            rig.set_state(snap)
            m = rig.motor
        r, tpa, lim = expected(m.temp_c)
        assert m.temp_c.max() > a.ambient_temp_c + 1.0
        np.testing.assert_allclose(m.resistance_ohm(), r, rtol=1e-14)
        np.testing.assert_allclose(m.torque_per_amp(), tpa, rtol=1e-14)
        np.testing.assert_allclose(m.torque_limit(), lim, rtol=1e-14)
        i0 = a.no_load_current_a * np.tanh(qd / 0.05)
        np.testing.assert_allclose(m.current(tau, qd), tau / tpa + i0, rtol=1e-14)
        power, i = m.electrical_power(tau, qd)
        np.testing.assert_allclose(power, i * i * r + np.maximum(tau * qd, 0), rtol=1e-14)
    fresh = MotorModel(a, n)
    np.testing.assert_allclose(fresh.torque_limit(), expected(np.full(n, a.ambient_temp_c))[2], rtol=1e-14)
