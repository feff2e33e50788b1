"""Saturation statistics: exact values on synthetic logs, and a real traversal's geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from snakeop.analysis.saturation import link_clearance_margins, plot_saturation, saturation_report
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.core.spec import SnakeSpec

SP = SnakeSpec()
NJ, NL = SP.n_joints, SP.n_links


def _straight_pose(T: int, y: float) -> np.ndarray:
    """A straight body along +x with every link's front joint at lateral offset y."""
    lp = np.zeros((T, NL, 3))
    lp[..., 0] = 1.5 - SP.link_length_m * np.arange(NL)
    lp[..., 1] = y
    return lp


def _log(T: int = 10, *, y: float = 0.005) -> dict[str, np.ndarray]:
    sat = np.zeros((T, NJ), dtype=bool)
    sat[:3, 0] = True  # head joint, 3 ticks
    sat[5, 14] = True  # tail joint, 1 tick
    proj = np.zeros(T, dtype=bool)
    proj[[1, 2]] = True
    tau = np.full((T, NJ), 1.0)
    tau[4, 7] = -2.4
    cur = np.zeros((T, NJ))
    cur[2, 3] = SP.actuator.peak_current_a
    wall = np.zeros((T, NL))
    wall[6, 2] = 3.0
    return {"sat_active": sat, "proj_active": proj, "tau": tau, "current": cur, "wall_force": wall,
            "link_pose": _straight_pose(T, y)}


def _meta(**kw) -> dict:
    return {**SceneParams(**kw).to_dict()}


def test_exact_statistics_on_synthetic_log():
    rep = saturation_report({"a": (_log(), _meta(clearance=1.4))})["a"]
    assert rep["n_ticks"] == 10
    s = rep["sat"]
    assert s["any_frac"] == pytest.approx(4 / 10)
    assert s["joint_tick_frac"] == pytest.approx(4 / (10 * NJ))
    assert s["per_joint_frac"][0] == pytest.approx(0.3) and s["per_joint_frac"][14] == pytest.approx(0.1)
    # joint s = (i+1)/16: joint 0 in the head third, joint 14 in the tail third (5 joints each)
    assert s["per_region_frac"]["head"] == pytest.approx(3 / (10 * 5))
    assert s["per_region_frac"]["tail"] == pytest.approx(1 / (10 * 5))
    assert s["per_region_frac"]["middle"] == 0.0
    assert rep["projection"]["active_frac"] == pytest.approx(0.2)
    t = rep["torque"]
    assert t["min_margin_nm"] == pytest.approx(2.5 - 2.4)
    assert t["per_joint_min_margin_nm"][7] == pytest.approx(0.1)
    assert t["per_joint_min_margin_nm"][0] == pytest.approx(1.5)
    assert t["median_margin_nm"] == pytest.approx(1.5)
    assert t["near_limit_frac"] == 0.0
    assert rep["current"]["max_norm"] == pytest.approx(1.0)
    c = rep["clearance"]
    half_w = 0.5 * 1.4 * SP.diameter_m
    assert c["min_margin_m"] == pytest.approx(half_w - 0.005 - SP.radius_m, abs=1e-12)
    assert c["contact_frac"] == 0.0
    assert rep["wall"]["contact_frac"] == pytest.approx(0.1)
    assert rep["wall"]["max_force_n"] == pytest.approx(3.0)


def test_link_centre_uses_heading():
    scene = build_scene(SceneParams(clearance=1.4), SP)
    lp = _straight_pose(1, 0.0)
    lp[0, 5] = [1.0, 0.02, math.pi / 2]  # link 5 points to +y: its centre is half a link below
    m = link_clearance_margins(lp, scene)
    half_w = 0.5 * scene.width_m
    assert m[0, 5] == pytest.approx(half_w - abs(0.02 - 0.5 * SP.link_length_m) - SP.radius_m, abs=1e-12)
    assert m[0, 0] == pytest.approx(half_w - SP.radius_m, abs=1e-12)
    e = link_clearance_margins(lp, scene, at="ends")  # rear end 0.02 - 0.08 = -0.06
    assert e[0, 5] == pytest.approx(half_w - 0.06 - SP.radius_m, abs=1e-12)
    assert e[0, 0] == pytest.approx(half_w - SP.radius_m, abs=1e-12)
    with pytest.raises(ValueError, match="at="):
        link_clearance_margins(lp, scene, at="middle")


def test_pooling_open_ground_and_errors(tmp_path):
    rep = saturation_report({"a": [(_log(10), _meta()), (_log(30, y=-0.01), _meta())],
                             "b": (_log(), _meta(walls=False))})
    assert rep["a"]["n_trials"] == 2 and rep["a"]["n_ticks"] == 40
    assert rep["a"]["clearance"]["min_margin_m"] == pytest.approx(0.5 * 1.4 * SP.diameter_m - 0.01 - SP.radius_m)
    assert rep["b"]["clearance"] is None
    bad = _log()
    del bad["tau"]
    with pytest.raises(ValueError, match="tau"):
        saturation_report({"a": (bad, _meta())})
    bad = _log()
    bad["sat_active"] = bad["sat_active"][:, :3]
    with pytest.raises(ValueError, match="shape"):
        saturation_report({"a": (bad, _meta())})
    with pytest.raises(ValueError):
        saturation_report({})
    paths = plot_saturation(rep, tmp_path)
    assert len(paths) == 3
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_real_traversal_matches_rig_geometry():
    from snakeop.control.fixed import fixed_open_space
    from snakeop.control.loop import LoopConfig, run_traversal
    from snakeop.dynamics.rig import Rig

    scene = build_scene(SceneParams(clearance=1.4, length_m=1.0), SP)
    rig = Rig(scene, sensor_noise=False)
    tr = run_traversal(rig, fixed_open_space(), config=LoopConfig(time_limit_s=2.0))  # the measured gait below
    rep = saturation_report({"fixed": tr})["fixed"]
    log = tr.log
    assert rep["projection"]["active_frac"] == pytest.approx(float(np.mean(log["proj_active"])))
    # independent link centres: the bodies' centres of mass (ipos = half a link behind the joint)
    com_y = rig.data.xipos[rig.link_body_ids, 1]  # straight pipe along x: lateral offset = y
    expect = 0.5 * scene.width_m - (np.abs(com_y) + SP.radius_m)
    got = link_clearance_margins(log["link_pose"][-1:], scene)[0]
    np.testing.assert_allclose(got, expect, atol=1e-9)
    assert rep["clearance"]["min_margin_m"] > -2e-3  # soft contacts: sub-millimetre penetration
    # the report's torques are the plant's: the last logged row is MuJoCo's actuator force
    np.testing.assert_array_equal(log["tau"][-1], rig.data.actuator_force)
    peak = SP.actuator.peak_torque_nm
    tau_max = np.abs(log["tau"]).max(axis=0)
    np.testing.assert_allclose(rep["torque"]["per_joint_min_margin_nm"], peak - tau_max, atol=1e-12)
    # this gait in this pipe drives joints into the servo's torque limit (derated by the
    # winding temperature, measured 2.4e-4 N m below peak): a margin of ~0, not negative,
    # and a non-trivial share of joint-ticks within 1 % of the limit (measured 7.8 %)
    assert 0.0 <= rep["torque"]["min_margin_nm"] < 0.01 * peak
    assert rep["torque"]["near_limit_frac"] > 0.01
    assert np.all(tau_max <= peak + 1e-12)
