"""Round 6 of the curvature channel: driver noise on b_0 (DART), the scene mix with
S-bends and a κ range, and the self-read diagnostic (does a student copy its own bend?)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math

import numpy as np
import pytest
from _steer import steer_checkpoint

from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.core.contract import Corrections, SceneInfo
from snakeop.core.errors import SpecError
from snakeop.core.spec import SnakeSpec
from snakeop.dynamics.passage import Arc, PassageParams
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.experiments.steer_dagger import (DriverNoise, HeadOffsetNoise, SceneMix, SteerExpertConfig, _driver,
                                              scene_kind, self_read_gain, steering_scenes)
from snakeop.operator.checkpoint import save_checkpoint
from snakeop.operator.model import GaitOperator, OperatorConfig
from snakeop.operator.policies import asset_checkpoint

SPEC = SnakeSpec()


class _Fixed:
    """A policy with fixed, distinct corrections (to see what the wrapper passes through)."""

    name = "fixed_corrections"
    privileged = False

    def reset(self, info, *, seed=0):
        n = info.spec.n_joints
        self.c = Corrections(np.linspace(-0.1, 0.1, n), np.linspace(0.2, 0.3, n), np.full(n, -0.05),
                             width_estimate_m=0.07, head_offset_rad=0.05)

    def __call__(self, obs):
        return self.c


def _noise_series(noise: DriverNoise, n: int, seed: int):
    w = HeadOffsetNoise(_Fixed(), noise)
    w.reset(SceneInfo(spec=SPEC), seed=seed)
    out = [w(None) for _ in range(n)]
    return w, out


def test_driver_noise_is_an_ou_process_of_the_stated_std_and_correlation_time():
    noise = DriverNoise(std_rad=0.08, tau_s=0.1)
    dt = SPEC.control_period_s
    _, out = _noise_series(noise, 40_000, seed=3)
    x = np.array([c.head_offset_rad for c in out]) - 0.05  # the wrapped policy's own b_0 is 0.05
    assert np.std(x) == pytest.approx(0.08, rel=0.06)
    assert abs(np.mean(x)) < 0.01
    lag = int(round(noise.tau_s / dt))
    r = np.corrcoef(x[:-lag], x[lag:])[0, 1]
    assert r == pytest.approx(math.exp(-lag * dt / noise.tau_s), abs=0.04)  # e^-1 at one τ
    r1 = np.corrcoef(x[:-1], x[1:])[0, 1]
    assert r1 == pytest.approx(math.exp(-dt / noise.tau_s), abs=0.01)


def test_the_noise_touches_b0_only_and_is_seeded():
    w, a = _noise_series(DriverNoise(std_rad=0.05), 50, seed=7)
    inner = w.inner.c
    for c in a:
        np.testing.assert_array_equal(c.amp, inner.amp)
        np.testing.assert_array_equal(c.phase, inner.phase)
        np.testing.assert_array_equal(c.impedance, inner.impedance)
        assert c.width_estimate_m == inner.width_estimate_m
    _, b = _noise_series(DriverNoise(std_rad=0.05), 50, seed=7)
    _, c = _noise_series(DriverNoise(std_rad=0.05), 50, seed=8)
    assert [x.head_offset_rad for x in a] == [x.head_offset_rad for x in b]
    assert [x.head_offset_rad for x in a] != [x.head_offset_rad for x in c]
    # state round trip: the continuation after set_state is the same
    w2, _ = _noise_series(DriverNoise(std_rad=0.05), 10, seed=7)
    st = w2.get_state()
    nxt = [w2(None).head_offset_rad for _ in range(5)]
    w2.set_state(st)
    assert [w2(None).head_offset_rad for _ in range(5)] == nxt


@pytest.mark.parametrize("kw", [dict(std_rad=-0.1), dict(std_rad=0.5), dict(tau_s=0.0)])
def test_bad_noise_is_refused(kw):
    with pytest.raises(SpecError):
        DriverNoise(**kw)


def test_a_noisy_driver_bends_the_body_but_the_straights_label_stays_zero():
    """The executed bend moves with the noise; the expert's label (the true curvature) does not."""
    p = SceneParams(fixture="straight", clearance=1.7, friction=0.4, length_m=1.0, seed=5)
    cmds = {}
    for std in (0.0, 0.1):
        drv = _driver("expert_nominal", "", SPEC, SteerExpertConfig(), DriverNoise(std_rad=std, tau_s=1.0))
        tr = run_traversal(Rig(build_scene(p), seed=p.seed), drv, config=LoopConfig(time_limit_s=6.0, log_sensors=False),
                           seed=p.seed)
        cmds[std] = np.asarray(tr.log["q_cmd"])
        assert np.all(np.abs(cmds[std]) <= SPEC.joint_limit_rad + 1e-12)
        expert = drv.policy.inner if std else drv.policy  # the noise wraps the expert
        assert isinstance(drv.policy, HeadOffsetNoise) == bool(std)
        np.testing.assert_array_equal(expert.joint_offsets(), 0.0)  # the label: a straight does not bend
    d = np.abs(cmds[0.1][:, 0] - cmds[0.0][:, 0])
    assert d.mean() > 0.02  # the head joint's command carries the noise


