"""The bend-sensing analysis: exact values on synthetic logs, and the cue signs in the simulator.

Synthetic logs have a known answer (a pressure imbalance that is a known function of the
head's progress, currents with a known DC under a gait-period oscillation); the
simulator test checks the two cue signs the module asserts against independent truth:
the MuJoCo contact points on either wall, the noise-free touch sensors and the servo error.
"""

from __future__ import annotations

import math
from dataclasses import replace

import mujoco
import numpy as np
import pytest

from snakeop.analysis.bend_sensing import (DEFAULT_EDGES_M, DEFAULT_N_HEAD_LINKS, Bend, bin_by_distance,
                                           current_dc_a, first_bend, head_pressure_imbalance_n, onset_distance,
                                           period_ticks, pool_cues, turn_signed_cues)
from snakeop.control.nominal import shipped_nominal
from snakeop.control.registry import make_controller
from snakeop.control.steering import SteeringGains
from snakeop.core.contract import SceneInfo
from snakeop.core.errors import SpecError
from snakeop.core.spec import SnakeSpec
from snakeop.dynamics.passage import Arc, PassageParams, Straight
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene

SPEC = SnakeSpec()
NS = len(SPEC.strip_names)


# ---- where the bend begins ------------------------------------------------------------
def test_first_bend_of_the_elbow_fixture_and_of_a_passage_matches_the_built_centreline():
    fixture = SceneParams(fixture="elbow", clearance=1.6, bend_radius_m=0.5, length_m=1.2)
    b = first_bend(fixture.to_passage(SPEC))
    assert (b.start_m, b.turn, b.radius_m) == (0.0, 1, 0.5) and b.angle_rad == pytest.approx(0.5 * math.pi)
    p = PassageParams(pieces=(Straight(0.3), Straight(0.15), Arc(-0.5 * math.pi, 0.6), Straight(2.0)), clearance=1.6)
    b = first_bend(p)
    assert b.start_m == pytest.approx(0.45, abs=1e-15) and b.turn == -1
    # independent reference: the built scene's centreline is straight up to start_m, then
    # turns at 1/R to the side of the turn (heading change = ds / R, + left)
    sc = build_scene(p, SPEC)
    cl = sc.centreline
    h0 = cl.point_at(cl.s_start_head)[1]
    assert cl.point_at(cl.s_start_head + b.start_m - 1e-3)[1] == pytest.approx(h0, abs=1e-12)
    assert b.turn * (cl.point_at(cl.s_start_head + b.start_m + 1e-3)[1] - h0) > 1e-3  # the first chord turns
    dh = cl.point_at(cl.s_start_head + b.start_m + 0.12)[1] - h0
    assert dh == pytest.approx(b.turn * 0.12 / 0.6, abs=0.02)  # a chord's heading: within half a chord (0.016 rad)
    assert first_bend(sc) == b
    with pytest.raises(SpecError, match="no arc"):
        first_bend(PassageParams(pieces=(Straight(1.0),)))


# ---- the two raw signals ------------------------------------------------------------
def test_pressure_imbalance_uses_only_the_first_instrumented_links_left_minus_right():
    assert DEFAULT_N_HEAD_LINKS == SteeringGains().n_head_links == 2
    p = np.full((3, NS), 50.0)  # every other strip: loud, must not count
    names = SPEC.strip_names
    p[:, names.index("strip0_left")], p[:, names.index("strip0_right")] = 3.0, 1.0
    p[:, names.index("strip2_left")], p[:, names.index("strip2_right")] = 5.0, 2.0
    np.testing.assert_array_equal(head_pressure_imbalance_n(p, SPEC), np.full(3, (3 + 5) / 2 - (1 + 2) / 2))
    np.testing.assert_array_equal(head_pressure_imbalance_n(p, SPEC, n_head_links=1), np.full(3, 2.0))
    with pytest.raises(SpecError, match="must be"):
        head_pressure_imbalance_n(p[:, :-1], SPEC)
    one_sided = replace(SPEC, sensors=replace(SPEC.sensors, pressure_strip_sides=("left",)))
    with pytest.raises(SpecError, match="left and right"):
        head_pressure_imbalance_n(np.zeros((2, len(one_sided.strip_names))), one_sided)


