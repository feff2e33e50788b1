"""Turning: the travelling head offset (follow the leader), its geometry on the rig, and the steering baseline."""

import math

import numpy as np
import pytest

from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.control.pipeline import GaitPipeline
from snakeop.control.nominal import open_space_nominal
from snakeop.control.registry import is_privileged, make_controller
from snakeop.control.steering import SteeringGains, SteeringPolicy
from snakeop.core.bounds import CorrectionBounds
from snakeop.core.contract import Corrections, Observation, SceneInfo
from snakeop.core.spec import SnakeSpec
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.serpenoid import CorrectedGait, SerpenoidParams, heading_amplitude, no_slip_speed
from snakeop.serpenoid.steering import (OPEN_GROUND_SLIP_FACTOR, TravellingOffset, bend_radius_m, gait_speed_m_s,
                                        offset_for_radius)

SPEC = SnakeSpec()
DT = SPEC.control_period_s
L = SPEC.link_length_m


class ConstantTurn:
    """b_0 = a constant from t = 0 (no other correction)."""

    name = "constant_turn"
    privileged = False

    def __init__(self, b0_rad: float) -> None:
        self.b0 = b0_rad

    def reset(self, info, *, seed=0):
        self._z = np.zeros(info.spec.n_joints)

    def __call__(self, obs):
        return Corrections(self._z, self._z, self._z, head_offset_rad=self.b0)

    def get_state(self):
        return {}

    def set_state(self, state):
        pass


def _fit_circle(xy):
    """Algebraic (Kasa) least-squares circle: centre (m), radius (m)."""
    x, y = xy[:, 0], xy[:, 1]
    a = np.c_[2 * x, 2 * y, np.ones_like(x)]
    c, *_ = np.linalg.lstsq(a, x * x + y * y, rcond=None)
    return c[:2], math.sqrt(c[2] + c[0] ** 2 + c[1] ** 2)


def _open_ground(b0, t_s=30.0):
    # the open-space default gait: the one the radius formula's J0 and the slip factor were measured for
    rig = Rig(build_scene(SceneParams(walls=False, length_m=5.0)))
    return run_traversal(rig, GaitPipeline(ConstantTurn(b0), nominal=open_space_nominal()),
                         config=LoopConfig(time_limit_s=t_s, stop_at_exit=False, jam_window_s=60.0, log_sensors=False))


# ---- the delay line ----------------------------------------------------------------------
def _first_nonzero_tick(b):
    """(n_joints,) index of the first tick at which each joint's offset is non-zero."""
    nz = np.abs(b) > 0.0
    return np.where(nz.any(axis=0), nz.argmax(axis=0), -1)


@pytest.mark.parametrize("v", [0.05, 0.2, 0.31])
def test_a_step_in_b0_reaches_joint_i_after_its_link_travel_time(v):
    tr = TravellingOffset(SPEC.n_joints, L, max_offset_rad=0.4, max_rate_rad_s=100.0)
    n0, n = 10, int(round((SPEC.n_joints * L / v) / DT)) + 40
    hist = np.array([tr.step(DT, 0.0 if k < n0 else 0.2, v) for k in range(n)])
    got_s = (_first_nonzero_tick(hist) - n0) * DT
    want_s = np.arange(SPEC.n_joints) * L / v  # tau_i = i l / v
    assert np.all(got_s >= want_s - 1e-9) and np.all(got_s - want_s <= DT + 1e-9)
    np.testing.assert_allclose(hist[-1], 0.2)  # then every joint carries the head's bend


def test_the_bend_stays_in_place_when_the_speed_changes_and_stops_when_the_body_stops():
    tr = TravellingOffset(SPEC.n_joints, L, max_offset_rad=0.4, max_rate_rad_s=100.0)
    tr.step(DT, 0.1, 0.1)  # the bend starts at s = v dt
    s_bend = tr.s_m
    speeds = [0.1] * 100 + [0.0] * 200 + [0.3] * 200
    hist = np.array([tr.step(DT, 0.1, v) for v in speeds])
    s = s_bend + np.cumsum(np.array(speeds) * DT)
    # joint i carries the bend exactly once the body has advanced i l past where it began
    gap = (s[:, None] - s_bend) - np.arange(SPEC.n_joints)[None, :] * L
    sure = np.abs(gap) > 1e-9  # leave out ticks that land on a boundary to rounding
    assert sure.mean() > 0.99
    np.testing.assert_array_equal((hist > 0.0)[sure], (gap >= 0.0)[sure])
    # no motion, no travel: during the stop the offsets do not change
    np.testing.assert_array_equal(hist[100:300], np.repeat(hist[100:101], 200, axis=0))


