"""A steering checkpoint with a known output, shared by the curvature-channel tests."""

from __future__ import annotations

import math

import torch

from snakeop.core.bounds import CorrectionBounds
from snakeop.core.spec import SnakeSpec
from snakeop.operator.checkpoint import save_checkpoint
from snakeop.operator.model import GaitOperator, OperatorConfig

SPEC = SnakeSpec()
SMALL = dict(width=8, window=20, n_s=16, n_modes=6, temporal_dilations=(1, 2, 4), projection_width=8)


def steer_checkpoint(tmp_path, b_frac: float, max_b: float = CorrectionBounds().head_offset_rad):
    """A steering operator whose b channel is the constant b_frac · bound (all else zero)."""
    cfg = OperatorConfig(**(SMALL | {"window": 96, "n_s": 32, "n_modes": 12, "temporal_dilations": (1, 2, 4, 8, 16, 16)}),
                         steer=True, max_head_offset_rad=max_b)
    m = GaitOperator(cfg)
    with torch.no_grad():
        m.proj2.weight.zero_()
        m.proj2.bias.zero_()
        m.proj2.bias[3] = math.atanh(b_frac)
    return save_checkpoint(m, tmp_path / "steer", spec=SPEC)
