"""Proprioceptive fields: causality, exact fields from synthetic streams, NaN safety, calibration."""

import json

import numpy as np
import pytest
import scipy.signal

from snakeop.core.contract import Observation
from snakeop.core.spec import SnakeSpec
from snakeop.operator.fields import (
    CHANNELS, GRAVITY_M_S2, N_CHANNELS, VALUE_CHANNELS, Biquad, Calibration, FieldBuilder,
    butterworth_lowpass, interpolation_matrix, normalisation_constants,
)

SPEC = SnakeSpec()
NJ, NL, NP = SPEC.n_joints, SPEC.n_links, len(SPEC.strip_names)
CH = {c: i for i, c in enumerate(CHANNELS)}


def obs(t=0.0, q=None, qd=None, current=None, accel=None, pressure=None, ok=None):
    return Observation(
        t=t,
        q=np.zeros(NJ) if q is None else np.asarray(q, float),
        qd=np.zeros(NJ) if qd is None else np.asarray(qd, float),
        current=np.full(NJ, SPEC.actuator.no_load_current_a) if current is None else np.asarray(current, float),
        accel=np.tile([0.0, 0.0, GRAVITY_M_S2], (NL, 1)) if accel is None else np.asarray(accel, float),
        pressure=np.full(NP, SPEC.sensors.pressure_offset_n) if pressure is None else np.asarray(pressure, float),
        module_ok=np.ones(NL, bool) if ok is None else np.asarray(ok, bool),
    )


def random_obs(rng, t):
    return obs(t, q=rng.normal(0, 0.5, NJ), qd=rng.normal(0, 1, NJ), current=rng.normal(0, 0.4, NJ),
               accel=rng.normal(0, 3, (NL, 3)) + [0, 0, 9.8], pressure=rng.uniform(0, 10, NP))


def test_channel_layout():
    assert N_CHANNELS == 2 * len(VALUE_CHANNELS)
    fb = FieldBuilder(SPEC)
    w = fb.update(obs())
    assert w.shape == (N_CHANNELS, 32, 20) and w.dtype == np.float32
    assert fb.shape == (N_CHANNELS, 32, 20)


def test_causality_future_samples_never_change_past_fields():
    rng = np.random.default_rng(0)
    stream = [random_obs(rng, 0.0125 * k) for k in range(40)]
    alt = list(stream)
    for k in range(25, 40):  # a different future from tick 25 on
        alt[k] = random_obs(rng, 0.0125 * k)
    a, b = FieldBuilder(SPEC), FieldBuilder(SPEC)
    for k in range(40):
        wa = a.update(stream[k]).copy()
        wb = b.update(alt[k]).copy()
        if k < 25:
            np.testing.assert_array_equal(wa, wb)
        else:
            assert not np.array_equal(wa[:, :, -1], wb[:, :, -1])
            # the part of the window older than the divergence is still identical
            n_old = 20 - (k - 25 + 1)
            if n_old > 0:
                np.testing.assert_array_equal(wa[:, :, :n_old], wb[:, :, :n_old])


def test_ring_buffer_order_and_initially_missing():
    fb = FieldBuilder(SPEC, window=5)
    for k in range(8):
        w = fb.update(obs(q=np.full(NJ, 0.01 * (k + 1))))
        exp = [0.01 * (j + 1) / SPEC.joint_limit_rad for j in range(k - 4, k + 1)]
        got = w[CH["curvature"], 10]
        np.testing.assert_allclose(got, [e if e > 0 else 0.0 for e in exp], rtol=1e-6)
        np.testing.assert_array_equal(w[CH["curvature_mask"], 10], [1.0 if e > 0 else 0.0 for e in exp])
        np.testing.assert_array_equal(fb.latest, w[:, :, -1])
    fb.reset()
    assert not fb.window_view().any()