def test_head_offset_is_bounded_and_rate_limited():
    b = CorrectionBounds()
    tr = TravellingOffset(SPEC.n_joints, L, max_offset_rad=b.head_offset_rad, max_rate_rad_s=b.head_offset_rate_rad_s)
    heads = []
    for k in range(200):
        tr.step(DT, 10.0 if k < 120 else -10.0, 0.2)
        heads.append(tr.head_rad)
    heads = np.array(heads)
    assert heads.max() == pytest.approx(b.head_offset_rad) and heads.min() >= -b.head_offset_rad
    assert np.max(np.abs(np.diff(heads))) <= b.head_offset_rate_rad_s * DT + 1e-12
    assert heads[0] == pytest.approx(b.head_offset_rate_rad_s * DT)


def test_history_memory_is_bounded_and_the_lookup_exact_to_its_resolution():
    tr = TravellingOffset(SPEC.n_joints, L, max_offset_rad=0.4, max_rate_rad_s=100.0)
    v = 1e-4  # 1.25 um per tick: the tail's delay is 11 200 s
    rng = np.random.default_rng(0)
    for k in range(20_000):
        tr.step(DT, float(rng.uniform(-0.3, 0.3)), v)
    st = tr.get_state()
    assert len(st["s_hist"]) <= math.ceil((SPEC.n_joints - 1) * L / tr.resolution_m) + 4
    # a step now reaches joint 1 after l of travel, give or take one resolution cell
    tr2 = TravellingOffset(SPEC.n_joints, L, max_offset_rad=0.4, max_rate_rad_s=100.0)
    s_at = []
    for k in range(4000):
        b = tr2.step(DT, 0.0 if k < 10 else 0.2, 0.01 * (1 + (k % 7)) / 4)
        s_at.append((tr2.s_m, b[1]))
    s_step = s_at[10][0]
    s_first = next(s for s, b1 in s_at if b1 > 0)
    assert abs((s_first - s_step) - L) <= tr2.resolution_m + 0.01 * 2 * DT


def test_gait_rate_limits_and_clips_the_travelling_term_to_the_room_beside_the_wave():
    p = SerpenoidParams.from_spec(SPEC)
    g = CorrectedGait(SPEC, p)
    g.reset()
    lim = g.limits
    room = lim.knee * lim.limit_rad - p.amplitude_rad  # 0.9 - 0.5 rad for the spec
    assert room == pytest.approx(0.4)
    prev, travel = g.q_star.copy(), []
    for k in range(200):
        q = g.step(DT, travel_offsets=np.full(SPEC.n_joints, 1.0 if k < 150 else -1.0))
        assert np.max(np.abs(q - prev)) <= g.continuity_bound(DT) + 1e-12
        prev = q
        travel.append(g.travel.copy())
    travel = np.array(travel)
    assert np.max(np.abs(np.diff(travel, axis=0))) <= CorrectionBounds().head_offset_rate_rad_s * DT + 1e-12
    np.testing.assert_allclose(travel[120], room)  # reached after 0.4 / 0.5 s = 64 ticks, held at the room


# ---- the speed estimate ------------------------------------------------------------------
def test_gait_speed_is_the_no_slip_speed_times_the_slip_factor():
    p = SerpenoidParams.from_spec(SPEC)
    i = np.arange(SPEC.n_joints)
    v = gait_speed_m_s(np.full(SPEC.n_joints, p.amplitude_rad), i * p.phase_lag_rad, p.omega_rad_s, L, 0.7)
    assert v == pytest.approx(0.7 * no_slip_speed(p, SPEC), rel=1e-12)
    # a tail-first or standing wave does not carry the bend forward
    assert gait_speed_m_s(np.full(15, 0.5), i * 0.6, p.omega_rad_s, L) == 0.0
    assert gait_speed_m_s(np.full(15, 0.5), i * 0.0, p.omega_rad_s, L) == 0.0