def test_current_dc_removes_a_whole_period_oscillation_exactly_and_is_causal():
    w, T = 8, 60
    n = np.arange(T)[:, None]
    dc = np.array([0.1, 0.2, 0.6, 9.0, 9.0])  # joints 3, 4: outside the first three
    i = dc + 0.7 * np.sin(2 * np.pi * n / w + np.array([0.0, 1.0, 2.0, 3.0, 4.0]))
    out = current_dc_a(i, w, n_joints=3)
    assert np.all(np.isnan(out[: w - 1]))
    np.testing.assert_allclose(out[w - 1:], 0.3, atol=1e-14)
    # causal: a step in the DC at tick 30 reaches full height exactly one period later
    i2 = i.copy()
    i2[30:, :3] += 1.0
    out2 = current_dc_a(i2, w, n_joints=3)
    np.testing.assert_allclose(out2[:30], out[:30], atol=1e-14)
    np.testing.assert_allclose(out2[30:37] - 0.3, (np.arange(30, 37) - 29) / w, atol=1e-14)
    np.testing.assert_allclose(out2[37:], 1.3, atol=1e-14)
    assert period_ticks(shipped_nominal().period_s, SPEC.control_period_s) == 82  # 1.031 s at 80 Hz


# ---- a synthetic traversal with a known answer --------------------------------------
W = 8  # the synthetic gait period in ticks
PERIOD_S = W * SPEC.control_period_s
OFFS = np.array([-0.0075, -0.0025, 0.0025, 0.0075])  # four ticks per 2 cm bin, none on an edge


def _synthetic_log(turn: int, start_m: float) -> dict[str, np.ndarray]:
    """Head progress through every default bin; L − R = −turn · f(d) with f = 0 before
    the arc and 2 N/m · d in it (the outer wall loads the strips on the outer side);
    current DC +turn · 0.2 A under a whole-period oscillation."""
    centres = 0.5 * (DEFAULT_EDGES_M[:-1] + DEFAULT_EDGES_M[1:])
    d = np.concatenate([np.linspace(-0.40, -0.3025, 40), (centres[:, None] + OFFS).ravel()])
    T = d.size
    pressure = np.full((T, NS), 0.3)
    f = np.where(d >= 0.0, 2.0 * d, 0.0)
    names = SPEC.strip_names
    for k in (0, 2):  # the two head links, half the imbalance each way
        pressure[:, names.index(f"strip{k}_left")] -= 0.5 * turn * f
        pressure[:, names.index(f"strip{k}_right")] += 0.5 * turn * f
    n = np.arange(T)[:, None]
    current = turn * 0.2 + 0.5 * np.sin(2 * np.pi * n / W + np.arange(SPEC.n_joints))
    return {"head_s": d + start_m, "obs_pressure": pressure, "obs_current": current}


@pytest.mark.parametrize("turn", [1, -1])
def test_binning_and_sign_convention_give_the_known_values_for_either_turn(turn):
    start = 0.45
    log = _synthetic_log(turn, start)
    c = turn_signed_cues(log, SPEC, Bend(start_m=start, turn=turn, angle_rad=turn * math.pi / 2, radius_m=0.5),
                         period_s=PERIOD_S)
    np.testing.assert_allclose(c["distance_m"], log["head_s"] - start, atol=0.0)
    centres = 0.5 * (DEFAULT_EDGES_M[:-1] + DEFAULT_EDGES_M[1:])
    bp = bin_by_distance(c["distance_m"], c["pressure_cue_n"])
    assert np.all(bp.n == 4)  # the 40 ticks before -0.30 m are outside the bins
    f_mean = np.where(centres >= 0.0, 2.0 * centres, 0.0)  # f is linear in each bin past the arc
    np.testing.assert_allclose(bp.mean, f_mean, atol=1e-12)
    # numpy's linear percentile of four points spaced 5 mm: the 25th lies 3/4 of the way from the 1st to the 2nd
    np.testing.assert_allclose(bp.q25, np.where(centres >= 0.0, 2.0 * (centres - 0.00375), 0.0), atol=1e-12)
    np.testing.assert_allclose(bp.q75, np.where(centres >= 0.0, 2.0 * (centres + 0.00375), 0.0), atol=1e-12)
    np.testing.assert_allclose(c["pressure_imbalance_n"], -turn * np.where(c["distance_m"] >= 0, 2 * c["distance_m"],
                                                                           0.0), atol=1e-12)
    bc = bin_by_distance(c["distance_m"], c["current_cue_a"])
    np.testing.assert_allclose(bc.mean, 0.2, atol=1e-12)  # turn-signed: +0.2 A for both turns
    np.testing.assert_allclose(bc.iqr, 0.0, atol=1e-12)
    np.testing.assert_allclose(c["current_dc_a"][W - 1:], turn * 0.2, atol=1e-12)


