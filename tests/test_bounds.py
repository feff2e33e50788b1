"""One bounds object: every layer that limits corrections reads the same CorrectionBounds."""

import math

import gymnasium as gym
import numpy as np
import pytest

from snakeop.control.nominal import open_space_nominal
from snakeop.control.pipeline import GaitPipeline, ZeroPolicy
from snakeop.control.registry import make_controller
from snakeop.core.bounds import CorrectionBounds
from snakeop.core.contract import SceneInfo
from snakeop.core.spec import SnakeSpec
from snakeop.operator.model import OperatorConfig
from snakeop.operator.policies import FieldPolicy, asset_checkpoint
from snakeop.operator.recurrent import RecurrentConfig

SPEC = SnakeSpec()


def _layers(pipe: GaitPipeline) -> dict[str, tuple[float, ...]]:
    pipe.reset(SceneInfo(spec=SPEC))
    g, imp = pipe.gait, pipe.impedance
    return {
        "pipeline": pipe.bounds.magnitudes,
        "eq3_clip": (g.max_delta_amp, g.max_delta_phase, imp.max_delta_k),
        "eq3_rates": (g.max_amp_rate, g.max_phase_rate),
        "bounds_rates": (pipe.bounds.amp_rate_rad_s, pipe.bounds.phase_rate_rad_s),
    }


@pytest.mark.parametrize("name", ["fixed", "impedance", "gano", "recurrent"])
def test_every_layer_of_a_controller_reads_the_same_bounds(name):
    layers = _layers(make_controller(name))
    assert layers["pipeline"] == layers["eq3_clip"]
    assert layers["eq3_rates"] == layers["bounds_rates"]


def test_model_output_scaling_defaults_are_the_bounds():
    b = CorrectionBounds().magnitudes
    assert OperatorConfig().bounds == b and RecurrentConfig().bounds == b


@pytest.mark.parametrize("ckpt,kind", [("gano_w48", "operator"), ("gano_w24", "operator"),
                                       ("recurrent", "recurrent")])
def test_shipped_checkpoints_scale_outputs_by_the_pipeline_bounds(ckpt, kind):
    pol = FieldPolicy(asset_checkpoint(ckpt), kind=kind, spec=SPEC, backend="fast" if kind == "operator" else "torch")
    pipe = GaitPipeline(pol)
    assert pipe.bounds.magnitudes == pol.runtime.config.bounds
    with pytest.raises(ValueError, match="disagree"):
        GaitPipeline(pol, bounds=CorrectionBounds(phase_rad=0.5))


def test_env_phase_action_reaches_the_full_bound():
    """The first landing's env scaled Δφ to ±1.2 rad but clipped it at 0.5 rad in Eq. 3."""
    # around the spec's open-space gait (its phase lag is what `want` below is built from)
    env = gym.make("snakeop/SnakeConfined-v0", scene={"walls": False, "length_m": 3.0},
                   nominal=open_space_nominal(SPEC)).unwrapped
    env.reset(seed=0)
    nj = SPEC.n_joints
    a = np.zeros(3 * nj)
    a[nj:2 * nj] = 1.0  # Δφ = +bound on every joint
    for _ in range(240):  # 3 s: the phase rate limit moves the tail's phase at most pi / 1.5 s
        env.step(a)
    b = env.bounds.phase_rad
    assert b == CorrectionBounds().phase_rad
    want = np.arange(nj) * (SPEC.gait.phase_lag_rad + b)
    err = (env.pipeline.gait.psi - want + math.pi) % (2 * math.pi) - math.pi
    np.testing.assert_allclose(err, 0.0, atol=1e-9)


def test_the_gait_refuses_nothing_silently_beyond_the_bounds():
    # the spec's stiffness (mid-range), so the +0.3 clip shows in k (the tuned nominal sits at the top)
    pipe = GaitPipeline(ZeroPolicy(), bounds=CorrectionBounds(amp_rad=0.1, phase_rad=0.2, impedance=0.3),
                        nominal=open_space_nominal(SPEC))
    layers = _layers(pipe)
    assert layers["eq3_clip"] == (0.1, 0.2, 0.3)
    k, _ = pipe.impedance.gains(np.full(SPEC.n_joints, 5.0))
    np.testing.assert_allclose(k, np.clip(SPEC.actuator.stiffness_nm_per_rad * math.exp(0.3),
                                          *SPEC.actuator.stiffness_range_nm_per_rad))