def test_the_default_mix_draws_the_shipped_rounds_scenes():
    """The shipped steering data (STEER_CARD) was drawn before `SceneMix` existed: same scenes."""
    a = steering_scenes(150, 20261216)
    digest = hashlib.sha256(json.dumps([p.to_dict() for p in a], sort_keys=True, default=str).encode()).hexdigest()
    assert digest[:16] == "0854fd523776a162"
    assert steering_scenes(150, 20261216, SceneMix())[5].to_dict() == a[5].to_dict()


def test_s_bends_turn_both_ways_and_the_kappa_range_holds():
    mix = SceneMix(clearance=(1.3, 1.5), elbow=0.2, arc=0.2, s_bend=0.4)
    a = steering_scenes(200, 11, mix)
    kinds = [scene_kind(p) for p in a]
    assert set(kinds) == {"elbow", "arc", "s_bend", "straight", "rubble", "tray"}
    assert 0.3 < kinds.count("s_bend") / len(a) < 0.5
    for p in a:
        assert 1.3 <= p.clearance <= 1.5
        if scene_kind(p) == "s_bend":
            arcs = [x for x in p.pieces if isinstance(x, Arc)]
            assert len(arcs) == 2 and arcs[0].angle_rad * arcs[1].angle_rad < 0
            for x in arcs:
                deg = abs(math.degrees(x.angle_rad))
                assert 45 <= deg <= 120 and abs(deg - 60) >= 5  # never the held-out 60° / 135° pair
    sb = next(p for p in a if scene_kind(p) == "s_bend")
    assert isinstance(sb, PassageParams)
    build_scene(sb)  # buildable at κ 1.3


@pytest.mark.parametrize("kw", [dict(clearance=(1.5, 1.4)), dict(clearance=(0.9, 1.4)), dict(elbow=0.7, arc=0.5),
                                dict(s_bend=-0.1)])
def test_bad_mixes_are_refused(kw):
    with pytest.raises(SpecError):
        SceneMix(**kw)


def test_self_read_gain_of_a_silent_student_is_zero_and_a_plain_checkpoint_is_refused(tmp_path):
    cfg = OperatorConfig(width=8, window=96, n_s=32, n_modes=6, temporal_dilations=(1, 2, 4), projection_width=8,
                         steer=True)
    save_checkpoint(GaitOperator(cfg), tmp_path / "silent", spec=SPEC)
    r = self_read_gain(tmp_path / "silent", duration_s=3.0)
    assert r["gain"] == 0.0 and r["predicted_rad"] == [0.0] * 4
    with pytest.raises(SpecError, match="duration_s"):
        self_read_gain(tmp_path / "silent", duration_s=1.0)  # shorter than one window: nothing to read
    with pytest.raises(SpecError, match="no curvature channel"):
        self_read_gain(asset_checkpoint("gano_w48_boundary"), duration_s=3.0)


