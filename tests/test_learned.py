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
                     "gano_w48_boundary", "gano_w48_boundary2", "gano_w48_regimes")
_NOT_ABLATIONS = ("gano_w48_rwr", "gano_w48_median", "gano_w48_boundary", "gano_w48_boundary2", "gano_w48_regimes")


@pytest.mark.parametrize("name", [*SHIPPED_OPERATORS, "recurrent", "recurrent_boundary", "recurrent_boundary2",
                                  "recurrent_regimes"])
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
    period_ticks = SPEC.control_hz * 2 * np.pi / shipped_nominal().omega_rad_s
    assert ck.config.window >= period_ticks  # the input spans a gait cycle
    if ck.kind == "operator":
        assert ck.config.receptive_field >= period_ticks
