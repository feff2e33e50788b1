"""The learned controllers behind the shared pipeline (with freshly initialised checkpoints)."""

import numpy as np
import pytest

from snakeop.control.base import SceneInfo
from snakeop.control.fixed import FixedSerpenoid
from snakeop.control.learned import GANOController, RecurrentController, _ablation_channels
from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.dynamics.spec import SnakeSpec, SpecError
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
    a = _run(GANOController(ckpts[0], backend=backend))
    b = _run(FixedSerpenoid())
    np.testing.assert_allclose(a["q_cmd"], b["q_cmd"], atol=1e-12)
    assert a["time_inference"].max() > 0


def test_recurrent_zero_init_is_the_pure_serpenoid(ckpts):
    np.testing.assert_allclose(_run(RecurrentController(ckpts[1]))["q_cmd"], _run(FixedSerpenoid())["q_cmd"],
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
        GANOController(ckpts[0], ablation="no_brain")
    with pytest.raises(SpecError, match="no checkpoint"):
        GANOController(tmp_path / "missing").reset(SceneInfo(spec=SPEC))
    with pytest.raises(SpecError, match="recurrent"):
        GANOController(ckpts[1]).reset(SceneInfo(spec=SPEC))