def test_constant_curvature_gives_exact_value_with_encoder_offset_removed():
    kappa = 3.0  # 1/m
    offs = np.linspace(-0.02, 0.03, NJ)
    cal = Calibration.default(SPEC)
    cal = Calibration(cal.no_load_current_a, tuple(offs), cal.pressure_offset_n, cal.accel_static_m_s2)
    fb = FieldBuilder(SPEC, cal)
    w = fb.update(obs(q=kappa * SPEC.link_length_m + offs, qd=np.full(NJ, 0.5)))
    scale = normalisation_constants(SPEC)["curvature_scale_m"]
    np.testing.assert_allclose(w[CH["curvature"], :, -1], kappa * scale, rtol=1e-6)
    np.testing.assert_allclose(w[CH["curvature"], :, -1] / scale, kappa, rtol=1e-6)  # back to 1/m
    np.testing.assert_allclose(w[CH["curvature_rate"], :, -1], 0.5 / SPEC.actuator.speed_limit_rad_s, rtol=1e-6)
    np.testing.assert_array_equal(w[CH["curvature_mask"], :, -1], 1.0)


def test_current_dead_band_and_normalisation():
    i_cont = SPEC.actuator.continuous_torque_nm / SPEC.actuator.torque_per_amp_nm
    i0 = SPEC.actuator.no_load_current_a
    cur = np.where(np.arange(NJ) % 2 == 0, i0 + 0.3, -(i0 + 0.3))
    fb = FieldBuilder(SPEC)
    w = fb.update(obs(current=cur))
    # joints sit on grid points when n_s = 33: joint i at s = (i+1)/16 = grid index 2(i+1)
    fb33 = FieldBuilder(SPEC, n_s=33)
    w33 = fb33.update(obs(current=cur))
    np.testing.assert_allclose(w33[CH["current"], 2 * (np.arange(NJ) + 1), -1], np.sign(cur) * 0.3 / i_cont, rtol=1e-5)
    w0 = FieldBuilder(SPEC).update(obs(current=np.full(NJ, 0.5 * i0)))  # inside the dead band
    assert not w0[CH["current"]].any()
    assert np.all(np.abs(w[CH["current"], :, -1]) <= 0.3 / i_cont + 1e-6)


def test_single_pressed_strip_peaks_at_its_s():
    k = 3  # 4th instrumented link
    link = SPEC.instrumented_links[k]
    p = np.full(NP, SPEC.sensors.pressure_offset_n)
    force = 7.5
    p[SPEC.strip_names.index(f"strip{link}_left")] += force
    fb = FieldBuilder(SPEC, n_s=33)  # link centres (2m+1)/32 are grid points
    w = fb.update(obs(pressure=p))
    s = fb.grid_s
    pr = w[CH["pressure"], :, -1]
    j = int(np.argmax(pr))
    assert s[j] == pytest.approx(SPEC.link_s[link])
    assert pr[j] == pytest.approx(force / SPEC.sensors.max_safe_skin_load_n, rel=1e-6)
    imb = w[CH["pressure_imbalance"], :, -1]
    assert imb[j] == pytest.approx(force / SPEC.sensors.max_safe_skin_load_n, rel=1e-6)  # left > right
    # linear fall-off to zero at the neighbouring instrumented links
    for nb in (k - 1, k + 1):
        jn = int(np.argmin(np.abs(s - SPEC.link_s[SPEC.instrumented_links[nb]])))
        assert pr[jn] == pytest.approx(0.0, abs=1e-7)
    # the same on the default 32-point grid: the peak is the grid point nearest the strip
    w32 = FieldBuilder(SPEC).update(obs(pressure=p))
    g32 = np.linspace(0, 1, 32)
    assert int(np.argmax(w32[CH["pressure"], :, -1])) == int(np.argmin(np.abs(g32 - SPEC.link_s[link])))


