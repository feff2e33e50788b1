"""The width bound and the clearance estimator (free supervision from the simulator)."""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from scipy.signal import lfilter

from snakeop.cli import main as cli_main
from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.control.nominal import shipped_nominal
from snakeop.control.pipeline import GaitPipeline, ZeroPolicy
from snakeop.core.contract import Corrections, SceneInfo
from snakeop.core.errors import SpecError
from snakeop.core.spec import SnakeSpec
from snakeop.dynamics import Rig, build_scene, SceneParams
from snakeop.dynamics.passage import PassageParams, Straight
from snakeop.experiments.clearance import (ClearanceDataConfig, body_clearance, collect_clearance_data,
                                           load_clearance_data)
from snakeop.operator.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from snakeop.operator.clearance import (ClearanceConfig, ClearanceEstimator, ClearanceFeatures, ClearanceNet,
                                        pinball_loss)
from snakeop.operator.clearance_train import ClearanceTrainConfig, train_clearance
from snakeop.operator.model import GaitOperator, OperatorConfig
from snakeop.operator.policies import asset_checkpoint
from snakeop.operator.runtime import OperatorRuntime
from snakeop.operator.width import WithClearanceEstimate, WithTrueWidth, load_clearance_estimator
from snakeop.serpenoid import WidthFit, envelope_width

SPEC = SnakeSpec()
NOM = shipped_nominal()


# ---- the width bound ---------------------------------------------------------------------


@pytest.mark.parametrize("width", [0.075, 0.080, 0.084, 0.090])
@pytest.mark.parametrize("dphi", [-0.5, 0.0, 0.5, 1.0])
def test_width_fit_wave_is_as_wide_as_the_passage(width, dphi):
    """The fitted amplitude's wave has the asked width by the chain's forward kinematics."""
    fit = WidthFit(NOM, SPEC)
    lag = NOM.phase_lag_rad + dphi
    a = float(fit.amplitude(width, lag))
    got = envelope_width(dataclasses.replace(NOM, amplitude_rad=a, phase_lag_rad=lag), SPEC)
    assert abs(got - width) < 1.0e-3, (a, got)


def test_width_fit_is_exact_at_the_nominal_and_zero_without_room():
    fit = WidthFit(NOM, SPEC)
    assert float(fit.amplitude(fit.nominal_envelope_m, NOM.phase_lag_rad)) == pytest.approx(NOM.amplitude_rad,
                                                                                            rel=1e-12)
    assert float(fit.amplitude(SPEC.diameter_m, -1.0)) == 0.0
    assert float(fit.amplitude(0.5 * SPEC.diameter_m, -1.0)) == 0.0
    with pytest.raises(ValueError, match="positive amplitude"):
        WidthFit(dataclasses.replace(NOM, amplitude_rad=0.0), SPEC)
    with pytest.raises(ValueError, match="phase lag"):
        WidthFit(dataclasses.replace(NOM, phase_lag_rad=0.0), SPEC)


class _Wide:
    """A policy that asks for a longer, larger wave (+0.4 rad amplitude, +0.5 rad lag)."""

    name, privileged = "wide", False

    def __init__(self, width_m, amp=0.4):
        self.width_m, self.amp = width_m, amp

    def reset(self, info, *, seed=0):
        self.n = info.spec.n_joints

    def __call__(self, obs):
        return Corrections(np.full(self.n, self.amp), np.full(self.n, 0.5), np.zeros(self.n),
                           envelope_width_m=self.width_m)


def _applied_envelope(policy, seconds=8.0):
    """The envelope (`envelope_width`, forward kinematics over a period) of the wave the
    pipeline's gait applies after ``seconds``: its amplitude and its accumulated lag."""
    pipe = GaitPipeline(policy, supervisor=False)
    scene = build_scene(SceneParams(fixture="straight", clearance=3.0))
    run_traversal(Rig(scene, seed=0), pipe, config=LoopConfig(time_limit_s=seconds))
    g = pipe.gait
    lags = np.angle(np.exp(1j * np.diff(g.psi)))  # the accumulated phase is kept modulo 2π
    assert np.ptp(g.amp) < 1e-9 and np.ptp(lags) < 1e-6  # a uniform correction stays uniform
    applied = dataclasses.replace(NOM, amplitude_rad=float(g.amp[0]), phase_lag_rad=float(lags.mean()))
    return envelope_width(applied, SPEC), applied