def test_pooling_the_mirrored_pair_averages_tick_by_tick():
    bl, br = Bend(0.45, 1, math.pi / 2, 0.5), Bend(0.45, -1, -math.pi / 2, 0.5)
    pooled = pool_cues([(_synthetic_log(1, 0.45), bl), (_synthetic_log(-1, 0.45), br)], SPEC, period_s=PERIOD_S)
    b = bin_by_distance(pooled["distance_m"], pooled["pressure_cue_n"])
    assert np.all(b.n == 8)
    centres = b.centres_m
    np.testing.assert_allclose(b.mean, np.where(centres >= 0.0, 2.0 * centres, 0.0), atol=1e-12)
    with pytest.raises(SpecError, match="at least one"):
        pool_cues([], SPEC)


def test_onset_is_the_first_bin_past_the_baseline_above_median_plus_two_iqr():
    centres = 0.5 * (DEFAULT_EDGES_M[:-1] + DEFAULT_EDGES_M[1:])
    d = (centres[:, None] + OFFS).ravel()
    v = np.where(d < -0.2, np.tile([0.0, 0.1, 0.2, 0.3], centres.size), 0.4)
    v = np.where(d >= -0.06, 1.0, v)
    b = bin_by_distance(d, v)
    on = onset_distance(d, v, b)
    # the 20 baseline ticks: five each of 0, 0.1, 0.2, 0.3 -> q25 0.075, median 0.15, q75 0.225
    assert on.n_baseline == 20
    assert on.baseline_median == pytest.approx(0.15) and on.baseline_iqr == pytest.approx(0.15)
    assert on.threshold == pytest.approx(0.45)
    assert on.distance_m == pytest.approx(-0.05)  # 0.4 stays below 0.45; the bin [-0.06, -0.04) is the first above
    flat = onset_distance(d, np.where(d < -0.2, v, 0.4), bin_by_distance(d, np.where(d < -0.2, v, 0.4)))
    assert math.isnan(flat.distance_m) and flat.to_dict()["distance_m"] is None
    with pytest.raises(SpecError, match="baseline"):
        onset_distance(d[d > 0], v[d > 0], b)


# ---- bad input ------------------------------------------------------------------------
def test_nan_samples_drop_out_of_their_bins_and_windows_only():
    log = _synthetic_log(1, 0.45)
    bend = Bend(0.45, 1, math.pi / 2, 0.5)
    d = log["head_s"] - 0.45
    k = int(np.flatnonzero((d > 0.10) & (d < 0.12))[0])  # first tick of the bin [0.10, 0.12)
    log["obs_pressure"][k, 0] = np.nan
    log["obs_current"][k, 1] = np.nan
    c = turn_signed_cues(log, SPEC, bend, period_s=PERIOD_S)
    assert np.isnan(c["pressure_cue_n"][k]) and np.isfinite(np.delete(c["pressure_cue_n"], k)).all()
    assert np.all(np.isnan(c["current_cue_a"][k:k + W]))
    np.testing.assert_allclose(c["current_cue_a"][W - 1:k], 0.2, atol=1e-12)
    np.testing.assert_allclose(c["current_cue_a"][k + W:], 0.2, atol=1e-12)
    b = bin_by_distance(c["distance_m"], c["pressure_cue_n"])
    i = int(np.flatnonzero(np.isclose(b.centres_m, 0.11))[0])
    assert b.n[i] == 3
    assert b.mean[i] == pytest.approx(2.0 * np.mean(0.11 + OFFS[1:]))
    # a bin without a finite value: NaN statistics, n = 0, None in the JSON form
    v = c["pressure_cue_n"].copy()
    v[(c["distance_m"] >= 0.10) & (c["distance_m"] < 0.12)] = np.nan
    b = bin_by_distance(c["distance_m"], v)
    assert b.n[i] == 0 and np.isnan(b.mean[i]) and np.isnan(b.q25[i]) and b.to_dict()["mean"][i] is None


def test_bad_logs_are_one_clear_spec_error():
    bend = Bend(0.45, 1, math.pi / 2, 0.5)
    empty = {"head_s": np.zeros(0), "obs_pressure": np.zeros((0, NS)), "obs_current": np.zeros((0, SPEC.n_joints))}
    with pytest.raises(SpecError, match="non-empty"):
        turn_signed_cues(empty, SPEC, bend)
    log = _synthetic_log(1, 0.45)
    with pytest.raises(SpecError, match="log_sensors=True"):
        turn_signed_cues({k: v for k, v in log.items() if k != "obs_pressure"}, SPEC, bend)
    with pytest.raises(SpecError, match="differ in length"):
        turn_signed_cues({**log, "head_s": log["head_s"][:-1]}, SPEC, bend)
    with pytest.raises(SpecError, match="turn"):
        turn_signed_cues(log, SPEC, Bend(0.45, 0, 0.0, 0.5))
    with pytest.raises(SpecError, match="edges_m"):
        bin_by_distance(np.zeros(3), np.zeros(3), [0.1, 0.0])
    with pytest.raises(SpecError, match="one length"):
        bin_by_distance(np.zeros(3), np.zeros(4))


