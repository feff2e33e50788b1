"""Metrics on synthetic traversal logs with known answers."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from snakeop.analysis import metrics as M
from snakeop.core.spec import SnakeSpec
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene

DT = 1.0 / 80.0
SPEC = SnakeSpec()
NJ, NL = SPEC.n_joints, SPEC.n_links
NS = len(SPEC.strip_names)


def make_log(head_s, *, duration_s=None, **extra):
    """A minimal log: t at 80 Hz, head_s from a callable or an array."""
    n = int(round(duration_s / DT)) + 1
    t = np.arange(n) * DT
    s = head_s(t) if callable(head_s) else np.asarray(head_s, float)
    log = {"t": t, "head_s": s}
    for k, v in extra.items():
        log[k] = v(t) if callable(v) else v
    return log


def make_meta(**kw):
    meta = dict(total_mass_kg=4.8, g=9.81, exit_s=1.0, time_limit_s=60.0, jam_window_s=5.0, jam_eps_m=0.01,
                fixture="straight", clearance=1.4, friction=0.45, disturbances=[], abort=None, n_links=NL,
                link_length_m=0.08)
    meta.update(kw)
    return meta


# ---------------------------------------------------------------- outcome / speed / cost
def test_success_speed_completion_time_exact():
    v = 0.04  # m/s; exit at 25 s, which is sample 2000
    log = make_log(lambda t: v * t, duration_s=30.0)
    out = M.traversal_outcome(log, make_meta())
    assert out.success and out.failure_mode == ""
    assert out.completion_time_s == pytest.approx(25.0, abs=1e-9)
    assert out.speed_m_s == pytest.approx(v, rel=1e-12)


def test_exit_time_interpolated_between_samples():
    v = 0.037
    log = make_log(lambda t: v * t, duration_s=40.0)
    out = M.traversal_outcome(log, make_meta())
    assert out.completion_time_s == pytest.approx(1.0 / v, rel=1e-9)


def test_jam_detected_after_window_of_no_progress():
    # moves at 5 cm/s for 10 s (0.5 m), then oscillates in place by ±2 cm (no new best)
    def s(t):
        return np.where(t < 10, 0.05 * t, 0.5 - 0.02 * np.abs(np.sin(3 * (t - 10))))

    log = make_log(s, duration_s=60.0)
    out = M.traversal_outcome(log, make_meta())
    assert not out.success and out.failure_mode == "jam"
    # best progress stops at t=10; jam when P(t) - P(t-5) < 0.01: P(t-5) = 0.05(t-5) > 0.49 -> t > 14.8
    assert out.t_eval == pytest.approx(14.8, abs=DT + 1e-9)
    assert out.distance_m == pytest.approx(float(np.interp(out.t_eval, log["t"], log["head_s"])))


def test_low_traction_reaches_time_limit_while_moving():
    v = 0.01  # 1 cm/s: 0.6 m in 60 s, eps/window = 2 mm/s -> not jammed
    log = make_log(lambda t: v * t, duration_s=60.0)
    out = M.traversal_outcome(log, make_meta())
    assert out.failure_mode == "low_traction"
    assert out.elapsed_s == pytest.approx(60.0)
    assert out.speed_m_s == pytest.approx(v)


def test_abort_and_timeout_modes():
    log = make_log(lambda t: 0.03 * t, duration_s=12.0)
    assert M.traversal_outcome(log, make_meta(abort="current_limit")).failure_mode == "current_limit_abort"
    assert M.traversal_outcome(log, make_meta()).failure_mode == "timeout"
    with pytest.raises(ValueError, match="abort"):
        M.traversal_outcome(log, make_meta(abort="bogus"))


def test_log_ending_one_step_short_of_limit_still_low_traction():
    log = make_log(lambda t: 0.01 * t, duration_s=60.0 - DT)
    assert M.traversal_outcome(log, make_meta()).failure_mode == "low_traction"


def test_exit_after_time_limit_is_not_success():
    log = make_log(lambda t: 0.01 * t, duration_s=120.0)  # exit at 100 s > 60 s
    out = M.traversal_outcome(log, make_meta())
    assert not out.success and out.failure_mode == "low_traction"


def test_transport_cost_exact_with_partial_interval():
    v, p_w = 0.037, 12.0  # exit at 27.027 s, between samples
    log = make_log(lambda t: v * t, duration_s=40.0, elec_power=lambda t: np.full_like(t, p_w))
    meta = make_meta()
    out = M.traversal_outcome(log, meta)
    energy, cost = M.transport_cost(log, meta, out)
    assert energy == pytest.approx(p_w / v, rel=1e-9)
    assert cost == pytest.approx(p_w / v / (4.8 * 9.81 * 1.0), rel=1e-9)


def test_transport_cost_linear_power_trapezoid_exact():
    log = make_log(lambda t: 0.05 * t, duration_s=30.0, elec_power=lambda t: 2.0 + 0.5 * t)
    meta = make_meta()
    row = M.summarise(log, meta)
    T = 20.0
    assert row["energy_j"] == pytest.approx(2.0 * T + 0.25 * T * T, rel=1e-12)


# ---------------------------------------------------------------- slip, current limit
def test_transverse_slip_events_counts_runs_of_minimum_duration():
    T = 800
    v = np.zeros((T, 3))
    v[100:116, 0] = 0.05  # 16 samples = 0.2 s  -> event
    v[200:204, 0] = 0.05  # 4 samples = 0.05 s  -> too short
    v[300:308, 1] = 0.04  # 8 samples = 0.1 s   -> event (exactly the minimum)
    v[400:407, 2] = 0.04  # 7 samples           -> too short
    v[500:600, 2] = 0.031  # long               -> event
    v[700:800, 1] = 0.03  # equal to threshold -> not above
    assert M.transverse_slip_events(v, DT, threshold_m_s=0.03, min_duration_s=0.1) == 3


def test_traction_loss_events_need_backward_slip_under_load_for_the_minimum_time():
    T = 1000
    v = np.full((T, 3), 0.02)  # every link moving forward along its axis
    f = np.full((T, 3), 2.0)  # and pushing on a wall
    v[100:116, 0] = -0.01  # 16 ticks = 0.2 s backward under load      -> event
    v[300:316, 0] = -0.01
    f[300:316, 0] = 0.4  # the same slide on an unloaded link (< 0.5 N) -> no
    v[100:109, 1] = -0.01  # 9 ticks = 0.1125 s < 0.125 s               -> too short
    v[400:410, 1] = -0.01  # 10 ticks = 0.125 s, exactly the minimum     -> event
    v[500:600, 2] = -0.0019  # backward, but slower than 2 mm/s          -> no
    v[700:716, 2] = -0.01
    f[708, 2] = 0.0  # contact lost for one tick: two 8-tick runs          -> no
    v[800:900, 2] = -0.002  # equal to the threshold, not beyond         -> no
    assert M.traction_loss_events(v, f, DT, back_speed_m_s=0.002, load_n=0.5, min_duration_s=0.125) == 2
    # the defaults are the stated thresholds (2 mm/s, 0.5 N, 0.125 s)
    assert M.traction_loss_events(v, f, DT) == 2
    with pytest.raises(ValueError, match="same shape"):
        M.traction_loss_events(v, f[:, :2], DT)


def _slip_log(**extra):
    # 20 s at 5 cm/s: exit (1 m) at the last sample, so every sample is in the window
    return make_log(lambda t: 0.05 * t, duration_s=20.0, **extra)


def test_transverse_slip_every_half_cycle_is_not_a_slip_event():
    T = int(round(20 / DT)) + 1
    k = np.arange(T)
    # large transverse slip (0.1 m/s) during one half of every 1 s cycle on every link,
    # while every link moves forward along its axis and pushes on a wall
    vt = np.where((k % 80 < 40)[:, None], 0.1, 0.0) * np.ones((1, NL))
    log = _slip_log(slip_speed=vt, long_slip=np.full((T, NL), 0.05), wall_force=np.full((T, NL), 3.0))
    row = M.summarise(log, make_meta())
    assert row["success"] == 1.0 and row["distance_m"] == pytest.approx(1.0)
    assert row["slip_events"] == 0.0 and row["slip_events_per_m"] == 0.0 and row["slip_fraction"] == 0.0
    assert row["slip_free"] == 1.0
    # the transverse count keeps its own name: 20 half-cycle runs of 0.5 s per link (the
    # lone last sample, at k = 1600, is one tick long and too short)
    assert row["transverse_slip_events"] == 20.0 * NL
    assert row["transverse_slip_events_per_m"] == pytest.approx(20.0 * NL)
    assert row["transverse_slip_fraction"] == pytest.approx((20 * 40 + 1) / T)


def test_slip_events_per_metre_in_summary_count_constructed_traction_losses():
    T = int(round(20 / DT)) + 1
    vl = np.full((T, NL), 0.02)
    wf = np.full((T, NL), 2.0)
    vl[200:240, 3] = -0.01  # 0.5 s backward under load       -> event
    vl[500:520, 7] = -0.005  # 0.25 s backward under load     -> event
    vl[800:840, 10] = -0.01
    wf[800:840, 10] = 0.0  # backward in free space            -> no
    log = _slip_log(long_slip=vl, wall_force=wf, slip_speed=np.zeros((T, NL)))
    row = M.summarise(log, make_meta())
    assert row["slip_events"] == 2.0
    assert row["slip_events_per_m"] == pytest.approx(2.0)  # 1 m travelled
    assert row["slip_fraction"] == pytest.approx(60 / (T * NL))
    assert row["transverse_slip_events"] == 0.0
    # thresholds come from MetricConfig: a 0.3 s minimum drops the 0.25 s event
    row = M.summarise(log, make_meta(), config=M.MetricConfig(back_slip_min_duration_s=0.3))
    assert row["slip_events"] == 1.0


def test_slip_event_without_long_slip_channel_is_nan():
    T = int(round(20 / DT)) + 1
    row = M.summarise(_slip_log(slip_speed=np.zeros((T, NL))), make_meta())
    assert math.isnan(row["slip_events"]) and math.isnan(row["slip_events_per_m"])
    assert row["transverse_slip_events"] == 0.0


def test_rig_long_slip_sign_and_wall_load_from_ground_truth():
    # the rig's channels the slip event reads: a straight body translated along its own
    # axis at v has every link's longitudinal velocity +v (towards the head) and no
    # transverse slip; backwards gives -v.
    rig = Rig(build_scene(SceneParams(fixture="straight", clearance=1.4), SPEC), sensor_noise=False)
    m, d = rig.model, rig.data
    R0 = d.xmat[rig.link_body_ids[0]]
    ex, ey = R0[0], R0[3]  # link 0's axis, towards the head tip
    vx_adr, vy_adr = (m.jnt_dofadr[m.joint(n).id] for n in ("root_x", "root_y"))
    for v in (0.03, -0.03):
        d.qvel[:] = 0.0
        d.qvel[vx_adr], d.qvel[vy_adr] = v * ex, v * ey
        mujoco.mj_forward(m, d)
        tr = rig.truth()
        np.testing.assert_allclose(tr["long_slip"], v, atol=1e-12)
        np.testing.assert_allclose(tr["slip_speed"], 0.0, atol=1e-12)
    assert tr["wall_force"].shape == tr["floor_force"].shape == (NL,)
    assert np.all(tr["wall_force"] == 0.0)  # the body starts clear of the walls
    # the head tip lies ahead of link 0's centre along the axis used above
    tip = d.site_xpos[rig.head_site, :2] - d.xipos[rig.link_body_ids[0], :2]
    assert tip @ np.array([ex, ey]) > 0


def test_current_limit_rising_edges():
    a = np.zeros(50, bool)
    a[0:3] = True
    a[10:12] = True
    a[20] = True
    assert M.current_limit_triggers(a) == 3
    assert M.current_limit_triggers(np.zeros(5, bool)) == 0


# ---------------------------------------------------------------- gait quality
def _travelling_wave(t, amp=0.5, f=0.5, lag=-0.6, nj=NJ):
    i = np.arange(nj)
    return amp * np.sin(2 * np.pi * f * t[:, None] + i[None, :] * lag)


def test_wave_coherence_pure_wave_is_one():
    t = np.arange(0, 20, DT)  # 10 whole periods
    assert M.wave_coherence(_travelling_wave(t)) == pytest.approx(1.0, abs=1e-6)


def test_wave_coherence_two_waves_energy_fraction():
    # two travelling waves with orthogonal body shapes and different frequencies:
    # the analytic signal is the sum of two rank-1 terms, orthogonal in time and space.
    t = np.arange(0, 20, DT)
    i = np.arange(NJ)
    k1, k2 = 2 * np.pi * 1 / NJ, 2 * np.pi * 3 / NJ
    a, b = 0.5, 0.25
    q = a * np.sin(2 * np.pi * 0.5 * t[:, None] + k1 * i) + b * np.sin(2 * np.pi * 1.5 * t[:, None] + k2 * i)
    expect = a**2 / (a**2 + b**2)
    assert M.wave_coherence(q, edge_trim_frac=0.0) == pytest.approx(expect, abs=1e-6)


def test_wave_coherence_independent_noise_is_low():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(1600, NJ))
    assert M.wave_coherence(q) < 0.2


def test_phase_smoothness_uniform_wave_is_one_and_fm_wave_matches_analytic():
    t = np.arange(0, 40, DT)
    assert M.phase_smoothness(_travelling_wave(t), DT) == pytest.approx(1.0, abs=1e-3)
    # phase modulation theta = w t + B sin(W t): the h-stride second difference has RMS
    # 4 B sin^2(W h / 2) / sqrt(2); normalised by w h.
    w, B, W = 2 * np.pi * 0.5, 0.6, 2 * np.pi * 0.3
    i = np.arange(NJ)
    q = 0.5 * np.sin(w * t[:, None] + B * np.sin(W * t[:, None]) - 0.6 * i)
    h = round(0.125 * 2 * np.pi / w / DT) * DT
    expect = 1 - 4 * B * np.sin(W * h / 2) ** 2 / np.sqrt(2) / (w * h)
    assert expect < 0.9  # far from the uniform wave's 1
    assert M.phase_smoothness(q, DT) == pytest.approx(expect, abs=0.01)


def test_contact_balance_known_values():
    _, sides = M.strip_layout({}, SPEC)
    p = np.zeros((4, NS))
    p[0, 0], p[0, 1] = 3.0, 1.0  # L=3, R=1 -> 1 - 2/4 = 0.5
    p[1, 0], p[1, 1] = 2.0, 2.0  # balanced -> 1
    p[2, 2] = 5.0  # all on the left -> 0
    # row 3: no contact -> excluded
    assert M.contact_balance(p, sides) == pytest.approx(0.5)


def test_pressure_concentration_regions():
    links, _ = M.strip_layout({}, SPEC)
    assert list(links[:4]) == [0, 0, 2, 2]
    p = np.zeros((2, NS))
    p[:, 0] = [5.0, 10.0]  # head strip (link 0): max 5, 10 -> mean 7.5
    p[:, list(links).index(8)] = 2.5  # link 8 is in the middle third
    c = M.pressure_concentration(p, links, NL, 25.0)
    assert c["head"] == pytest.approx(7.5 / 25)
    assert c["middle"] == pytest.approx(2.5 / 25)
    assert c["tail"] == 0.0


def test_disturbance_recovery_speed_ratio():
    # 4 cm/s before t=10, 1 cm/s for 2 s after, then back: ratio 0.25
    def s(t):
        return np.where(t < 10, 0.04 * t, np.where(t < 12, 0.4 + 0.01 * (t - 10), 0.42 + 0.04 * (t - 12)))

    t = np.arange(0, 30, DT)
    assert M.disturbance_recovery(t, s(t), [10.0], window_s=2.0) == pytest.approx(0.25, abs=1e-9)


def test_recovery_distance_linear_ramp():
    v, td, D, tau, band = 0.04, 10.0, 0.05, 4.0, 0.01
    t = np.arange(0, 30, DT)
    lat = np.where((t > td) & (t < td + tau), D * (1 - (t - td) / tau), 0.0)
    rd = M.recovery_distances(t, v * t, lat, [td], period_s=1.0, band_m=band, hold_s=0.5)
    # the centred average of a linear ramp is the ramp: it crosses the band at td + tau (1 - band / D)
    assert rd[0] == pytest.approx(v * tau * (1 - band / D), abs=v * DT + 1e-9)
    # never settles when the offset persists
    lat2 = np.where(t > td, D, 0.0)
    assert math.isnan(M.recovery_distances(t, v * t, lat2, [td], period_s=1.0, band_m=band, hold_s=0.5)[0])


def test_latency_stats_and_deadline_misses():
    st = np.full(110, 0.005)
    st[:10] = 1.0  # warm-up, excluded
    st[50] = 0.013  # one miss of the 12.5 ms deadline
    st[60] = 0.0125  # exactly at the deadline: not a miss
    r = M.latency_stats(st, warmup_steps=10)
    assert r["deadline_misses"] == 1.0
    assert r["latency_max_ms"] == pytest.approx(13.0)
    assert r["latency_p50_ms"] == pytest.approx(5.0)
    assert r["latency_mean_ms"] == pytest.approx((98 * 5 + 13 + 12.5) / 100)


# ---------------------------------------------------------------- summarise
def full_log(duration_s=25.0, v=0.05):
    n = int(round(duration_s / DT)) + 1
    t = np.arange(n) * DT
    q = _travelling_wave(t)
    rng = np.random.default_rng(1)
    return {
        "t": t, "head_s": v * t, "head_lat": 0.002 * np.sin(np.pi * t), "head_xy": np.c_[v * t, 0 * t],
        "q": q, "q_cmd": q, "tau": 0.1 * q, "qd": np.gradient(q, DT, axis=0), "current": 0.1 * q,
        "elec_power": np.full(n, 5.0), "slip_speed": np.zeros((n, NL)), "long_slip": np.full((n, NL), v), "wall_force": np.ones((n, NL)),
        "pressure": np.abs(rng.normal(size=(n, NS))), "amp_corr": np.zeros((n, NJ)),
        "phase_corr": np.zeros((n, NJ)), "stiff_corr": np.zeros((n, NJ)),
        "sat_active": np.zeros((n, NJ), bool), "proj_active": np.zeros(n, bool),
        "current_limit": np.zeros(n, bool), "step_time": np.full(n, 0.002),
        "time_inference": np.full(n, 0.001),
    }


def test_summarise_full_row():
    log = full_log()
    meta = make_meta(disturbances=[{"kind": "yaw_impulse", "start_s": 8.0, "angle_deg": 12.0},
                                   {"kind": "sensor_noise", "start_s": 0.0}])
    row = M.summarise(log, meta)
    assert row["success"] == 1.0 and row["failure_mode"] == ""
    assert row["completion_time_s"] == pytest.approx(20.0)
    assert row["speed_m_s"] == pytest.approx(0.05)
    assert row["cost"] == pytest.approx(5.0 * 20 / (4.8 * 9.81))
    assert row["wave_coherence"] == pytest.approx(1.0, abs=1e-6)
    assert row["n_disturbances"] == 1.0 and row["disturbance_kind"] == "yaw_impulse"
    assert row["disturbance_recovery"] == pytest.approx(1.0)
    assert row["recovery_distance_m"] == pytest.approx(0.0)  # never perturbed
    assert row["endpoint_error_m"] == pytest.approx(0.0, abs=1e-9)  # sin(20 pi) = 0
    assert row["timing_inference_ms"] == pytest.approx(1.0)
    assert row["latency_p99_ms"] == pytest.approx(2.0)
    for k in M.GAIT_QUALITY_KEYS:
        assert 0.0 <= row[k] <= 1.0, k
    assert all(isinstance(v, (float, str)) for v in row.values())


def test_summarise_tolerates_missing_optional_channels():
    log = make_log(lambda t: 0.05 * t, duration_s=25.0)
    row = M.summarise(log, make_meta())
    assert row["success"] == 1.0
    assert math.isnan(row["cost"]) and math.isnan(row["wave_coherence"]) and math.isnan(row["latency_p50_ms"])


def test_validation_errors():
    log = make_log(lambda t: 0.05 * t, duration_s=5.0)
    with pytest.raises(ValueError, match="exit_s"):
        M.summarise(log, {k: v for k, v in make_meta().items() if k != "exit_s"})
    bad = dict(log, q=np.zeros((3, NJ)))
    with pytest.raises(ValueError, match="q"):
        M.summarise(bad, make_meta())
    with pytest.raises(ValueError, match="strictly increasing"):
        M.summarise(dict(log, t=log["t"][::-1].copy()), make_meta())
    with pytest.raises(ValueError, match="slip_speed_threshold_m_s"):
        M.MetricConfig(slip_speed_threshold_m_s=-1.0)
    with pytest.raises(ValueError, match="unknown"):
        M.MetricConfig.from_dict({"bogus": 1})
    assert M.MetricConfig.from_dict(M.MetricConfig().to_dict()) == M.MetricConfig()