def test_pipeline_caps_the_wave_to_the_width_bound():
    """A correction that would widen the wave is capped at the bound (the applied wave's
    envelope by forward kinematics), its lag kept; without a bound it is far wider."""
    w = 0.084
    env, applied = _applied_envelope(_Wide(w))
    assert w - 1.5e-3 < env < w + 1.0e-3, env
    assert applied.phase_lag_rad == pytest.approx(NOM.phase_lag_rad + 0.5, abs=1e-6)
    env_free, free = _applied_envelope(_Wide(None))
    assert env_free > w + 5e-3 and free.amplitude_rad == pytest.approx(NOM.amplitude_rad + 0.4, abs=1e-6)
    env_small, small = _applied_envelope(_Wide(0.2, amp=-0.1))  # a bound wider than the wave: no cap
    assert small.amplitude_rad == pytest.approx(NOM.amplitude_rad - 0.1, abs=1e-6)


def test_width_bound_ignores_non_finite_and_keeps_nan_amplitudes_capped():
    _, a = _applied_envelope(_Wide(float("nan")), seconds=3.0)
    _, b = _applied_envelope(_Wide(None), seconds=3.0)
    assert a == b

    class NanAmp(_Wide):
        def __call__(self, obs):
            c = super().__call__(obs)
            c.amp = np.full(self.n, np.nan)  # reads as 0: the cap must still act on the lag's widening
            return c

    env, _ = _applied_envelope(NanAmp(0.075))
    assert env < 0.075 + 1.0e-3


# ---- the estimator --------------------------------------------------------------------------


def test_features_are_exponential_running_mean_and_deviation():
    """Against scipy's IIR filter of the same recursion, started from the first column."""
    cfg = ClearanceConfig(n_s=5, n_channels=3, tau_s=0.1, control_hz=80.0)
    rng = np.random.default_rng(0)
    cols = rng.normal(size=(60, 3, 5))
    f = ClearanceFeatures(cfg)
    got = np.stack([f.update(c) for c in cols])
    a = 1.0 / (cfg.tau_s * cfg.control_hz)
    m = lfilter([a], [1.0, a - 1.0], cols, axis=0, zi=(1 - a) * cols[:1])[0]
    q = lfilter([a], [1.0, a - 1.0], cols ** 2, axis=0, zi=(1 - a) * cols[:1] ** 2)[0]
    np.testing.assert_allclose(got[:, :3], m, atol=1e-12)
    np.testing.assert_allclose(got[:, 3:], np.sqrt(np.maximum(q - m * m, 0)), atol=1e-9)
    bad = cols[0].copy()
    bad[0, 0] = np.nan
    assert np.all(np.isfinite(f.update(bad)))
    with pytest.raises(ValueError, match="column must be"):
        f.update(np.zeros((3, 4)))


def test_numpy_runtime_matches_the_torch_net():
    torch.manual_seed(0)
    cfg = ClearanceConfig()
    net = ClearanceNet(cfg)
    for p in net.parameters():
        torch.nn.init.normal_(p, std=0.3)
    net.feature_mean.normal_()
    net.feature_std.uniform_(0.5, 2.0)
    est = ClearanceEstimator(net, diameter_m=SPEC.diameter_m)
    x = torch.randn(6, cfg.n_features, cfg.n_s)
    want = net(x).detach().numpy()
    got = [est.kappa(xi.numpy().astype(float)) for xi in x]
    np.testing.assert_allclose(got, want, rtol=1e-5)
    assert ClearanceNet(cfg)(x).detach().numpy() == pytest.approx(1.0 + 0.5 * (cfg.kappa_cap - 1.0))


@pytest.mark.parametrize("tau", [0.1, 0.5, 0.9])
def test_pinball_loss_is_minimised_by_the_quantile(tau):
    y = torch.tensor(np.random.default_rng(1).exponential(size=2001))
    grid = np.linspace(0.0, 4.0, 4001)
    losses = [float(pinball_loss(torch.full_like(y, g), y, tau)) for g in grid]
    assert grid[int(np.argmin(losses))] == pytest.approx(np.quantile(y.numpy(), tau), abs=2e-3)


def _synthetic(n_ep=40, per=50, seed=0):
    """κ a known function of one feature plus noise: the τ-quantile is learnable exactly."""
    cfg = ClearanceConfig(n_s=4)
    rng = np.random.default_rng(seed)
    feats, kap, eps, metas = [], [], [], []
    for e in range(n_ep):
        k0 = rng.uniform(1.1, 1.7)
        x = rng.normal(size=(per, cfg.n_features, cfg.n_s)).astype(np.float32)
        x[:, 0, :] = (k0 - 1.4) * 5.0
        feats.append(x)
        kap.append(k0 + 0.03 * rng.normal(size=per))
        eps.append(np.full(per, e))
        metas.append({"episode": e, "driver": "fixed", "config": {"seed": 3, "features": cfg.to_dict()}})
    return cfg, {"features": np.concatenate(feats), "kappa": np.concatenate(kap).astype(np.float32),
                 "episode": np.concatenate(eps), "metas": metas}


