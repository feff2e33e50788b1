"""Tests of snakeop.serpenoid against closed forms and independent implementations."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.integrate
import scipy.special
from hypothesis import given, settings
from hypothesis import strategies as st

from snakeop.core.spec import ActuatorSpec, SnakeSpec
from snakeop.serpenoid import (
    CorrectedGait,
    FieldSampler,
    ImpedanceConfig,
    ImpedanceMap,
    OffsetAdapter,
    OffsetAdapterConfig,
    SaturationLimits,
    SerpenoidParams,
    TaskCommand,
    WaveFamily,
    axial_projection_factor,
    body_curve,
    choose_nominal_gait,
    envelope_width,
    heading_amplitude,
    joint_angles,
    joint_imbalance,
    joint_inertia_kgm2,
    mean_axis_angle,
    no_slip_speed,
    sample_field,
    sat,
    sat_derivative,
    waves_on_body,
)

SPEC = SnakeSpec()
NJ = SPEC.n_joints
L = SPEC.link_length_m


# ---- independent reference implementations -------------------------------------------------
def ref_curve(q: np.ndarray, ell: float) -> np.ndarray:
    """Forward kinematics by chaining 2-D rigid transforms, one link at a time."""
    pts = [np.zeros(2)]
    R = np.eye(2)
    p = np.zeros(2)
    for k in range(len(q) + 1):
        if k > 0:
            c, s = math.cos(q[k - 1]), math.sin(q[k - 1])
            R = R @ np.array([[c, -s], [s, c]])
        p = p + R @ np.array([-ell, 0.0])
        pts.append(p.copy())
    return np.array(pts)


def ref_envelope(params: SerpenoidParams, spec: SnakeSpec, n: int = 1500) -> float:
    """Dense-sampled envelope with a loop FK and a rotation of the points into the axis frame."""
    best = 0.0
    for t in np.arange(n) * params.period_s / n:
        q = np.array([params.amplitude_rad * math.sin(params.omega_rad_s * t + i * params.phase_lag_rad)
                      for i in range(spec.n_joints)]) + params.offsets(spec.n_joints)
        pts = ref_curve(q, spec.link_length_m)
        a = float(mean_axis_angle(params, t, spec.n_joints))
        rot = np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])
        lat = (pts @ rot.T)[:, 1]
        best = max(best, lat.max() - lat.min())
    return best + spec.diameter_m


# ---- Eq. 1 ----------------------------------------------------------------------------------
def test_params_validation_and_from_spec():
    p = SerpenoidParams.from_spec(SPEC)
    assert (p.amplitude_rad, p.phase_lag_rad) == (0.5, -0.6)
    assert p.omega_rad_s == pytest.approx(2 * math.pi * 0.5)
    assert p.period_s == pytest.approx(2.0)
    for kw, name in ((dict(amplitude_rad=-0.1), "amplitude_rad"), (dict(omega_rad_s=0.0), "omega_rad_s"),
                     (dict(phase_lag_rad=4.0), "phase_lag_rad"), (dict(amplitude_rad=float("nan")), "amplitude_rad")):
        args = dict(amplitude_rad=0.5, omega_rad_s=3.0, phase_lag_rad=-0.6) | kw
        with pytest.raises(ValueError, match=name):
            SerpenoidParams(**args)
    with pytest.raises(ValueError, match="offsets_rad"):
        SerpenoidParams(0.5, 3.0, -0.6, offsets_rad=[0.0, 2.0])
    with pytest.raises(ValueError, match="unknown key"):
        SerpenoidParams.from_dict({"amplitude_rad": 0.5, "omega_rad_s": 3.0, "phase_lag_rad": -0.6, "A": 1})
    q = SerpenoidParams(0.5, 3.0, -0.6, offsets_rad=np.linspace(-0.1, 0.1, NJ))
    assert isinstance(q.offsets_rad, tuple)
    assert SerpenoidParams.from_dict(q.to_dict()) == q
    with pytest.raises(ValueError, match="n_joints"):
        q.offsets(NJ - 1)


def test_joint_angles_matches_eq1_and_travels_head_to_tail():
    b = np.linspace(-0.05, 0.05, NJ)
    p = SerpenoidParams(0.7, 2.0, -0.6, offsets_rad=b)
    t = np.linspace(0.0, 5.0, 41)
    q = joint_angles(p, t, NJ)
    assert q.shape == (41, NJ) and joint_angles(p, 1.3, NJ).shape == (NJ,)
    for n, tn in enumerate(t):
        for i in range(NJ):
            assert q[n, i] == pytest.approx(0.7 * math.sin(2.0 * tn + i * -0.6) + b[i], abs=1e-14)
    # phi < 0: joint i+1 repeats joint i's motion |phi|/omega later (wave head -> tail).
    p0 = SerpenoidParams(0.7, 2.0, -0.6)
    lag = 0.6 / 2.0
    assert np.allclose(joint_angles(p0, t + lag, NJ)[:, 1:], joint_angles(p0, t, NJ)[:, :-1], atol=1e-13)


def test_body_curve_fk_against_chained_transforms_and_circle():
    p = SerpenoidParams(0.8, 2.0, -0.7, offsets_rad=np.full(NJ, 0.03))
    for t in (0.0, 0.37, 2.1):
        pts = body_curve(p, t, SPEC)
        assert pts.shape == (SPEC.n_links + 1, 2)
        assert np.allclose(pts, ref_curve(joint_angles(p, t, NJ), L), atol=1e-14)
        assert np.allclose(np.linalg.norm(np.diff(pts, axis=0), axis=1), L, atol=1e-14)
    assert body_curve(p, np.array([0.0, 1.0]), SPEC).shape == (2, SPEC.n_links + 1, 2)
    straight = body_curve(SerpenoidParams(0.0, 1.0, -0.6), 0.3, SPEC)
    assert np.allclose(straight, np.c_[-L * np.arange(SPEC.n_links + 1), np.zeros(SPEC.n_links + 1)], atol=1e-15)
    # constant joint angle b: all vertices on a circle of radius l / (2 sin(b/2)).
    bb = 0.2
    arc = body_curve(SerpenoidParams(0.0, 1.0, -0.6, offsets_rad=np.full(NJ, bb)), 0.0, SPEC)
    r = L / (2 * math.sin(bb / 2))
    centre = np.array([-L / 2, -(L / 2) / math.tan(bb / 2)])  # equidistant from P0 and P1, on the turning side
    assert np.allclose(np.linalg.norm(arc - centre, axis=1), r, rtol=1e-12)


def test_heading_wave_decomposition_defines_the_mean_axis():
    A, w, phi = 0.6, 2.5, -0.7
    p = SerpenoidParams(A, w, phi)
    t = np.linspace(0, 3, 17)
    q = joint_angles(p, t, NJ)
    theta = np.concatenate([np.zeros((t.size, 1)), np.cumsum(q, axis=1)], axis=1)  # link headings
    k = np.arange(SPEC.n_links)
    rel = theta - mean_axis_angle(p, t, NJ)[:, None]
    expect = -A / (2 * math.sin(phi / 2)) * np.cos(w * t[:, None] + (k - 0.5) * phi)
    assert np.allclose(rel, expect, atol=1e-12)
    assert heading_amplitude(p) == pytest.approx(A / (2 * abs(math.sin(phi / 2))))


def test_envelope_width_limits_monotonicity_and_dense_reference():
    assert envelope_width(SerpenoidParams(0.0, 3.0, -0.6), SPEC) == pytest.approx(SPEC.diameter_m, abs=1e-15)
    assert envelope_width(SerpenoidParams(1e-6, 3.0, -0.6), SPEC) - SPEC.diameter_m < 1e-5
    for phi in (-0.4, -0.6, -1.0, -1.6):
        s2 = 2 * abs(math.sin(phi / 2))
        amps = np.linspace(0.0, min(1.7, 1.9 * s2), 25)
        w = [envelope_width(SerpenoidParams(a, 3.0, phi), SPEC) for a in amps]
        assert np.all(np.diff(w) > 0), phi
    for p in (SerpenoidParams.from_spec(SPEC), SerpenoidParams(0.9, 1.0, -1.1),
              SerpenoidParams(0.4, 2.0, -0.5, offsets_rad=np.linspace(-0.05, 0.08, NJ))):
        assert envelope_width(p, SPEC) == pytest.approx(ref_envelope(p, SPEC), rel=2e-5)


@pytest.mark.parametrize("alpha", [0.3, 0.8, 1.4])
def test_envelope_width_approaches_continuous_serpenoid(alpha):
    long = SnakeSpec(n_links=64)
    phi = -0.3
    p = SerpenoidParams(alpha * 2 * abs(math.sin(phi / 2)), 1.0, phi)
    cont = math.pi * long.link_length_m * scipy.special.struve(0, alpha) / abs(phi)
    assert envelope_width(p, long) - long.diameter_m == pytest.approx(cont, rel=5e-3)


def test_waves_on_body():
    assert waves_on_body(SerpenoidParams(0.5, 3.0, -0.6), 15) == pytest.approx(15 * 0.6 / (2 * math.pi))
    assert waves_on_body(SerpenoidParams(0.5, 3.0, 2 * math.pi / 15), 15) == pytest.approx(1.0)


def test_axial_projection_factor_is_bessel_j0():
    a = np.linspace(0.0, 2.5, 26)
    assert np.allclose(axial_projection_factor(a), scipy.special.j0(a), atol=1e-14)
    small = 0.05
    series = 1 - small**2 / 4 + small**4 / 64 - small**6 / 2304
    assert axial_projection_factor(small) == pytest.approx(series, abs=1e-14)


def test_no_slip_speed_closed_form_and_numerical_integration():
    phi, w = -0.6, 3.0
    base = L * w / abs(phi)
    assert no_slip_speed(SerpenoidParams(1e-4, w, phi), SPEC) == pytest.approx(base, rel=1e-8)
    assert no_slip_speed(SerpenoidParams(0.0, w, phi), SPEC) == pytest.approx(base, rel=1e-15)
    assert no_slip_speed(SerpenoidParams(0.5, w, -phi), SPEC) < 0  # phi > 0: tail first
    with pytest.raises(ValueError, match="phase_lag_rad"):
        no_slip_speed(SerpenoidParams(0.5, w, 0.0), SPEC)
    for A in (0.2, 0.5, 0.9):
        p = SerpenoidParams(A, w, phi)
        alpha = heading_amplitude(p)
        # arc length per wave projected on the axis, by quadrature of the continuous track
        proj, _ = scipy.integrate.quad(lambda x: math.cos(alpha * math.sin(x)), 0.0, 2 * math.pi, epsabs=1e-13)
        assert no_slip_speed(p, SPEC) == pytest.approx(base * proj / (2 * math.pi), rel=1e-10)


def test_no_slip_projection_from_forward_kinematics():
    # 8 links per wave: the chord over one wave of the FK body is its axial projection.
    phi = -2 * math.pi / 8
    for A in (0.3, 0.7):
        p = SerpenoidParams(A, 2.0, phi)
        ratios = []
        for t in np.linspace(0, p.period_s, 13):
            pts = body_curve(p, t, SPEC)
            ratios += [np.linalg.norm(pts[k + 8] - pts[k]) / (8 * L) for k in range(SPEC.n_links - 7)]
        v = no_slip_speed(p, SPEC)
        assert np.allclose(np.array(ratios) * L * 2.0 / abs(phi), v, rtol=1e-6)


# ---- task command ---------------------------------------------------------------------------
def test_task_command_validation():
    with pytest.raises(ValueError, match="forward_speed_m_s"):
        TaskCommand(0.0)
    with pytest.raises(ValueError, match="phase_lag_range_rad"):
        WaveFamily(phase_lag_range_rad=(-0.5, 0.5))
    with pytest.raises(ValueError, match="amplitude_range_rad"):
        WaveFamily(amplitude_range_rad=(0.8, 0.2))
    with pytest.raises(ValueError, match="frequency_range_hz"):
        WaveFamily(frequency_range_hz=(0.0, 1.0))
    fam = TaskCommand.from_spec(SPEC, 0.05).wave_family
    assert fam == WaveFamily.around_spec(SPEC)
    assert fam.amplitude_range_rad[0] < SPEC.gait.amplitude_rad < fam.amplitude_range_rad[1]
    assert fam.phase_lag_range_rad[0] < SPEC.gait.phase_lag_rad < fam.phase_lag_range_rad[1]


FAM = WaveFamily(amplitude_range_rad=(0.02, 1.0), phase_lag_range_rad=(-1.5, -0.3), frequency_range_hz=(0.1, 1.5))


@pytest.mark.parametrize("width", [0.08, 0.1, 0.15])
def test_choose_nominal_gait_fits_meets_speed_and_is_largest(width):
    task = TaskCommand(0.05, FAM)
    p = choose_nominal_gait(task, SPEC, passage_width_m=width, n_phase=9)
    assert envelope_width(p, SPEC) <= width + 1e-12
    assert no_slip_speed(p, SPEC) == pytest.approx(0.05, rel=1e-9)
    assert FAM.amplitude_range_rad[0] <= p.amplitude_rad <= FAM.amplitude_range_rad[1]
    # brute force over the same phase grid: no feasible amplitude is larger
    best = 0.0
    for phi in np.linspace(*FAM.phase_lag_range_rad, 9):
        for a in np.linspace(*FAM.amplitude_range_rad, 200):
            q = SerpenoidParams(a, 1.0, phi)
            ok = envelope_width(q, SPEC) <= width and heading_amplitude(q) <= 1.95
            ok = ok and no_slip_speed(SerpenoidParams(a, 2 * math.pi * 1.5, phi), SPEC) >= 0.05
            if ok:
                best = max(best, a)
    assert p.amplitude_rad >= best - 1e-3
    if p.amplitude_rad < FAM.amplitude_range_rad[1] - 1e-3:  # width-limited: a bit more does not fit
        wider = SerpenoidParams(p.amplitude_rad + 1e-3, p.omega_rad_s, p.phase_lag_rad)
        assert envelope_width(wider, SPEC) > width


def test_choose_nominal_gait_unconstrained_slow_and_infeasible():
    p = choose_nominal_gait(TaskCommand(0.05, FAM), SPEC)
    assert p.amplitude_rad == pytest.approx(1.0)
    # tiny speed: the frequency is raised to the family's lowest, the speed then exceeds the task
    slow = choose_nominal_gait(TaskCommand(1e-4, FAM), SPEC)
    assert slow.frequency_hz == pytest.approx(0.1) and no_slip_speed(slow, SPEC) >= 1e-4
    with pytest.raises(ValueError, match="passage width"):
        choose_nominal_gait(TaskCommand(0.05, FAM), SPEC, passage_width_m=0.061)
    with pytest.raises(ValueError, match="speed"):
        # l omega_max / |phi|_min = 0.08 * pi / 0.3 = 0.84 m/s < 2 m/s even at zero amplitude
        choose_nominal_gait(TaskCommand(2.0, WaveFamily(frequency_range_hz=(0.1, 0.5))), SPEC)


# ---- saturation -----------------------------------------------------------------------------
LIM = SaturationLimits.from_spec(SPEC)


def test_saturation_limits_from_spec():
    assert LIM.limit_rad == pytest.approx(0.9 * 2.5 / 2.0)  # torque angle binds below joint_limit 1.2
    soft = SaturationLimits.from_spec(SPEC, stiffness_nm_per_rad=1.0)
    assert soft.limit_rad == pytest.approx(SPEC.joint_limit_rad)  # clearance binds
    assert SaturationLimits.from_spec(SPEC, clearance_limit_rad=0.7).limit_rad == pytest.approx(0.7)
    with pytest.raises(ValueError, match="clearance_limit_rad"):
        SaturationLimits.from_spec(SPEC, clearance_limit_rad=1.5)
    with pytest.raises(ValueError, match="torque_margin"):
        SaturationLimits.from_spec(SPEC, torque_margin=0.0)
    with pytest.raises(ValueError, match="knee"):
        SaturationLimits(1.0, knee=1.0)


def test_sat_identity_inside_strict_bounds_and_derivative():
    x0 = LIM.knee * LIM.limit_rad
    xi = np.linspace(-x0, x0, 101)
    assert np.array_equal(sat(xi, LIM), xi)
    big = np.array([1.0, 3.0, 50.0, 1e300, np.inf, -np.inf, -1e300])
    y = sat(big, LIM)
    assert np.all(np.abs(y) < LIM.limit_rad) and np.all(np.sign(y) == np.sign(big))
    assert sat(np.nan, LIM) == 0.0
    x = np.linspace(-4, 4, 4001)
    y = sat(x, LIM)
    assert np.all(np.diff(y) > 0) and np.allclose(sat(-x, LIM), -y)
    h = 1e-6
    xs = np.concatenate([np.linspace(-3, 3, 301), [x0 - 1e-3, x0 + 1e-3, -x0 + 2e-3]])
    fd = (sat(xs + h, LIM) - sat(xs - h, LIM)) / (2 * h)
    assert np.allclose(sat_derivative(xs, LIM), fd, atol=1e-8)
    d = sat_derivative(x, LIM)
    assert np.all((d > 0) & (d <= 1.0))
    assert np.all(sat_derivative(np.array([np.nan, np.inf]), LIM) == 0.0)


# ---- field sampling -------------------------------------------------------------------------
def test_sample_field_linear_interpolation():
    rng = np.random.default_rng(0)
    sg = np.sort(np.r_[0.0, rng.uniform(0, 1, 14), 1.0])
    u = rng.normal(size=(3, sg.size))
    js = np.asarray(SPEC.joint_s)
    out = sample_field(u, sg, js)
    assert out.shape == (3, NJ)
    for c in range(3):
        assert np.allclose(out[c], np.interp(js, sg, u[c]), atol=1e-14)
    lin = np.stack([2 * sg - 1, 0.3 * sg, -sg])
    assert np.allclose(sample_field(lin, sg, js), np.stack([2 * js - 1, 0.3 * js, -js]), atol=1e-14)
    assert np.allclose(sample_field(u, sg, sg), u)
    assert np.allclose(FieldSampler(sg, js)(u), out, atol=1e-15)
    un = u.copy()
    un[1, 3] = np.nan
    z = u.copy()
    z[1, 3] = 0.0
    assert np.allclose(sample_field(un, sg, js), sample_field(z, sg, js))
    with pytest.raises(ValueError, match="s_grid"):
        sample_field(u, sg[::-1], js)
    with pytest.raises(ValueError, match="field_values"):
        sample_field(u[:, :-1], sg, js)


# ---- corrected gait -------------------------------------------------------------------------
DT = SPEC.control_period_s


def test_corrected_gait_without_corrections_is_eq1():
    p = SerpenoidParams(0.5, 2 * math.pi * 0.5, -0.6, offsets_rad=np.linspace(-0.05, 0.05, NJ))
    g = CorrectedGait(SPEC, p)
    assert np.allclose(g.q_star, joint_angles(p, 0.0, NJ), atol=1e-14)
    for n in range(1, 400):
        q = g.step(DT)
        assert np.allclose(q, joint_angles(p, n * DT, NJ), atol=1e-10)


def test_corrected_gait_settles_on_eq3_with_constant_corrections():
    p = SerpenoidParams(0.5, 3.0, -0.6)
    g = CorrectedGait(SPEC, p, max_phase_rate=2.0, max_amp_rate=1.0)
    rng = np.random.default_rng(1)
    da = rng.uniform(-0.2, 0.2, NJ)
    dp = rng.uniform(-0.3, 0.3, NJ)
    for _ in range(800):  # 10 s, well past the rate-limited transition (14 * 0.3 / 2 = 2.1 s)
        g.step(DT, da, dp)
    # the settled command is Eq. 3 with the accumulated base phase in place of omega t
    expect = sat((0.5 + da) * np.sin(g.base_phase + np.arange(NJ) * (-0.6 + dp)), g.limits)
    assert np.allclose(g.q_star, expect, atol=1e-12)
    assert g.base_phase == pytest.approx((3.0 * 800 * DT) % (2 * math.pi), abs=1e-9)


def test_literal_eq3_jumps_but_accumulator_does_not():
    p = SerpenoidParams(0.5, 3.0, -0.6)
    g = CorrectedGait(SPEC, p)
    zero = np.zeros(NJ)
    for _ in range(100):
        g.step(DT, zero, zero)
    before = g.q_star.copy()
    dp = np.full(NJ, 0.3)
    after = g.step(DT, zero, dp)
    i = np.arange(NJ)
    t = 100 * DT
    naive = 0.5 * np.sin(3.0 * (t + DT) + i * (-0.6 + 0.3)) - 0.5 * np.sin(3.0 * t + i * -0.6)
    assert np.max(np.abs(naive)) > 5 * g.continuity_bound(DT)
    assert np.max(np.abs(after - before)) <= g.continuity_bound(DT) + 1e-12


vec = st.lists(st.floats(-2.0, 2.0, allow_nan=False), min_size=NJ, max_size=NJ)


@settings(max_examples=40, deadline=None)
@given(seq=st.lists(st.tuples(vec, vec, st.floats(0.5, 8.0), st.booleans(), st.floats(0.0, 1.2)),
                    min_size=2, max_size=25),
       hold=st.integers(1, 12))
def test_phase_continuity_bound_under_random_corrections(seq, hold):
    g = CorrectedGait(SPEC, SerpenoidParams(0.6, 3.0, -0.6), max_amp_rate=0.8, max_phase_rate=1.5,
                      max_delta_amp=1.0, max_delta_phase=1.0)
    prev = g.q_star.copy()
    for da, dp, omega, swap, amp in seq:
        if swap:  # change the nominal gait between steps too
            g.set_params(SerpenoidParams(amp, omega, -0.9, offsets_rad=np.full(NJ, 0.1)))
        for _ in range(hold):
            q = g.step(DT, np.array(da), np.array(dp), omega_rad_s=omega)
            bound = g.continuity_bound(DT, omega)
            assert np.max(np.abs(q - prev)) <= bound + 1e-12
            assert np.all(np.abs(q) < g.limits.limit_rad)
            prev = q


def test_corrected_gait_nan_inputs_and_amp_scale():
    g = CorrectedGait(SPEC, SerpenoidParams(0.5, 3.0, -0.6))
    h = CorrectedGait(SPEC, SerpenoidParams(0.5, 3.0, -0.6))
    bad = np.full(NJ, np.nan)
    for _ in range(50):
        assert np.array_equal(g.step(DT, bad, bad, offsets=bad * 0 + np.nan), h.step(DT))
    for _ in range(200):
        g.step(DT, amp_scale=0.5)
    assert np.allclose(g.amp, 0.25)
    with pytest.raises(ValueError, match="dt"):
        g.step(0.0)
    with pytest.raises(ValueError, match="delta_amp"):
        g.step(DT, np.zeros(3))
    ramp = CorrectedGait(SPEC, SerpenoidParams(0.5, 3.0, -0.6), max_amp_rate=0.5)
    ramp.reset(start_amplitude_rad=0.0)
    assert np.all(ramp.q_star == 0.0)
    ramp.step(DT)
    assert np.allclose(ramp.amp, 0.5 * DT)


# ---- offset adaptation ----------------------------------------------------------------------
def test_offset_adapter_ignores_short_contacts():
    period = 2.0
    ad = OffsetAdapter(NJ)
    m = np.zeros(NJ)
    m[4] = 1.0
    for n in range(int(0.9 * period / DT)):  # a full-scale contact shorter than one cycle
        b = ad.step(DT, m, period_s=period)
    for n in range(int(3 * period / DT)):
        b = ad.step(DT, np.zeros(NJ), period_s=period)
    assert np.array_equal(b, np.zeros(NJ))


def test_offset_adapter_persistent_contact_moves_b_and_stays_bounded():
    period = 2.0
    cfg = OffsetAdapterConfig()
    ad = OffsetAdapter(NJ, cfg)
    m = np.zeros(NJ)
    m[4], m[9] = 0.8, -0.6
    bs = []
    for n in range(int(30 * period / DT)):
        bs.append(ad.step(DT, m, period_s=period))
    bs = np.array(bs)
    # nothing moves before min_duration_cycles (plus the filter's rise) has passed
    t_first = np.flatnonzero(bs[:, 4] != 0)[0] * DT
    assert t_first >= cfg.min_duration_cycles * period
    assert bs[-1, 4] > 0 and bs[-1, 9] < 0  # the configured sign convention (+1)
    assert np.all(bs[:, [0, 1, 2, 3, 5, 6, 7, 8, 10, 11, 12, 13, 14]] == 0)
    assert np.max(np.abs(bs)) <= cfg.max_offset_rad + 1e-15
    assert bs[-1, 4] == pytest.approx(cfg.max_offset_rad)
    assert np.max(np.abs(np.diff(bs, axis=0))) <= cfg.max_rate_rad_s * DT + 1e-15
    flipped = OffsetAdapter(NJ, OffsetAdapterConfig(sign=-1))
    for n in range(int(10 * period / DT)):
        bf = flipped.step(DT, m, period_s=period)
    assert bf[4] < 0 and bf[9] > 0


def test_offset_adapter_hysteresis():
    period = 1.0
    cfg = OffsetAdapterConfig(enter_threshold=0.3, exit_threshold=0.15)
    ad = OffsetAdapter(NJ, cfg)
    m = np.zeros(NJ)
    m[2] = 0.6
    for _ in range(int(4 * period / DT)):
        ad.step(DT, m, period_s=period)
    assert ad.engaged[2]
    m[2] = 0.2  # between exit and enter: keeps adapting
    for _ in range(int(3 * period / DT)):
        b_mid = ad.step(DT, m, period_s=period)
    assert ad.engaged[2]
    m[2] = 0.05  # below exit: stops and holds
    for _ in range(int(3 * period / DT)):
        ad.step(DT, m, period_s=period)
    held = ad.offsets.copy()
    assert not ad.engaged[2] and held[2] > b_mid[2] - 1e-12
    for _ in range(200):
        ad.step(DT, m, period_s=period)
    assert np.array_equal(ad.offsets, held)
    with pytest.raises(ValueError, match="exit_threshold"):
        OffsetAdapterConfig(enter_threshold=0.2, exit_threshold=0.3)


def test_joint_imbalance_from_strips():
    names = SPEC.strip_names
    p = np.zeros(len(names))
    p[names.index("strip6_left")] = 9.0
    p[names.index("strip6_right")] = 3.0  # link 6: m = 0.5
    p[names.index("strip10_right")] = 0.5  # below the contact threshold: ignored
    m = joint_imbalance(p, SPEC)
    link_s = np.asarray(SPEC.link_s)[list(SPEC.instrumented_links)]
    link_m = np.zeros(len(link_s))
    link_m[3] = 0.5
    assert np.allclose(m, np.interp(SPEC.joint_s, link_s, link_m))
    # joints 5 (s = 6/16) and 6 (s = 7/16) lie 1/4 strip spacing (2/16) from link 6's centre 6.5/16
    assert m[5] == pytest.approx(0.375) and m[6] == pytest.approx(0.375) and m[0] == 0.0
    p[0] = np.nan
    assert np.all(np.isfinite(joint_imbalance(p, SPEC)))
    with pytest.raises(ValueError, match="pressure_n"):
        joint_imbalance(p[:-1], SPEC)


# ---- impedance ------------------------------------------------------------------------------
def test_impedance_nominal_map_ratio_and_bounds():
    m = ImpedanceMap(SPEC)
    act = SPEC.actuator
    k, c = m.gains(np.zeros(NJ))
    assert np.allclose(k, act.stiffness_nm_per_rad) and np.allclose(c, act.damping_nms_per_rad)
    J = joint_inertia_kgm2(SPEC)
    ell, r, mass = SPEC.link_length_m, SPEC.radius_m, SPEC.link_mass_kg
    assert J == pytest.approx(act.joint_armature_kgm2 + mass * (3 * r * r + ell * ell) / 12 + mass * ell * ell / 4)
    dk = np.linspace(-1, 1, 41)
    k, c = m.gains(dk)
    assert np.allclose(k, np.clip(10.0 * np.exp(dk), *act.stiffness_range_nm_per_rad))
    free = (c > act.damping_range_nms_per_rad[0]) & (c < act.damping_range_nms_per_rad[1])
    assert free.sum() > 10
    assert np.allclose(m.damping_ratio_of(k, c)[free], m.damping_ratio)
    assert np.all(np.diff(k) >= 0) and np.all(np.diff(c) >= 0)
    weird = np.array([np.nan, np.inf, -np.inf, 1e308, -1e308, 5.0])
    k, c = m.gains(weird, stiffness_scale=np.array([np.nan, np.inf, 0.0, 1e300, 1.0, -3.0]))
    assert np.all(np.isfinite(k)) and np.all(np.isfinite(c))
    lo, hi = act.stiffness_range_nm_per_rad
    assert np.all((k >= lo) & (k <= hi))
    assert k[0] == pytest.approx(act.stiffness_nm_per_rad)  # NaN -> nominal
    dlo, dhi = act.damping_range_nms_per_rad
    assert np.all((c >= dlo) & (c <= dhi))
    ks, _ = m.gains(np.zeros(3), stiffness_scale=0.5)
    assert np.allclose(ks, 5.0)
    z = ImpedanceMap(SPEC, ImpedanceConfig(damping_ratio=0.7))
    k, c = z.gains(np.array([0.0]))
    assert c[0] == pytest.approx(min(dhi, 2 * 0.7 * math.sqrt(10.0 * J)))
    with pytest.raises(ValueError, match="alpha"):
        ImpedanceConfig(alpha=0.0)
    with pytest.raises(ValueError, match="damping_ratio"):
        ImpedanceConfig(damping_ratio=-1.0)


def test_impedance_on_other_actuator():
    sp = SnakeSpec(actuator=ActuatorSpec(stiffness_nm_per_rad=5.0, stiffness_range_nm_per_rad=(4.0, 6.0)))
    k, _ = ImpedanceMap(sp).gains(np.array([-1.0, 0.0, 1.0]))
    assert np.allclose(k, [4.0, 5.0, 6.0])


def test_envelope_keeping_amplitude_keeps_the_forward_kinematics_swing():
    from snakeop.serpenoid import envelope_keeping_amplitude

    d, l = SPEC.diameter_m, SPEC.link_length_m
    # the small-amplitude lateral swing, peak to peak, l A / (2 sin^2(phi/2)), against the
    # chain's forward kinematics (envelope_width, maximum over a period)
    for phi in (-0.8, -1.0, -1.51, -2.0):
        swing = envelope_width(SerpenoidParams(0.01, 6.0, phi), SPEC) - d
        assert swing == pytest.approx(l * 0.01 / (2 * math.sin(phi / 2) ** 2), rel=5e-3)
    # the tuned nominal: its swing kept within 1.5 % over +-0.5 rad of phase correction,
    # where the amplitude left alone changes it by a factor 0.66 to 2.0
    a0, p0 = 0.28, -1.51
    w0 = envelope_width(SerpenoidParams(a0, 6.0, p0), SPEC) - d
    kept, plain = [], []
    for dp in np.linspace(-0.5, 0.5, 11):
        a = envelope_keeping_amplitude(a0, p0 + dp, p0)
        kept.append((envelope_width(SerpenoidParams(a, 6.0, p0 + dp), SPEC) - d) / w0)
        plain.append((envelope_width(SerpenoidParams(a0, 6.0, p0 + dp), SPEC) - d) / w0)
    assert np.max(np.abs(np.array(kept) - 1.0)) < 0.015
    assert min(plain) < 0.7 and max(plain) > 1.9
    # a longer wave at the same width has a smaller amplitude; the reference lag returns A
    assert envelope_keeping_amplitude(a0, p0 + 0.1, p0) < a0
    assert envelope_keeping_amplitude(a0, p0, p0) == pytest.approx(a0, rel=1e-15)
    out = envelope_keeping_amplitude(np.array([0.1, 0.2]), np.array([-1.0, -1.2]), -1.1)
    assert out.shape == (2,) and np.all(out > 0)
    with pytest.raises(ValueError, match="non-zero phase lag"):
        envelope_keeping_amplitude(0.2, -1.0, 0.0)
