"""The Pinocchio snake against the MuJoCo rig: kinematics, mass matrix, bias forces.

Tolerance: 1e-10 relative (to the largest entry of the compared quantity); both sides
are exact rigid-body algorithms, so they agree to rounding (~1e-15).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from snakeop.dynamics.pinocchio_model import (
    N_BASE_DOF,
    base_pose_from_mujoco,
    build_pinocchio_model,
    from_mujoco_state,
)
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.core.spec import ActuatorSpec, SnakeSpec

REL_TOL = 1e-10


def _rig(spec: SnakeSpec, yaw0: float | None = None, xy0: tuple[float, float] | None = None):
    scene = build_scene(SceneParams(walls=False), spec)
    if yaw0 is not None:
        scene.spec.body("link0").quat = [math.cos(yaw0 / 2), 0, 0, math.sin(yaw0 / 2)]
    if xy0 is not None:
        scene.spec.body("link0").pos = [xy0[0], xy0[1], spec.radius_m]
    mm = scene.spec.compile()
    return mm, mujoco.MjData(mm)


def _random_state(mm, md, rng):
    md.qpos[:] = rng.uniform(-1.0, 1.0, mm.nq)
    md.qpos[0:2] = rng.uniform(-2.0, 2.0, 2)
    md.qpos[3] = rng.uniform(-math.pi, math.pi)
    md.qvel[:] = rng.uniform(-3.0, 3.0, mm.nv)
    mujoco.mj_forward(mm, md)


def _close(a, b, scale=None):
    scale = max(np.abs(b).max(), 1.0) if scale is None else scale
    assert np.abs(np.asarray(a) - np.asarray(b)).max() <= REL_TOL * scale, np.abs(a - b).max()


@pytest.fixture(scope="module")
def spec():
    return SnakeSpec()


@pytest.mark.parametrize("yaw0,xy0", [(None, None), (0.7, (0.3, -1.2))])
def test_kinematics_mass_matrix_and_bias_match_mujoco(spec, yaw0, xy0):
    mm, md = _rig(spec, yaw0, xy0)
    model, frames = build_pinocchio_model(spec)
    data = model.createData()
    assert model.nq == model.nv == mm.nv - 1 == N_BASE_DOF + spec.n_joints
    keep = [i for i in range(mm.nv) if i != 2]  # drop root_z
    rng = np.random.default_rng(1)
    c0, s0 = (math.cos(yaw0), math.sin(yaw0)) if yaw0 else (1.0, 0.0)
    T = np.eye(model.nv)  # v_pin = T v_mj (root x/y rotated by yaw0)
    T[:2, :2] = [[c0, -s0], [s0, c0]]
    for _ in range(5):
        _random_state(mm, md, rng)
        q, v = from_mujoco_state(mm, md.qpos, md.qvel)
        pin.forwardKinematics(model, data, q, v)
        pin.updateFramePlacements(model, data)
        for k in range(spec.n_links):
            bid = mm.body(f"link{k}").id
            oMf = data.oMf[frames.link[k]]
            _close(oMf.translation[:2], md.xpos[bid, :2])
            _close(oMf.rotation, md.xmat[bid].reshape(3, 3), 1.0)
            _close(data.oMf[frames.link_centre[k]].translation[:2], md.site(f"imu{k}").xpos[:2])
        for name, fid in frames.strip.items():
            _close(data.oMf[fid].translation[:2], md.site(name).xpos[:2])
        _close(data.oMf[frames.head_tip].translation[:2], md.site("head_tip").xpos[:2])

        M = np.zeros((mm.nv, mm.nv))
        mujoco.mj_fullM(mm, md, M)
        Mm = T @ M[np.ix_(keep, keep)] @ T.T
        Mp = pin.crba(model, data, q)
        Mp = np.triu(Mp) + np.triu(Mp, 1).T
        _close(Mp, Mm)
        # the planar motion never couples to root_z, so dropping it is exact
        assert np.abs(M[2, keep]).max() < 1e-14
        b = pin.rnea(model, data, q, v, np.zeros(model.nv))
        _close(b, T @ md.qfrc_bias[keep])
        # gravity acts on root_z only (total weight)
        assert md.qfrc_bias[2] == pytest.approx(spec.total_mass_kg * 9.81, rel=1e-12)


def test_armature_is_on_body_joints_only(spec):
    model, _ = build_pinocchio_model(spec)
    data = model.createData()
    q = np.zeros(model.nq)
    M_arm = pin.crba(model, data, q).copy()
    bare, _ = build_pinocchio_model(SnakeSpec(actuator=ActuatorSpec(joint_armature_kgm2=0.0)))
    M_bare = pin.crba(bare, bare.createData(), q)
    d = np.diag(M_arm - M_bare)
    np.testing.assert_allclose(d[:N_BASE_DOF], 0.0, atol=1e-15)
    np.testing.assert_allclose(d[N_BASE_DOF:], spec.actuator.joint_armature_kgm2, rtol=1e-12)
    # rnea includes armature: tau = M a at v = 0
    a = np.random.default_rng(2).normal(size=model.nv)
    np.testing.assert_allclose(pin.rnea(model, data, q, np.zeros(model.nv), a), np.triu(M_arm) @ a
                               + np.triu(M_arm, 1).T @ a, atol=1e-12)


def test_model_inertia_and_limits_from_spec(spec):
    model, frames = build_pinocchio_model(spec)
    assert len(frames.link) == len(frames.link_centre) == spec.n_links
    assert sorted(frames.strip) == sorted(spec.strip_names)
    for jid in frames.link_joint:
        I = model.inertias[jid]
        assert I.mass == pytest.approx(spec.link_mass_kg)
        np.testing.assert_allclose(I.lever, [-0.5 * spec.link_length_m, 0, 0])
        np.testing.assert_allclose(np.diag(I.inertia), spec.link_inertia_kgm2, rtol=1e-12)
    np.testing.assert_allclose(model.upperPositionLimit[N_BASE_DOF:], spec.joint_limit_rad)
    np.testing.assert_allclose(model.effortLimit[N_BASE_DOF:], spec.actuator.peak_torque_nm)
    # a straight snake at rest: total mass from the base block of M
    M = pin.crba(model, model.createData(), np.zeros(model.nq))
    assert M[0, 0] == pytest.approx(spec.total_mass_kg) and M[1, 1] == pytest.approx(spec.total_mass_kg)


def test_base_pose_requires_a_rig():
    mm = mujoco.MjModel.from_xml_string("<mujoco><worldbody><body name='b'><freejoint/>"
                                        "<geom size='0.1'/></body></worldbody></mujoco>")
    with pytest.raises(ValueError, match="link0"):
        base_pose_from_mujoco(mm)