def test_training_reaches_the_asked_coverage(tmp_path):
    cfg, data = _synthetic()
    s = train_clearance(data, tmp_path / "ck", config=cfg, train=ClearanceTrainConfig(epochs=40, val_frac=0.3),
                        spec=SPEC, log=None)
    v = s["val"]["all"]
    assert abs(v["coverage"] - (1 - cfg.quantile)) < 0.08, v
    assert v["pinball"] < 0.5 * s["val_constant_quantile"]["pinball"]
    ck = load_checkpoint(tmp_path / "ck", spec=SPEC)
    assert ck.kind == "clearance" and ck.meta["extra"]["n_episodes"] == 40
    with pytest.raises(CheckpointError, match="runtime runs correction models"):
        OperatorRuntime(ck)


def test_training_refuses_mismatched_features(tmp_path):
    cfg, data = _synthetic(n_ep=4)
    with pytest.raises(SpecError, match="tau_s"):
        train_clearance(data, tmp_path / "x", config=dataclasses.replace(cfg, tau_s=2.0), spec=SPEC, log=None)
    with pytest.raises(SpecError, match="features are"):
        train_clearance(data, tmp_path / "x", config=ClearanceConfig(), spec=SPEC, log=None)


@pytest.mark.parametrize("kw", [{"quantile": 0.0}, {"quantile": 1.0}, {"kappa_cap": 1.0}, {"tau_s": -1.0},
                                {"hidden": 0}])
def test_config_refuses_bad_values(kw):
    with pytest.raises(ValueError):
        ClearanceConfig(**kw)


def test_body_clearance_is_the_smallest_under_the_body():
    p = PassageParams(pieces=(Straight(2.0),), clearance=((0.2, 1.8), (0.6, 1.3), (1.0, 1.6)))
    head = np.linspace(0.0, 1.6, 41)
    L = SPEC.body_length_m
    brute = np.array([p.clearance_at(np.linspace(h - L, h, 2001)).min() for h in head])
    np.testing.assert_allclose(body_clearance(p, head, L), brute, atol=1e-3)
    np.testing.assert_array_equal(body_clearance(SceneParams(clearance=1.37), head, L), 1.37)


# ---- the policies, the data run, the CLI and the shipped estimator ------------------------


def test_collection_resumes_and_records_the_scene(tmp_path):
    """Episodes 0-5 of seed 11 hold paper fixtures and a centreline passage: a fixture's κ is
    its clearance, a passage's the profile's κ at or behind the head (never above the head's)."""
    cfg = ClearanceDataConfig(n_episodes=6, episode_s=3.0, drivers=("fixed",), capped_prob=0.5,
                              features=ClearanceConfig(warmup_s=1.0))
    assert collect_clearance_data(tmp_path, cfg)["collected"] == 6
    assert collect_clearance_data(tmp_path, cfg) == {"n_episodes": 6, "collected": 0, "already_there": 6}
    d = load_clearance_data([tmp_path])
    assert d["features"].shape[1:] == (24, 32) and len(d["kappa"]) == len(d["features"]) > 0
    kinds = set()
    for i, m in enumerate(d["metas"]):
        k = d["kappa"][d["episode"] == i]
        assert m["driver"] == "fixed" and m["n_samples"] == len(k) > 0
        sc = m["scene"]
        if isinstance(sc["clearance"], float):
            kinds.add("fixture")
            np.testing.assert_allclose(k, sc["clearance"], rtol=1e-6)
        else:
            kinds.add("passage")
            head = np.load(tmp_path / f"ep_{m['episode']:05d}.npz")["head_s"]
            prof = np.array(sc["clearance"], dtype=float)
            at_head = np.interp(head, prof[:, 0], prof[:, 1])
            assert np.all(k >= prof[:, 1].min() - 1e-6) and np.all(k <= at_head + 1e-6)
    assert kinds == {"fixture", "passage"}
    (tmp_path / "ep_00000.npz").write_bytes(b"not a zip")
    with pytest.raises(SpecError, match="corrupt clearance episode"):
        load_clearance_data([tmp_path])


def test_cli_refuses_bad_arguments_in_one_line(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    for argv, needle in ((["--quantile", "1.5"], "quantile"), (["--out", str(f)], "is a file"),
                         (["--episodes", "-1"], "n_episodes")):
        base = ["clearance", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "o"), "--episodes", "0"]
        code = cli_main(base + argv)
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "d").exists()  # refused before any work