def test_open_ground_speed_matches_the_slip_factor():
    """OPEN_GROUND_SLIP_FACTOR is the rig's measured ÷ no-slip speed of the default gait (open ground)."""
    tr = _open_ground(0.0, t_s=20.0)
    per = int(round(SPEC.gait.frequency_hz ** -1 / DT))
    h = tr.log["head_xy"]
    n0 = int(round(6.0 / DT))
    n1 = n0 + (len(h) - n0) // per * per
    v = float(np.linalg.norm(h[n1 - 1] - h[n0])) / ((n1 - 1 - n0) * DT)  # whole cycles: the wave cancels
    assert v / no_slip_speed(SerpenoidParams.from_spec(SPEC), SPEC) == pytest.approx(OPEN_GROUND_SLIP_FACTOR, abs=0.02)


# ---- geometry on the rig -----------------------------------------------------------------
def test_bend_radius_formula_round_trips():
    a = heading_amplitude(SerpenoidParams.from_spec(SPEC))
    for r in (0.3, 0.66, 2.0):
        assert bend_radius_m(offset_for_radius(r, L, a), L, a) == pytest.approx(r, rel=1e-12)
    # small b: R ~ l J0(alpha) / b; straight body (alpha = 0): the polygon's circumradius
    assert bend_radius_m(1e-4, L, 0.0) == pytest.approx(L / 1e-4, rel=1e-8)
    assert bend_radius_m(0.5, L, 0.0) == pytest.approx(L / (2 * math.sin(0.25)), rel=1e-12)


@pytest.mark.parametrize("b0", [0.1, -0.1, 0.15])
def test_a_constant_head_offset_makes_the_head_follow_the_predicted_circle(b0):
    """Head trajectory, 8 s settling (the bend has reached the tail after ~5 s), then 11 whole
    gait cycles (22 s, about one turn), fitted by least squares.

    Prediction: R = l J0(alpha) / (2 sin(|b|/2)) (`bend_radius_m`). Measured on this rig:
    +6.5 % (b 0.1), +7.5 % (b 0.15): the model has no lateral slip, and the body slips
    outwards a little; the raw head's ±0.1 m lateral oscillation biases the fit by ~3 %
    (vs a one-cycle moving average). Tolerance 12 %; the straight-body radius l / b (no
    J0 factor) is 13–17 % off and fails it.
    """
    tr = _open_ground(b0)
    per = int(round(SPEC.gait.frequency_hz ** -1 / DT))
    h = tr.log["head_xy"]
    n0 = int(round(8.0 / DT))
    n1 = n0 + (len(h) - n0) // per * per
    centre, r = _fit_circle(h[n0:n1])
    alpha = heading_amplitude(SerpenoidParams.from_spec(SPEC))
    want = bend_radius_m(b0, L, alpha)
    assert r == pytest.approx(want, rel=0.12)
    assert abs(r - L / abs(b0)) > 0.12 * want or abs(b0) < 0.05
    # positive b turns right (clockwise seen from above): the centre is on the head's right
    heading = h[n0 + per] - h[n0]
    to_centre = centre - h[n0]
    side = heading[0] * to_centre[1] - heading[1] * to_centre[0]  # > 0: centre on the left
    assert np.sign(side) == -np.sign(b0)


def test_zero_offset_walks_straight():
    tr = _open_ground(0.0, t_s=20.0)
    per = int(round(SPEC.gait.frequency_hz ** -1 / DT))
    h = tr.log["head_xy"]
    k = np.ones(per) / per
    avg = np.c_[np.convolve(h[:, 0], k, "valid"), np.convolve(h[:, 1], k, "valid")][int(6.0 / DT):]
    _, r = _fit_circle(avg)
    assert r > 20.0  # vs 0.7 m at b = 0.1


