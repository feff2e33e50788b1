"""Sensor models, actuator model and disturbances of the rig."""

import math

import numpy as np
import pytest

from snakeop.core.contract import Command
from snakeop.control.fixed import OpenLoopSerpenoid
from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.dynamics.disturbances import (
    ActuatorHeating, BiasDrift, ChannelDropout, DisabledModule, LoadPush, SensorNoise, Spikes, YawImpulse,
    disturbance_from_dict,
)
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.core.spec import SnakeSpec, SpecError


def _cmd(spec, q):
    a = spec.actuator
    return Command(q_target=q, stiffness=np.full(spec.n_joints, a.stiffness_nm_per_rad),
                   damping=np.full(spec.n_joints, a.damping_nms_per_rad))


def _wave(spec, rig, n=80, amp=0.4):
    obs = None
    for k in range(n):
        t = k * spec.control_period_s
        rig.apply(_cmd(spec, amp * np.sin(math.pi * t - 0.6 * np.arange(spec.n_joints))))
        obs = rig.observe()
    return obs


def test_current_follows_the_torque_model():
    spec = SnakeSpec()
    rig = Rig(build_scene(SceneParams(fixture="straight", clearance=1.2), spec), sensor_noise=False)
    obs = _wave(spec, rig)
    a = spec.actuator
    tau = rig.data.actuator_force
    qd = rig.data.qvel[rig.joint_dadr]
    dT = rig.motor.temp_c - a.ambient_temp_c
    kt = a.torque_constant_nm_per_a * (1 - a.torque_constant_tempco_per_k * dT)
    expected = tau / (a.gear_ratio * a.efficiency * kt) + a.no_load_current_a * np.tanh(qd / 0.05)
    np.testing.assert_allclose(obs.current, expected, rtol=1e-12, atol=1e-12)
    assert np.abs(tau).max() > 0.1


def test_servo_is_the_impedance_law_with_torque_limit():
    spec = SnakeSpec()
    rig = Rig(build_scene(SceneParams(walls=False), spec), sensor_noise=False)
    _wave(spec, rig, n=20)
    d = rig.data
    import mujoco

    mujoco.mj_forward(rig.model, d)  # actuator_force of the state now in qpos/qvel
    q, qd = d.qpos[rig.joint_qadr], d.qvel[rig.joint_dadr]
    law = rig.stiffness * (d.ctrl - q) - rig.damping * qd
    np.testing.assert_allclose(d.actuator_force, np.clip(law, -spec.actuator.peak_torque_nm,
                                                        spec.actuator.peak_torque_nm), atol=1e-9)


def test_heating_raises_resistance_and_derates_torque():
    spec = SnakeSpec()
    rig = Rig(build_scene(SceneParams(walls=False), spec), disturbances=[ActuatorHeating(extra_heat_w=5.0)])
    lim0 = rig.motor.torque_limit().copy()
    _wave(spec, rig, n=800)
    a = spec.actuator
    # first-order thermal model: after 10 s of 5 W extra heat, dT >= 5*R_th*(1-exp(-10/tau))
    assert np.all(rig.motor.delta_t > 5.0 * a.thermal_resistance_k_per_w * (1 - math.exp(-10 / a.thermal_time_constant_s)))
    assert np.all(rig.motor.torque_limit() < lim0)
    np.testing.assert_allclose(rig.model.actuator_forcerange[:, 1], rig.motor.torque_limit(), rtol=1e-2)


def test_pressure_strips_read_the_wall_they_touch_and_saturate():
    spec = SnakeSpec()
    rig = Rig(build_scene(SceneParams(fixture="straight", clearance=1.4), spec), sensor_noise=False)
    # push the whole body sideways against the left wall (+y)
    rig.data.qpos[rig.root_qadr[1]] = 0.0
    left = [i for i, n in enumerate(spec.strip_names) if n.endswith("left")]
    right = [i for i, n in enumerate(spec.strip_names) if n.endswith("right")]
    for _ in range(60):
        rig.data.xfrc_applied[rig.link_body_ids, 1] = 3.0
        import mujoco

        mujoco.mj_step(rig.model, rig.data, nstep=4)
    obs = rig.observe()
    truth = rig.truth()
    assert truth["pressure"][left].sum() > 20.0
    assert truth["pressure"][right].sum() == 0.0
    np.testing.assert_allclose(obs.pressure[right], rig.strip_offset[right])  # only the calibratable offset
    assert np.all(obs.pressure <= spec.sensors.max_safe_skin_load_n)
    # saturation: a larger push than the safe skin load reads exactly the limit
    for _ in range(60):
        rig.data.xfrc_applied[rig.link_body_ids, 1] = 80.0
        mujoco.mj_step(rig.model, rig.data, nstep=4)
    assert np.max(rig.observe().pressure) == spec.sensors.max_safe_skin_load_n


def test_encoders_are_quantised():
    spec = SnakeSpec()
    rig = Rig(build_scene(SceneParams(walls=False), spec), sensor_noise=False)
    obs = _wave(spec, rig, n=10)
    quantum = 2 * math.pi / 2 ** spec.sensors.encoder_bits
    np.testing.assert_allclose(obs.q / quantum, np.round(obs.q / quantum), atol=1e-9)
    assert np.max(np.abs(obs.q - rig.data.qpos[rig.joint_qadr])) <= quantum / 2 + spec.sensors.encoder_drift_rad_per_s * rig.t + 1e-12


