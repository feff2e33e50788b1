"""The learned controllers behind the shared pipeline (with freshly initialised checkpoints)."""

import numpy as np
import pytest

from snakeop.core.contract import SceneInfo
from snakeop.control.fixed import fixed_serpenoid
from snakeop.operator.policies import FieldPolicy, _ablation_channels, gano, recurrent
from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.core.spec import SnakeSpec, SpecError
from snakeop.operator.checkpoint import save_checkpoint
from snakeop.operator.fields import CHANNELS
from snakeop.operator.model import GaitOperator, OperatorConfig
from snakeop.operator.recurrent import RecurrentConfig, RecurrentPolicy

SPEC = SnakeSpec()


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    d = tmp_path_factory.mktemp("ck")
    op = save_checkpoint(GaitOperator(OperatorConfig(width=24)), d / "operator", spec=SPEC)
    rec = save_checkpoint(RecurrentPolicy(RecurrentConfig()), d / "recurrent", spec=SPEC)
    return op, rec


def _run(ctrl):
    rig = Rig(build_scene(SceneParams(fixture="straight", clearance=1.4)), seed=2)
    return run_traversal(rig, ctrl, config=LoopConfig(time_limit_s=1.5), seed=2).log


@pytest.mark.parametrize("backend", ["fast", "torch"])
def test_zero_initialised_operator_is_the_pure_serpenoid(ckpts, backend):
    """The last layer starts at zero, so GANO must command exactly the fixed gait."""
    a = _run(gano(SPEC, checkpoint=ckpts[0], backend=backend))
    b = _run(fixed_serpenoid())
    np.testing.assert_allclose(a["q_cmd"], b["q_cmd"], atol=1e-12)
    assert a["time_inference"].max() > 0


def test_recurrent_zero_init_is_the_pure_serpenoid(ckpts):
    np.testing.assert_allclose(_run(recurrent(SPEC, checkpoint=ckpts[1]))["q_cmd"], _run(fixed_serpenoid())["q_cmd"],
                               atol=1e-12)


def test_ablations_mask_the_right_channels():
    m = _ablation_channels()
    names = lambda idx: {CHANNELS[i] for i in idx}  # noqa: E731
    assert names(m["no_pressure"]) == {"pressure", "pressure_imbalance", "pressure_mask", "pressure_imbalance_mask"}
    assert names(m["no_current"]) == {"current", "current_mask"}
    assert names(m["no_inertial"]) == {"accel", "accel_mask"}
    assert set(CHANNELS) - names(m["angles_only"]) == {"curvature", "curvature_rate", "curvature_mask",
                                                       "curvature_rate_mask"}


def test_bad_checkpoints_are_clear_errors(ckpts, tmp_path):
    with pytest.raises(SpecError, match="ablation"):
        FieldPolicy(ckpts[0], kind="operator", spec=SPEC, ablation="no_brain")
    with pytest.raises(SpecError, match="no checkpoint"):
        gano(SPEC, checkpoint=tmp_path / "missing")  # checked when built, before any simulation
    with pytest.raises(SpecError, match="recurrent"):
        gano(SPEC, checkpoint=ckpts[1])


SHIPPED_OPERATORS = ("gano_w48", "gano_w24", "gano_w64", "gano_w48_rwr", "gano_w48_no_pressure",
                     "gano_w48_no_current", "gano_w48_no_inertial", "gano_w48_angles_only", "gano_w48_median",
                     "gano_w48_boundary", "gano_w48_boundary2", "gano_w48_regimes", "gano_w48_scale",
                     "gano_w48_envelope", "gano_w48_scale_dagger")
_NOT_ABLATIONS = ("gano_w48_rwr", "gano_w48_median", "gano_w48_boundary", "gano_w48_boundary2", "gano_w48_regimes",
                  "gano_w48_scale", "gano_w48_envelope", "gano_w48_scale_dagger")