def test_shipped_estimator_is_conservative_on_held_out_episodes():
    ck = load_checkpoint(asset_checkpoint("clearance"), spec=SPEC)
    ex = ck.meta["extra"]
    assert ex["n_episodes"] >= 500 and ex["n_val_episodes"] >= 50
    v = ex["val"]
    assert v["all"]["coverage"] >= 0.85
    assert v["all"]["pinball"] < ex["val_constant_quantile"]["pinball"]
    tight = v["bands"]["1.35-1.45"]
    assert tight["n"] > 0 and tight["overestimate_p90"] < 0.05


def test_estimate_policy_waits_for_warm_up_and_its_state_round_trips():
    est = load_clearance_estimator(asset_checkpoint("clearance"), SPEC)
    pol = WithClearanceEstimate(ZeroPolicy(), est, SPEC, name="t")
    pipe = GaitPipeline(pol)
    scene = build_scene(SceneParams(fixture="straight", clearance=1.4))
    rig = Rig(scene, seed=1)
    pipe.reset(SceneInfo(spec=SPEC))
    obs = rig.observe()
    widths = []
    for n in range(int(3.0 * SPEC.control_hz)):
        rig.apply(pipe.step(obs))
        obs = rig.observe()
        widths.append(pol.last_width_m)
        if n == 200:
            state, rig_state = pipe.get_state(), rig.get_state()
    n_warm = int(est.config.warmup_s * SPEC.control_hz)
    assert all(w is None for w in widths[:n_warm - 1]) and all(w is not None for w in widths[n_warm:])
    floor = envelope_width(NOM, SPEC)  # the bound never narrows the nominal wave
    assert all(floor <= w < 3 * SPEC.diameter_m for w in widths[n_warm:])
    tail = widths[201:]
    pipe.set_state(state)
    rig.set_state(rig_state)
    obs = rig.observe()
    again = []
    for _ in range(len(tail)):
        rig.apply(pipe.step(obs))
        obs = rig.observe()
        again.append(pol.last_width_m)
    assert again == tail


def test_estimate_policy_floor_and_refusals():
    """The floor: on the same observations the default bound is the estimate, or the nominal's
    envelope where the estimate is narrower (in a κ 1.2 pipe it is, on most ticks)."""
    est = load_clearance_estimator(asset_checkpoint("clearance"), SPEC)
    with pytest.raises(SpecError, match="valid floors"):
        WithClearanceEstimate(ZeroPolicy(), est, SPEC, name="t", floor="zero")
    with pytest.raises(SpecError, match="margin_m"):
        WithClearanceEstimate(ZeroPolicy(), est, SPEC, name="t", margin_m=-0.01)
    bare = WithClearanceEstimate(ZeroPolicy(), load_clearance_estimator(asset_checkpoint("clearance"), SPEC), SPEC,
                                 name="bare", floor="none")
    floored = WithClearanceEstimate(ZeroPolicy(), est, SPEC, name="floored")
    pipe = GaitPipeline(floored)
    rig = Rig(build_scene(SceneParams(fixture="straight", clearance=1.2)), seed=1)
    pipe.reset(SceneInfo(spec=SPEC))
    bare.reset(pipe.info)
    obs = rig.observe()
    pairs = []
    for _ in range(int(4.0 * SPEC.control_hz)):
        rig.apply(pipe.step(obs))
        bare(pipe.sanitise(obs))
        pairs.append((bare.last_width_m, floored.last_width_m))
        obs = rig.observe()
    floor = envelope_width(NOM, SPEC)
    warm = [(a, b) for a, b in pairs if a is not None]
    assert len(warm) > 100 and all(b is not None for a, b in warm)
    assert all(b == max(a, floor) for a, b in warm)
    assert sum(a < floor for a, _ in warm) > len(warm) // 2  # the floor binds


def test_true_width_reference_needs_the_scene(tmp_path):
    pol = WithTrueWidth(ZeroPolicy(), name="oracle", margin_m=0.001)
    with pytest.raises(SpecError, match="privileged reference"):
        pol.reset(SceneInfo(spec=SPEC))
    scene = build_scene(SceneParams(fixture="straight", clearance=1.4))
    pol.reset(SceneInfo(spec=SPEC, privileged=scene))
    assert pol.width_m == pytest.approx(scene.width_m - 0.001)
    with pytest.raises(CheckpointError, match="clearance estimator is needed"):
        d = save_checkpoint(GaitOperator(OperatorConfig(width=24)), tmp_path / "op", spec=SPEC)
        load_clearance_estimator(d, SPEC)