def test_biquad_matches_scipy_butterworth():
    b, a = butterworth_lowpass(15.0, 80.0)
    bs, as_ = scipy.signal.butter(2, 15.0, fs=80.0)
    np.testing.assert_allclose(b, bs, rtol=1e-12)
    np.testing.assert_allclose(a, as_, rtol=1e-12)
    rng = np.random.default_rng(1)
    x = rng.normal(size=(100, 4)) + 2.0
    f = Biquad(b, a, (4,))
    got = np.stack([f.step(x[t], np.ones(4, bool)).copy() for t in range(100)])
    zi = scipy.signal.lfilter_zi(bs, as_)
    ref = np.stack([scipy.signal.lfilter(bs, as_, x[:, c], zi=zi * x[0, c])[0] for c in range(4)], axis=1)
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-12)


def test_acceleration_channel_is_dynamic_magnitude_over_g():
    dyn = np.zeros((NL, 3))
    dyn[:, 0] = 3.0
    dyn[:, 1] = 4.0  # |a_dyn| = 5 m/s^2
    fb = FieldBuilder(SPEC)
    for _ in range(3):
        w = fb.update(obs(accel=np.tile([0, 0, GRAVITY_M_S2], (NL, 1)) + dyn))
    np.testing.assert_allclose(w[CH["accel"], :, -1], 5.0 / GRAVITY_M_S2, rtol=1e-6)
    # a one-sample spike is attenuated by the low-pass
    fb = FieldBuilder(SPEC)
    fb.update(obs())
    spike = np.tile([0, 0, GRAVITY_M_S2], (NL, 1)) + [20.0, 0, 0]
    w = fb.update(obs(accel=spike))
    b, _ = butterworth_lowpass(15.0, 80.0)
    np.testing.assert_allclose(w[CH["accel"], :, -1], b[0] * 20.0 / GRAVITY_M_S2, rtol=1e-6)


def test_nan_and_inf_samples_are_masked_never_propagated():
    fb = FieldBuilder(SPEC, n_s=33)
    rng = np.random.default_rng(2)
    for t in range(30):
        o = random_obs(rng, t)
        o.q[3] = np.nan
        o.qd[3] = np.inf
        o.current[3] = -np.inf
        o.accel[7, 1] = np.nan
        o.pressure[:] = np.nan if t % 3 == 0 else o.pressure
        w = fb.update(o)
        assert np.all(np.isfinite(w))
    node = 2 * (3 + 1)  # grid index of joint 3
    for c in ("curvature", "curvature_rate", "current"):
        assert w[CH[c + "_mask"], node, -1] == 0.0
        assert w[CH[c], node, -1] == 0.0
        assert w[CH[c + "_mask"], node + 1, -1] == pytest.approx(0.5)
        # next to a dead node the field takes the valid neighbour's value only
        assert w[CH[c], node + 1, -1] == pytest.approx(w[CH[c], node + 2, -1], rel=1e-6)
    assert w[CH["accel_mask"], 15, -1] == 0.0  # link 7 at s = 15/32
    pm = w[CH["pressure_mask"]]
    assert np.all(pm[:, -1] == 1.0) and np.all(pm[:, -3] == 0.0)  # t=27 all NaN: masked everywhere


def test_dead_module_masks_its_joint_accelerometer_and_strips():
    ok = np.ones(NL, bool)
    ok[4] = False  # module 4 hosts joint 3, accelerometer 4, strips on link 4
    fb = FieldBuilder(SPEC, n_s=33)
    rng = np.random.default_rng(3)
    o = random_obs(rng, 0)
    o.module_ok = ok
    w = fb.update(o)
    assert w[CH["curvature_mask"], 8, -1] == 0.0
    assert w[CH["accel_mask"], 9, -1] == 0.0  # link 4 centre 9/32
    assert w[CH["pressure_mask"], 9, -1] == 0.0
    assert w[CH["pressure_mask"], 5, -1] == 1.0
    # the dead module's garbage does not leak: changing it changes nothing
    o2 = random_obs(np.random.default_rng(3), 0)
    o2.module_ok = ok
    o2.q[3] += 1.0
    o2.accel[4] += 50.0
    o2.pressure[SPEC.strip_names.index("strip4_left")] += 30.0
    np.testing.assert_array_equal(FieldBuilder(SPEC, n_s=33).update(o2), w)


