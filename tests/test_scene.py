"""Conformance of every fixture, and the two MuJoCo traps DESIGN.md names."""

import math

import mujoco
import numpy as np
import pytest

from snakeop.control.fixed import OpenLoopSerpenoid
from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import FIXTURES, SceneParams, build_scene, mjcf_hash
from snakeop.core.spec import SnakeSpec, SpecError


@pytest.mark.parametrize("fixture", FIXTURES)
def test_fixture_conformance(fixture):
    params = SceneParams(fixture=fixture, clearance=1.2, friction=0.32, seed=3, payload_kg=0.2, payload_offset_m=0.01)
    scene = build_scene(params)
    # pure function of its parameters: the same parameters give the same MJCF
    assert build_scene(params).xml == scene.xml
    live = scene.spec.compile()
    # MJCF round-trip: the saved XML holds the live MjSpec's model to its print precision
    model = scene.compile()
    assert (model.nq, model.nv, model.ngeom, model.nu, model.nsensor, model.npair) == (
        live.nq, live.nv, live.ngeom, live.nu, live.nsensor, live.npair)
    for name in ("body_mass", "body_inertia", "geom_size", "geom_pos", "geom_friction", "pair_friction",
                 "jnt_range", "actuator_gainprm", "actuator_biasprm", "geom_solref", "pair_solref"):
        np.testing.assert_allclose(getattr(model, name), getattr(live, name), rtol=2e-5, atol=1e-7, err_msg=name)
    # and re-simulating the saved MJCF reproduces a trajectory bit for bit
    model2 = mujoco.MjModel.from_xml_string(scene.xml)
    d1, d2 = mujoco.MjData(model), mujoco.MjData(model2)
    for k in range(200):
        d1.ctrl[:] = d2.ctrl[:] = 0.3 * np.sin(0.05 * k + np.arange(model.nu))
        mujoco.mj_step(model, d1)
        mujoco.mj_step(model2, d2)
    assert np.array_equal(d1.qpos, d2.qpos)
    # a short closed-loop rollout stays finite, on the floor, inside the walls
    rig = Rig(scene, seed=1)
    tr = run_traversal(rig, OpenLoopSerpenoid(amplitude_rad=0.2), config=LoopConfig(time_limit_s=3.0))
    for key in ("q", "head_xy", "tau", "wall_force", "pressure", "slip_speed"):
        assert np.all(np.isfinite(tr.log[key])), key
    assert np.max(np.abs(tr.log["z"])) < 1e-3  # no hopping: < 1 mm vertical excursion
    assert np.max(np.abs(tr.log["head_lat"])) < scene.width_m / 2 + 0.01
    assert len(mjcf_hash(scene.xml)) == 16


def test_rubble_has_loose_blocks_and_is_seeded():
    a = build_scene(SceneParams(fixture="rubble", seed=1, loose_fraction=0.5))
    b = build_scene(SceneParams(fixture="rubble", seed=2, loose_fraction=0.5))
    assert a.loose.any() and not a.loose.all()
    assert a.xml != b.xml
    model = a.compile()
    n_free = sum(model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE for j in range(model.njnt))
    assert n_free == int(a.loose.sum())


def test_joint_limits_are_the_specs_radians():
    spec = SnakeSpec(joint_limit_rad=1.1)
    model = build_scene(SceneParams(), spec).compile()
    for name in spec.joint_names:
        j = model.joint(name)
        np.testing.assert_allclose(model.jnt_range[j.id], [-1.1, 1.1])
        assert model.jnt_limited[j.id]
    np.testing.assert_allclose(model.actuator_ctrlrange, [[-1.1, 1.1]] * spec.n_joints)
    np.testing.assert_allclose(model.actuator_forcerange, [[-spec.actuator.peak_torque_nm,
                                                            spec.actuator.peak_torque_nm]] * spec.n_joints)


@pytest.mark.parametrize("fixture", FIXTURES)
def test_wall_contact_friction_is_the_liners(fixture):
    mu = 0.56
    scene = build_scene(SceneParams(fixture=fixture, clearance=1.05, friction=mu))
    rig = Rig(scene, sensor_noise=False)
    m, d = rig.model, rig.data
    seen = 0
    for k in range(240):  # a wide wave in a tight passage: plenty of wall contacts
        d.ctrl[:] = 0.6 * np.sin(2 * math.pi * 0.5 * k * 0.0125 - 0.6 * np.arange(15))
        mujoco.mj_step(m, d, nstep=4)
        for c in (d.contact[i] for i in range(d.ncon)):
            g1, g2 = c.geom
            if rig.geom_is_obstacle[g1] or rig.geom_is_obstacle[g2]:
                if rig.geom_link[g1] >= 0 or rig.geom_link[g2] >= 0:
                    assert c.friction[0] == pytest.approx(mu) and c.friction[1] == pytest.approx(mu)
                    seen += 1
    assert seen > 20


def test_floor_friction_is_anisotropic_along_the_capsule():
    spec = SnakeSpec(friction_anisotropy=3.0)
    mu = 0.45
    rig = Rig(build_scene(SceneParams(walls=False, friction=mu), spec), sensor_noise=False)
    m, d = rig.model, rig.data
    d.qpos[rig.joint_qadr] = 0.5 * np.sin(np.arange(15))  # a bent body, resting on the floor
    d.qpos[rig.root_qadr[2]] = -1e-4
    mujoco.mj_forward(m, d)
    n_floor = 0
    for i in range(d.ncon):
        c = d.contact[i]
        k = rig.geom_link[c.geom[1]] if rig.geom_link[c.geom[1]] >= 0 else rig.geom_link[c.geom[0]]
        axis = d.geom_xmat[rig.link_geom_ids[k]].reshape(3, 3)[:, 2]  # capsule axis
        tangent1 = c.frame[3:6]
        assert abs(abs(np.dot(axis, tangent1)) - 1) < 1e-6  # first tangent along the body
        assert c.friction[0] == pytest.approx(mu / 3.0) and c.friction[1] == pytest.approx(mu)
        n_floor += 1
    assert n_floor >= spec.n_links


@pytest.mark.parametrize(
    "kw, needle",
    [
        ({"clearance": 1.0}, "clearance"),
        ({"clearance": 0.8}, "clearance"),
        ({"friction": 0.0}, "friction"),
        ({"friction": -0.3}, "friction"),
        ({"fixture": "spiral"}, "fixture"),
        ({"clearance": math.nan}, "clearance"),
        ({"bend_radius_m": math.inf}, "bend_radius_m"),
        ({"payload_kg": -1.0}, "payload_kg"),
        ({"seed": -1}, "seed"),
    ],
)
def test_bad_scene_parameters(kw, needle):
    with pytest.raises(SpecError, match=needle):
        SceneParams(**kw)


def test_infeasible_elbow_is_a_clear_error():
    with pytest.raises(SpecError, match="bend_radius_m"):
        build_scene(SceneParams(fixture="elbow", bend_radius_m=0.15, clearance=1.05))
    build_scene(SceneParams(fixture="elbow", bend_radius_m=0.3, clearance=1.05))  # fits, barely
    with pytest.raises(SpecError, match="payload_link"):
        build_scene(SceneParams(payload_link=16, payload_kg=0.1))