# ---- the pipeline ------------------------------------------------------------------------
def test_pipeline_carries_b0_to_joint_i_at_the_commanded_speed():
    v = 0.1
    pipe = GaitPipeline(ConstantTurn(0.1), nominal=open_space_nominal(), speed_source="command", projection=False,
                        supervisor=False)
    pipe.reset(SceneInfo(spec=SPEC, forward_speed_m_s=v))
    z = np.zeros(SPEC.n_joints)
    obs = Observation(t=0.0, q=z, qd=z, current=z, accel=np.zeros((SPEC.n_links, 3)),
                      pressure=np.zeros(len(SPEC.strip_names)), module_ok=np.ones(SPEC.n_links, bool))
    trav = np.array([(pipe.step(obs), pipe.gait.travel.copy())[1] for _ in range(int(SPEC.n_joints * L / v / DT) + 80)])
    got_s = _first_nonzero_tick(trav) * DT
    want_s = np.arange(SPEC.n_joints) * L / v
    assert np.all(np.abs(got_s - want_s) <= DT + 1e-9)
    np.testing.assert_allclose(trav[-1], 0.1)
    # the travel term is clipped to the room the joint range leaves beside the wave
    lim = pipe.gait.limits
    assert np.all(np.abs(trav) <= lim.knee * lim.limit_rad - SPEC.gait.amplitude_rad + 1e-12)


def test_the_traversal_log_records_the_head_offset_the_gait_applied():
    # a step request of 0.2 rad reaches b_0 at the pipeline's rate bound, one tick's step at a time
    tr = _open_ground(0.2, t_s=1.0)
    b = tr.log["head_offset"]
    rate = CorrectionBounds().head_offset_rate_rad_s
    k = np.arange(1, b.size + 1)
    np.testing.assert_allclose(b, np.minimum(0.2, rate * DT * k), atol=1e-12)
    assert b[-1] == pytest.approx(0.2)
    # a controller that does not steer logs none
    assert not _open_ground(0.0, t_s=0.5).log["head_offset"].any()


def test_steering_state_round_trip_includes_the_travelling_offset():
    scene = build_scene(SceneParams(fixture="elbow", clearance=1.6, bend_radius_m=0.5, length_m=1.2, seed=3))
    rig = Rig(scene, seed=3)
    ctrl = make_controller("steering", gains={"gain_rad": 0.6})
    obs = rig.reset(seed=3)
    ctrl.reset(SceneInfo(spec=scene.snake), seed=3)

    def run(obs, n):
        out = []
        for _ in range(n):
            cmd = ctrl.step(obs)
            rig.apply(cmd)
            obs = rig.observe()
            out.append(cmd.q_target.copy())
        return obs, np.array(out)

    obs, _ = run(obs, 400)
    assert np.any(ctrl.gait.travel != 0.0)  # the bend is travelling at the snapshot
    rs, cs = rig.get_state(), ctrl.get_state()
    assert "travel" in cs
    _, a = run(obs, 120)
    rig.set_state(rs)
    ctrl.set_state(cs)
    _, b = run(obs, 120)
    np.testing.assert_array_equal(a, b)


# ---- the steering policy -----------------------------------------------------------------
def test_steering_policy_turns_away_from_the_loaded_side():
    g = SteeringGains(gain_rad=0.3, filter_cycles=1.0, p_ref_n=2.0, n_head_links=2)
    pol = SteeringPolicy(g)
    pol.reset(SceneInfo(spec=SPEC))
    p = np.zeros(len(SPEC.strip_names))
    names = list(SPEC.strip_names)
    p[names.index("strip0_left")] = 6.0
    p[names.index("strip2_left")] = 2.0
    p[names.index("strip2_right")] = 2.0
    p[names.index("strip4_right")] = 50.0  # beyond the head links: ignored
    z = np.zeros(SPEC.n_joints)
    obs = Observation(t=0.0, q=z, qd=z, current=z, accel=np.zeros((SPEC.n_links, 3)), pressure=p,
                      module_ok=np.ones(SPEC.n_links, bool))
    period = 1.0 / SPEC.gait.frequency_hz
    outs = [pol(obs).head_offset_rad for _ in range(int(round(period / DT)))]
    m = (8.0 - 2.0) / (8.0 + 2.0 + 2.0)
    # first-order low-pass with time constant one period: 1 - (1 - dt/T)^N after one period
    want = 0.3 * m * (1.0 - (1.0 - DT / period) ** len(outs))
    assert outs[-1] == pytest.approx(want, rel=1e-12)
    assert want > 0  # more load on the left -> positive b0 -> turn right


def test_steering_is_registered_and_not_privileged():
    assert not is_privileged("steering")
    assert make_controller("steering").name == "steering"