def test_interpolation_matrix_reproduces_linear_functions():
    xs = np.array([0.1, 0.3, 0.35, 0.9])
    g = np.linspace(0, 1, 11)
    wm = interpolation_matrix(xs, g)
    np.testing.assert_allclose(wm.sum(1), 1.0)
    v = 2 * xs - 1
    np.testing.assert_allclose(wm @ v, np.interp(g, xs, v))


def test_calibration_fit_recovers_offsets_and_round_trips(tmp_path):
    rng = np.random.default_rng(4)
    i0 = rng.uniform(0.03, 0.09, NJ)
    drift = rng.uniform(-0.01, 0.01, NJ)
    p0 = rng.uniform(0.2, 0.6, NP)
    a0 = np.tile([0.1, -0.2, 9.75], (NL, 1))
    obss, cmd = [], []
    for k in range(400):
        qc = 0.05 * np.sin(0.1 * k + 0.6 * np.arange(NJ))
        p = p0 + rng.normal(0, 0.01, NP)
        if k % 50 == 0:
            p[k % NP] += 8.0  # an occasional touch, excluded from the offset
        obss.append(obs(q=qc + drift, current=np.where(k % 2, 1, -1) * i0, accel=a0 + rng.normal(0, 0.01, (NL, 3)),
                        pressure=p))
        cmd.append(qc)
    obss[5].current[2] = np.nan
    cal = Calibration.fit(SPEC, obss, commanded_q=np.array(cmd))
    np.testing.assert_allclose(cal.no_load_current_a, i0, rtol=1e-9)
    np.testing.assert_allclose(cal.encoder_offset_rad, drift, atol=1e-12)
    np.testing.assert_allclose(cal.pressure_offset_n, p0, atol=3e-3)
    np.testing.assert_allclose(cal.accel_static_m_s2, a0, atol=3e-3)
    path = cal.save(tmp_path / "cal.json")
    assert Calibration.load(path) == cal
    data = json.loads(path.read_text())
    data["bogus"] = 1
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match="unknown key"):
        Calibration.load(path)
    with pytest.raises(ValueError, match="commanded_q"):
        Calibration.fit(SPEC, obss, commanded_q=np.zeros((3, NJ)))


def test_wrong_shapes_are_rejected():
    fb = FieldBuilder(SPEC)
    bad = obs()
    bad.accel = np.zeros((NL, 2))
    with pytest.raises(ValueError, match="accel"):
        fb.update(bad)
    with pytest.raises(ValueError, match="window"):
        FieldBuilder(SPEC, window=0)
    with pytest.raises(ValueError, match="cutoff_hz"):
        FieldBuilder(SPEC, accel_cutoff_hz=50.0)


def test_one_sided_strips_have_no_imbalance_channel():
    from snakeop.core.spec import SensorSpec

    spec = SnakeSpec(sensors=SensorSpec(pressure_strip_sides=("left",)))
    fb = FieldBuilder(spec, n_s=33)
    p = np.full(len(spec.strip_names), spec.sensors.pressure_offset_n)
    p[2] += 5.0  # strip on link 4
    o = obs(pressure=p)
    w = fb.update(o)
    assert w[CH["pressure"], 9, -1] == pytest.approx(5.0 / spec.sensors.max_safe_skin_load_n, rel=1e-6)
    assert not w[CH["pressure_imbalance"]].any() and not w[CH["pressure_imbalance_mask"]].any()