@pytest.mark.parametrize("name", [*SHIPPED_OPERATORS, "recurrent", "recurrent_boundary", "recurrent_boundary2",
                                  "recurrent_regimes", "recurrent_scale", "recurrent_envelope",
                                  "recurrent_scale_dagger"])
def test_shipped_checkpoints_record_their_data_and_see_a_gait_cycle(name):
    import json

    from snakeop.control.nominal import shipped_nominal
    from snakeop.operator.checkpoint import load_checkpoint
    from snakeop.operator.policies import asset_checkpoint

    ck = load_checkpoint(asset_checkpoint(name), spec=SPEC)
    data = json.loads((asset_checkpoint(name) / "config.json").read_text())["extra"]["data"]
    # counted as labels, scenes and windows, from the DAgger rounds of the dataset card
    assert data["n_labels"] >= 1900 and data["n_scenes"] >= 440 and data["n_windows"] > data["n_labels"]
    assert [d.split("/")[0] for d in data["datasets"]][:3] == ["round0", "round1", "round2"]
    expected_ablation = name.split("gano_w48_")[-1] if name.startswith("gano_w48_") and name not in _NOT_ABLATIONS \
        else "none"
    assert data["ablation"] == expected_ablation
    # the median student says how it was trained; the others are the default squared error
    assert data.get("fit_loss", "mse") == ("l1" if name == "gano_w48_median" else "mse")
    if "boundary" in name:  # one or two further DAgger rounds at the regime boundary
        assert len(data["datasets"]) == (5 if name.endswith("2") else 4) and data["n_labels"] > 2300
    # the regime head: gano_boundary2's five rounds, two candidates, for both networks
    regime_head = name in ("gano_w48_regimes", "recurrent_regimes")
    assert data.get("regimes", 1) == ck.config.regimes == (2 if regime_head else 1)
    if regime_head:
        assert len(data["datasets"]) == 5 and data["n_labels"] == 2705
    if name.endswith(("_scale", "_envelope", "_scale_dagger")):  # the five rounds plus the labels at scale
        assert data["datasets"][5] == "r9/scale" and 1700 < data["n_scenes"] <= 606 + 1220 + 80
        # ... and a sixth DAgger round at κ 1.3-1.5 (80 scenes, 384 accepted labels)
        dagger = name.endswith("_scale_dagger")
        assert len(data["datasets"]) == (7 if dagger else 6)
        assert data["n_labels"] == 2705 + 5042 + (384 if dagger else 0)
    # the amplitude output's coordinates (absent: Eq. 3's joint ΔA), around the shipped nominal
    envelope = name.endswith("_envelope")
    assert data.get("amplitude", "joint") == ("envelope" if envelope else "joint")
    if envelope:
        nom = shipped_nominal()
        assert data["nominal"] == {"amplitude_rad": nom.amplitude_rad, "phase_lag_rad": nom.phase_lag_rad}
    period_ticks = SPEC.control_hz * 2 * np.pi / shipped_nominal().omega_rad_s
    assert ck.config.window >= period_ticks  # the input spans a gait cycle
    if ck.kind == "operator":
        assert ck.config.receptive_field >= period_ticks


def _constant_policy(tmp_path, amplitude, field, phase=None):
    """A recurrent FieldPolicy whose network is replaced by a constant output field (3, n_joints)."""
    data = {"amplitude": amplitude} if phase is None else {"amplitude": amplitude, "phase": phase}
    ck = save_checkpoint(RecurrentPolicy(RecurrentConfig()), tmp_path / f"rec_{amplitude}_{phase}", spec=SPEC,
                         extra={"data": data})
    pol = FieldPolicy(ck, kind="recurrent", spec=SPEC, backend="torch", name="recurrent")
    pol.runtime.step = lambda col: field
    return pol