@pytest.mark.parametrize("frac,deadband", [(0.5, 0.05), (0.5, 0.25), (-0.2, 0.05), (0.1, 0.1)])
def test_the_deadband_soft_thresholds_b0_and_leaves_the_other_channels(tmp_path, frac, deadband):
    from snakeop.core.bounds import CorrectionBounds
    from snakeop.core.contract import Observation
    from snakeop.operator.policies import FieldPolicy

    ck = steer_checkpoint(tmp_path, frac)
    nj, nl = SPEC.n_joints, SPEC.n_links
    obs = Observation(0.0, np.zeros(nj), np.zeros(nj), np.zeros(nj), np.zeros((nl, 3)),
                      np.zeros(len(SPEC.strip_names)), np.ones(nl, bool))
    out = {}
    for d in (0.0, deadband):
        pol = FieldPolicy(ck, kind="operator", spec=SPEC, deadband_rad=d)
        pol.reset(SceneInfo(spec=SPEC))
        out[d] = pol(obs)
    b = frac * CorrectionBounds().head_offset_rad
    assert out[0.0].head_offset_rad == pytest.approx(b, rel=1e-6)
    assert out[deadband].head_offset_rad == pytest.approx(math.copysign(max(abs(b) - deadband, 0.0), b), abs=1e-7)
    for ch in ("amp", "phase", "impedance"):
        np.testing.assert_array_equal(getattr(out[deadband], ch), getattr(out[0.0], ch))


def test_a_deadband_needs_a_steering_checkpoint_and_a_sane_width(tmp_path):
    from snakeop.operator.policies import FieldPolicy

    with pytest.raises(SpecError, match="steering checkpoint"):
        FieldPolicy(asset_checkpoint("gano_w48_boundary"), kind="operator", spec=SPEC, deadband_rad=0.05)
    ck = steer_checkpoint(tmp_path, 0.5)
    for bad in (-0.01, 0.5, float("nan")):
        with pytest.raises(SpecError):
            FieldPolicy(ck, kind="operator", spec=SPEC, deadband_rad=bad)


def test_the_shipped_dart_student_reproduces_its_recorded_self_read_gain():
    """`gano_w48_steer_dart`'s self-read gain as recorded in docs/analysis/steer_rounds_r6.json
    (0.40, against 0.83 for round 5's channel-alone round-0 student)."""
    r = self_read_gain(asset_checkpoint("gano_w48_steer_dart"))
    assert r["gain"] == pytest.approx(0.3997, abs=2e-3)
    assert abs(r["predicted_rad"][1]) < 0.01  # no imposed bend: no predicted bend


def test_the_blocks_share_walls_bends_and_changes_nothing_at_zero():
    """blocks=0 draws exactly the scenes drawn before the share existed; blocks>0 walls that
    share of the arcs and S-bends with blocks (and no straight passage or elbow)."""
    base = SceneMix(clearance=(1.4, 1.9), elbow=0.15, arc=0.35, s_bend=0.35)
    a = steering_scenes(60, 20261220, base)
    # the digest of these 60 scenes as the code before the share (6121a53) drew them
    digest = hashlib.sha256(json.dumps([p.to_dict() for p in a], sort_keys=True, default=str).encode()).hexdigest()
    assert digest[:16] == "c1d80c86632b5b47"
    assert all(getattr(p, "wall", "continuous") == "continuous" for p in a if isinstance(p, PassageParams))
    c = steering_scenes(400, 20261220, dataclasses.replace(base, blocks=0.5))
    bends = [p for p in c if isinstance(p, PassageParams)]
    walled = [p for p in bends if p.wall == "blocks"]
    assert 0.4 < len(walled) / len(bends) < 0.6
    assert all(0.0 <= p.loose_fraction <= 0.3 for p in walled)
    assert {scene_kind(p) for p in walled} == {"arc_blocks", "s_bend_blocks"}
    assert all(p.wall == "continuous" for p in bends if p not in walled)
    build_scene(walled[0])
    with pytest.raises(SpecError):
        SceneMix(blocks=1.5)