# ---- the simulator: the cue signs against contact truth ------------------------------
def _elbow(turn: int) -> PassageParams:
    """The paper's elbow fixture (R 0.5 m, κ 1.6, μ 0.45; a left arc from the head's start),
    mirrored for turn = -1."""
    p = SceneParams(fixture="elbow", clearance=1.6, friction=0.45, bend_radius_m=0.5, length_m=1.2,
                    seed=7).to_passage(SPEC)
    arc = p.pieces[0]
    return replace(p, pieces=(Arc(turn * arc.angle_rad, arc.radius_m, segments=arc.segments), *p.pieces[1:]))


def _drive(turn: int, t_end_s: float) -> dict[str, np.ndarray]:
    """The fixed gait into the elbow; per tick: the sensors, the servo error and, from the
    MuJoCo contacts of links 0–2 with the walls, each link's normal force on the left and
    right wall ``wall_lr`` (3, 2) (side: the contact point's lateral offset from the centreline)."""
    rig = Rig(build_scene(_elbow(turn), SPEC), seed=7)
    ctrl = make_controller("fixed", SPEC)
    obs = rig.reset(seed=7)
    ctrl.reset(SceneInfo(spec=SPEC, forward_speed_m_s=0.05), seed=7)
    cl, m, dat = rig.scene.centreline, rig.model, rig.data
    f6 = np.zeros(6)
    rows = {k: [] for k in ("head_s", "obs_pressure", "obs_current", "touch", "wall_lr", "servo_err")}
    for _ in range(int(round(t_end_s * SPEC.control_hz))):
        cmd = ctrl.step(obs)
        rig.apply(cmd)
        nxt = rig.observe()
        tr = rig.truth()
        lr = np.zeros((3, 2))
        for i in range(dat.ncon):
            c = dat.contact[i]
            g1, g2 = int(c.geom1), int(c.geom2)
            link = max(rig.geom_link[g1], rig.geom_link[g2])
            if 0 <= link <= 2 and (rig.geom_is_obstacle[g1] or rig.geom_is_obstacle[g2]):
                mujoco.mj_contactForce(m, dat, i, f6)
                lat = cl.project_point(float(c.pos[0]), float(c.pos[1]))[1]
                lr[link, 0 if lat > 0 else 1] += f6[0]
        rows["head_s"].append(tr["head_s"])
        rows["obs_pressure"].append(obs.pressure)
        rows["obs_current"].append(obs.current)
        rows["touch"].append(tr["pressure"])
        rows["wall_lr"].append(lr)
        rows["servo_err"].append(rig.commanded - tr["q"])
        obs = nxt
    return {k: np.array(v) for k, v in rows.items()}


@pytest.mark.parametrize("turn", [1, -1])
def test_in_the_elbow_the_head_cues_have_the_sign_of_the_turn(turn):
    """R 0.5 m, κ 1.6: once the head is in the arc, the outer wall loads it, and the cues agree."""
    r = _drive(turn, 14.0)
    bend = first_bend(_elbow(turn))
    c = turn_signed_cues(r, SPEC, bend)
    sel = (c["distance_m"] > 0.12) & np.isfinite(c["current_cue_a"])
    assert sel.sum() > 80, "the head did not get 0.12 m into the arc"
    # contact truth: the head link presses the outer wall (right in a left bend) only, and
    # links 1-2 the inner one (the body wedges across the bend)
    (l0, r0), (l1, r1), (l2, r2) = r["wall_lr"][sel].sum(axis=0)
    assert turn * (r0 - l0) > 0.95 * (l0 + r0) > 0
    assert -turn * ((r1 + r2) - (l1 + l2)) > 0.95 * (l1 + r1 + l2 + r2) > 0
    # the noise-free touch sensors: the head link's outer strips, and net over both head links
    assert np.sign(np.mean(head_pressure_imbalance_n(r["touch"], SPEC, n_head_links=1)[sel])) == -turn
    assert np.sign(np.mean(head_pressure_imbalance_n(r["touch"], SPEC)[sel])) == -turn
    # and so does the sensed imbalance, turn-signed: positive for either turn
    assert np.mean(c["pressure_cue_n"][sel]) > 0.1
    assert np.sign(np.mean(c["pressure_imbalance_n"][sel])) == -turn
    # current DC: the servo holds the wall-bent head joints (q* - q has the turn's sign)
    err = r["servo_err"][sel, :3].mean()
    assert np.sign(err) == turn and np.sign(np.mean(c["current_dc_a"][sel])) == turn
    assert np.mean(c["current_cue_a"][sel]) > 0