def test_envelope_amplitude_output_keeps_the_wave_width_at_the_corrected_lag(tmp_path):
    import math

    from snakeop.serpenoid import SerpenoidParams, envelope_width

    n = SPEC.n_joints
    a0, p0 = 0.30, -1.4  # the nominal the pipeline hands the policy (not the shipped one)
    nominal = SerpenoidParams(a0, 6.0, p0)
    dphi = np.linspace(-1.5, 1.5, n)  # beyond the ±1.2 rad bound at both ends
    field = np.stack([np.full(n, 0.05), dphi, np.zeros(n)])
    pol = _constant_policy(tmp_path, "envelope", field)
    pol.reset(SceneInfo(spec=SPEC, nominal=nominal))
    obs = Rig(build_scene(SceneParams(fixture="straight", clearance=4.0)), seed=0).reset(seed=0)
    c = pol(obs)
    lag = p0 + np.clip(dphi, -1.2, 1.2)
    expect = np.array([(a0 + 0.05) * math.sin(x / 2) ** 2 / math.sin(p0 / 2) ** 2 - a0 for x in lag])
    np.testing.assert_allclose(c.amp, expect, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(c.phase, dphi)  # the phase channel is Eq. 3's, untouched
    # a constant correction: the commanded wave is as wide as A + ΔW at the nominal lag
    field_c = np.stack([np.full(n, 0.05), np.full(n, 0.3), np.zeros(n)])
    pol_c = _constant_policy(tmp_path, "envelope", field_c)
    pol_c.reset(SceneInfo(spec=SPEC, nominal=nominal))
    amp = a0 + pol_c(obs).amp[0]
    w = envelope_width(SerpenoidParams(amp, 6.0, p0 + 0.3), SPEC)
    assert w == pytest.approx(envelope_width(SerpenoidParams(a0 + 0.05, 6.0, p0), SPEC), rel=0.01)
    # joint coordinates (every checkpoint without the key) pass ΔA through
    pol_j = _constant_policy(tmp_path, "joint", field)
    pol_j.reset(SceneInfo(spec=SPEC, nominal=nominal))
    np.testing.assert_array_equal(pol_j(obs).amp, field[0])


def test_envelope_labels_are_the_inverse_of_the_policy_read_out(tmp_path):
    from snakeop.core.bounds import CorrectionBounds
    from snakeop.operator.from_targets import envelope_labels
    from snakeop.serpenoid import SerpenoidParams

    rng = np.random.default_rng(3)
    b = CorrectionBounds()
    n = SPEC.n_joints
    U = np.stack([rng.uniform(-0.1, 0.1, (50, n)), rng.uniform(-0.5, 0.5, (50, n)), rng.uniform(-1, 1, (50, n))],
                 axis=1).astype(np.float32)
    a0, p0 = 0.28, -1.51
    W, n_clipped = envelope_labels(U, b, amplitude_rad=a0, phase_lag_rad=p0)
    assert n_clipped == 0 and W.dtype == U.dtype
    np.testing.assert_array_equal(W[:, 1:], U[:, 1:])
    # a longer wave (Δφ > 0) at the label's amplitude is wider: its ΔW is larger than its ΔA
    longer = U[:, 1] > 0.05
    assert np.all(W[:, 0][longer] > U[:, 0][longer])
    for i in range(3):  # the deployed read-out returns the labels' ΔA
        pol = _constant_policy(tmp_path / str(i), "envelope", W[i].astype(np.float64))
        pol.reset(SceneInfo(spec=SPEC, nominal=SerpenoidParams(a0, 6.0, p0)))
        obs = Rig(build_scene(SceneParams(fixture="straight", clearance=4.0)), seed=0).reset(seed=0)
        np.testing.assert_allclose(pol(obs).amp, U[i, 0], atol=2e-7)
    # a label far outside the bound is clipped and counted
    far = U[:1].copy()
    far[0, 0], far[0, 1] = 0.4, 1.1
    Wf, nf = envelope_labels(far, b, amplitude_rad=a0, phase_lag_rad=p0)
    assert nf == n and np.all(Wf[0, 0] == np.float32(b.amp_rad))


def test_a_checkpoint_with_unknown_amplitude_coordinates_is_refused(tmp_path):
    ck = save_checkpoint(RecurrentPolicy(RecurrentConfig()), tmp_path / "bad", spec=SPEC,
                         extra={"data": {"amplitude": "polar"}})
    with pytest.raises(SpecError, match="amplitude coordinates 'polar'"):
        FieldPolicy(ck, kind="recurrent", spec=SPEC, backend="torch")


def test_training_refuses_unknown_amplitude_coordinates_before_any_work(tmp_path):
    from snakeop.operator.workflow import train_from_datasets

    with pytest.raises(SpecError, match="valid amplitude coordinates are joint, envelope"):
        train_from_datasets([tmp_path / "missing"], tmp_path / "out", amplitude="polar")
    assert not (tmp_path / "out").exists()


def test_the_local_lag_field_is_the_lag_between_neighbouring_joints_in_eq3():
    """ψ_i = i (φ + Δφ_i) (Eq. 3) with Δφ = phase_from_lag(δφ): ψ_i − ψ_{i−1} = φ + δφ_i at
    every joint, a constant field is Eq. 3's own, lag_from_phase inverts it, and a bounded
    lag field reads out inside the same bound. Output noise: the neighbours' lag error is
    the noise itself in lag coordinates; in Eq. 3's it is i ε_i − (i−1) ε_{i−1}, whose
    spread grows as √(i² + (i−1)²) along the body."""
    from snakeop.serpenoid import lag_from_phase, phase_from_lag

    n, phi = SPEC.n_joints, -1.51
    i = np.arange(n)
    rng = np.random.default_rng(4)
    lag = rng.uniform(-1.2, 1.2, (20, n))
    dphi = phase_from_lag(lag)
    psi = i * (phi + dphi)
    np.testing.assert_allclose(np.diff(psi, axis=-1), phi + lag[:, 1:], atol=1e-12)
    np.testing.assert_allclose(lag_from_phase(dphi), lag, atol=1e-12)
    np.testing.assert_allclose(phase_from_lag(np.full(n, 0.3)), np.full(n, 0.3), atol=1e-15)
    assert np.all(np.abs(dphi) <= 1.2 + 1e-12)
    eps = rng.normal(0.0, 0.05, (20000, n))
    lag_err = np.diff(i * phase_from_lag(eps), axis=-1)  # the neighbours' lag error, lag coordinates
    joint_err = np.diff(i * eps, axis=-1)  # the same noise on Eq. 3's Δφ
    np.testing.assert_allclose(lag_err, eps[:, 1:], atol=1e-12)
    expect = 0.05 * np.sqrt(i[1:] ** 2 + (i[1:] - 1) ** 2)
    np.testing.assert_allclose(joint_err.std(axis=0), expect, rtol=0.03)


def test_lag_phase_output_reads_out_eq3s_correction_inside_the_bound(tmp_path):
    from snakeop.serpenoid import SerpenoidParams, phase_from_lag

    n = SPEC.n_joints
    lag = np.linspace(-1.5, 1.5, n)  # beyond the ±1.2 rad bound at both ends
    field = np.stack([np.full(n, 0.05), lag, np.full(n, 0.2)])
    obs = Rig(build_scene(SceneParams(fixture="straight", clearance=4.0)), seed=0).reset(seed=0)
    nominal = SerpenoidParams(0.30, 6.0, -1.4)
    pol = _constant_policy(tmp_path, "joint", field, phase="lag")
    pol.reset(SceneInfo(spec=SPEC, nominal=nominal))
    c = pol(obs)
    np.testing.assert_allclose(c.phase, phase_from_lag(np.clip(lag, -1.2, 1.2)), atol=1e-15)
    assert np.all(np.abs(c.phase) <= 1.2)
    np.testing.assert_array_equal(c.amp, field[0])
    np.testing.assert_array_equal(c.impedance, field[2])
    # envelope amplitude coordinates keep the width at the lag read out, not at the raw channel
    pe = _constant_policy(tmp_path, "envelope", field, phase="lag")
    pe.reset(SceneInfo(spec=SPEC, nominal=nominal))
    ref = _constant_policy(tmp_path, "envelope", np.stack([field[0], c.phase, field[2]]))
    ref.reset(SceneInfo(spec=SPEC, nominal=nominal))
    np.testing.assert_allclose(pe(obs).amp, ref(obs).amp, atol=1e-15)


def test_lag_labels_are_the_inverse_of_the_policy_read_out(tmp_path):
    from snakeop.core.bounds import CorrectionBounds
    from snakeop.operator.from_targets import lag_labels
    from snakeop.operator.recurrent import grid_to_joints
    from snakeop.serpenoid import lag_from_phase

    b = CorrectionBounds()
    n, S = SPEC.n_joints, 32
    s = np.linspace(0.0, 1.0, S)
    rng = np.random.default_rng(6)
    # smooth labels on the body grid: a constant, a slope and a bump per label
    U = np.stack([rng.uniform(-0.1, 0.1, (40, S)),
                  rng.uniform(-0.3, 0.3, (40, 1)) + rng.uniform(-0.2, 0.2, (40, 1)) * s
                  + rng.uniform(-0.1, 0.1, (40, 1)) * np.sin(np.pi * s),
                  rng.uniform(-1, 1, (40, S))], axis=1).astype(np.float32)
    L, n_clipped = lag_labels(U, b, n_joints=n)
    assert n_clipped == 0 and L.dtype == U.dtype
    np.testing.assert_array_equal(L[:, [0, 2]], U[:, [0, 2]])
    J = grid_to_joints(S, n)
    for k in range(3):  # the deployed read-out of the network's joint output returns the joint labels
        pol = _constant_policy(tmp_path / str(k), "joint", L[k].astype(np.float64) @ J.T, phase="lag")
        pol.reset(SceneInfo(spec=SPEC))
        obs = Rig(build_scene(SceneParams(fixture="straight", clearance=4.0)), seed=0).reset(seed=0)
        np.testing.assert_allclose(pol(obs).phase, J @ U[k, 1].astype(np.float64), atol=3e-7)
    # a constant label is the same in both coordinates
    c = np.zeros((1, 3, S), np.float32)
    c[0, 1] = 0.4
    np.testing.assert_allclose(lag_labels(c, b, n_joints=n)[0][0, 1], 0.4, atol=1e-6)
    # a steep label's lags leave the bound: clipped and counted
    steep = np.zeros((1, 3, S), np.float32)
    steep[0, 1] = 1.0 * s
    Ls, ns = lag_labels(steep, b, n_joints=n)
    expect = int(np.count_nonzero(np.abs(lag_from_phase(J @ steep[0, 1].astype(np.float64))) > b.phase_rad))
    assert ns == expect > 0
    assert np.all(np.abs(J @ Ls[0, 1].astype(np.float64)) <= b.phase_rad + 1e-6)


def test_unknown_phase_coordinates_are_refused(tmp_path):
    from snakeop.operator.workflow import train_from_datasets

    ck = save_checkpoint(RecurrentPolicy(RecurrentConfig()), tmp_path / "badp", spec=SPEC,
                         extra={"data": {"phase": "spiral"}})
    with pytest.raises(SpecError, match="phase coordinates 'spiral'"):
        FieldPolicy(ck, kind="recurrent", spec=SPEC, backend="torch")
    with pytest.raises(SpecError, match="valid phase coordinates are joint, lag"):
        train_from_datasets([tmp_path / "missing"], tmp_path / "out", phase="spiral")
    assert not (tmp_path / "out").exists()