def test_ground_truth_is_not_in_the_observation():
    spec = SnakeSpec()
    rig = Rig(build_scene(SceneParams(), spec))
    obs = _wave(spec, rig, n=40, amp=0.0)  # resting on the floor
    assert set(vars(obs)) == {"t", "q", "qd", "current", "accel", "pressure", "module_ok"}
    assert obs.accel.shape == (spec.n_links, 3)
    # accelerometers include gravity, in the link frame: at rest they read +g upwards
    np.testing.assert_allclose(obs.accel[:, 2].mean(), 9.81, atol=0.2)


def test_servo_ignores_nan_and_out_of_range_commands():
    spec = SnakeSpec()
    rig = Rig(build_scene(SceneParams(walls=False), spec))
    q = np.full(spec.n_joints, np.nan)
    q[0] = 50.0
    rig.apply(Command(q_target=q, stiffness=np.full(15, np.inf), damping=np.full(15, -3.0)))
    assert rig.commanded[0] == spec.joint_limit_rad
    assert np.all(rig.commanded[1:] == 0.0)
    lo, hi = spec.actuator.stiffness_range_nm_per_rad
    assert np.all((rig.stiffness >= lo) & (rig.stiffness <= hi)) and np.all(rig.damping > 0)
    assert np.all(np.isfinite(rig.data.qpos))


def test_sensor_disturbances():
    spec = SnakeSpec()
    dists = [ChannelDropout(channel="pressure", prob=1.0), Spikes(channel="current", rate_hz=80.0, magnitude=7.0),
             BiasDrift(channel="qd", rate_per_s=1.0), DisabledModule(link=4, mode="dead_sensor")]
    rig = Rig(build_scene(SceneParams(walls=False), spec), disturbances=dists, sensor_noise=False)
    obs = _wave(spec, rig, n=80)
    assert np.all(np.isnan(obs.pressure))
    assert np.all(np.abs(obs.current[np.isfinite(obs.current)]) > 6.0)
    assert not obs.module_ok[4] and obs.module_ok.sum() == spec.n_links - 1
    assert np.isnan(obs.q[4]) and np.isnan(obs.accel[4]).all()
    assert np.nanmean(obs.qd - rig.data.qvel[rig.joint_dadr]) == pytest.approx(rig.t, abs=0.02)


def test_noise_disturbance_scales_noise():
    spec = SnakeSpec()
    base = Rig(build_scene(SceneParams(walls=False), spec), seed=3)
    noisy = Rig(build_scene(SceneParams(walls=False), spec), seed=3, disturbances=[SensorNoise(scale=5.0)])
    e0 = np.std(base.observe().current - base.motor.current(base.data.actuator_force, base.data.qvel[base.joint_dadr]))
    e1 = np.std(noisy.observe().current - noisy.motor.current(noisy.data.actuator_force, noisy.data.qvel[noisy.joint_dadr]))
    assert e1 > 3 * e0


def test_locked_module_holds_its_angle():
    spec = SnakeSpec()
    rig = Rig(build_scene(SceneParams(walls=False), spec), disturbances=[DisabledModule(link=5, mode="locked", start_s=0.5)])
    tr = run_traversal(rig, OpenLoopSerpenoid(), config=LoopConfig(time_limit_s=3.0))
    q5 = tr.log["q"][tr.log["t"] > 1.0, 5]
    assert np.ptp(q5) < 0.02
    assert np.ptp(tr.log["q"][tr.log["t"] > 1.0, 6]) > 0.3


def test_yaw_impulse_and_load_push_move_the_body():
    spec = SnakeSpec()
    def heading_change(dists):
        rig = Rig(build_scene(SceneParams(walls=False), spec), disturbances=dists, sensor_noise=False)
        tr = run_traversal(rig, OpenLoopSerpenoid(amplitude_rad=0.0), config=LoopConfig(time_limit_s=2.0))
        return np.degrees(np.mean(tr.log["link_pose"][-1, :, 2] - tr.log["link_pose"][0, :, 2]))
    assert abs(heading_change([])) < 0.01
    dh = heading_change([YawImpulse(start_s=0.5, end_s=1.0, angle_deg=12.0)])
    assert 6.0 < dh < 18.0
    rig = Rig(build_scene(SceneParams(walls=False), spec), disturbances=[LoadPush(start_s=0.2, end_s=0.7, link=8, force_n=30.0)])
    tr = run_traversal(rig, OpenLoopSerpenoid(amplitude_rad=0.0), config=LoopConfig(time_limit_s=1.5))
    assert abs(tr.log["link_pose"][-1, 8, 1] - tr.log["link_pose"][0, 8, 1]) > 0.005


def test_disturbances_round_trip_and_reject_bad_input():
    for d in (YawImpulse(), LoadPush(force_n=3.0), ChannelDropout(channel="accel", prob=0.5, mode="zero")):
        assert disturbance_from_dict(d.to_dict()) == d
    with pytest.raises(SpecError, match="channel"):
        ChannelDropout(channel="lidar")
    with pytest.raises(SpecError, match="kind"):
        disturbance_from_dict({"kind": "meteor"})
    with pytest.raises(SpecError, match="prob"):
        ChannelDropout(prob=2.0)
