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