def test_fields_equal_np_interp_of_node_values():
    rng = np.random.default_rng(9)
    o = random_obs(rng, 0)
    fb = FieldBuilder(SPEC)
    w = fb.update(o)
    g = fb.grid_s
    np.testing.assert_allclose(w[CH["curvature"], :, -1], np.interp(g, SPEC.joint_s, o.q / SPEC.joint_limit_rad),
                               rtol=1e-5, atol=1e-6)
    inst = list(SPEC.instrumented_links)
    p = (o.pressure - SPEC.sensors.pressure_offset_n).reshape(-1, 2)
    ref = np.interp(g, np.asarray(SPEC.link_s)[inst], p.sum(1) / SPEC.sensors.max_safe_skin_load_n)
    np.testing.assert_allclose(w[CH["pressure"], :, -1], ref, rtol=1e-5, atol=1e-6)
    ref = np.interp(g, np.asarray(SPEC.link_s)[inst], (p[:, 0] - p[:, 1]) / SPEC.sensors.max_safe_skin_load_n)
    np.testing.assert_allclose(w[CH["pressure_imbalance"], :, -1], ref, rtol=1e-5, atol=1e-6)


from hypothesis import given, settings, strategies as st  # noqa: E402


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), frac=st.floats(0.0, 1.0), dead=st.lists(st.integers(0, NL - 1), max_size=4))
def test_any_pattern_of_nan_inf_and_dead_modules_gives_finite_fields(seed, frac, dead):
    rng = np.random.default_rng(seed)
    fb = FieldBuilder(SPEC)
    for t in range(6):
        o = random_obs(rng, t)
        for name in ("q", "qd", "current", "accel", "pressure"):
            a = getattr(o, name)
            bad = rng.random(a.shape) < frac
            a[bad] = rng.choice([np.nan, np.inf, -np.inf, 1e308], size=int(bad.sum()))
        o.module_ok[dead] = False
        w = fb.update(o)
        assert np.all(np.isfinite(w))
        masks = w[len(VALUE_CHANNELS):]
        assert np.all((masks >= 0) & (masks <= 1 + 1e-6))
        # where a mask is 0 its value is 0 (nothing leaks from missing samples)
        assert np.all(w[:len(VALUE_CHANNELS)][masks == 0] == 0)


def _mirrored(o):
    """The same state seen in a scene mirrored left to right: angles, rates and torques
    negated, the lateral accelerometer axis negated, the left and right strips swapped."""
    side = np.array(SPEC.strip_sides)
    p = np.asarray(o.pressure, float).copy()
    left, right = np.flatnonzero(side == "left"), np.flatnonzero(side == "right")
    p[left], p[right] = o.pressure[right], o.pressure[left]
    acc = np.asarray(o.accel, float).copy()
    acc[:, 1] *= -1
    return Observation(t=o.t, q=-np.asarray(o.q), qd=-np.asarray(o.qd), current=-np.asarray(o.current), accel=acc,
                       pressure=p, module_ok=o.module_ok)


def test_the_field_of_a_mirrored_state_is_the_mirrored_field():
    from snakeop.operator.fields import MIRROR_ODD_CHANNELS, mirror_window

    rng = np.random.default_rng(5)
    a, b = FieldBuilder(SPEC, window=24), FieldBuilder(SPEC, window=24)
    for k in range(30):  # the accelerometer filter's state is mirrored along with its input
        o = random_obs(rng, 0.0125 * k)
        wa, wb = a.update(o), b.update(_mirrored(o))
    np.testing.assert_allclose(wb, mirror_window(wa), rtol=0, atol=1e-6)
    assert {VALUE_CHANNELS[i] for i in MIRROR_ODD_CHANNELS} == {"curvature", "curvature_rate", "current",
                                                                "pressure_imbalance"}
    # the odd channels are not all zero here, so the check above is not vacuous
    assert all(np.abs(wa[i]).max() > 0.01 for i in MIRROR_ODD_CHANNELS)
    batch = np.stack([wa, wb])
    np.testing.assert_array_equal(mirror_window(mirror_window(batch)), batch)
    with pytest.raises(ValueError, match="mirror_window needs"):
        mirror_window(np.zeros((3, 32, 20)))
