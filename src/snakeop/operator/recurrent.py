"""Recurrent-policy baseline: a GRU over the flattened proprioceptive vector.

The baseline deliberately has no body structure: each tick's field column (C, S) is
flattened into one global vector, a GRU integrates it over time, and a linear head
gives 3 × n_joints bounded corrections (ΔA, Δφ, Δk per joint), with the same smooth
``bound · tanh`` saturation and zero-initialised head as the operator, so an
untrained policy is the pure serpenoid.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from snakeop.core.bounds import CorrectionBounds, OutputScaling
from snakeop.core.config import known_kwargs
from snakeop.core.errors import check_int, check_range
from snakeop.operator.fields import N_CHANNELS, body_grid, interpolation_matrix
from snakeop.operator.regimes import check_regimes, commit

__all__ = ["RecurrentConfig", "RecurrentPolicy", "grid_to_joints", "joint_body_s"]


def joint_body_s(n_joints: int) -> np.ndarray:
    """The body coordinate the learned models place joint i at: s = (i+1)/(n_joints+1)."""
    return (np.arange(n_joints) + 1.0) / (n_joints + 1.0)


def grid_to_joints(n_s: int, n_joints: int) -> np.ndarray:
    """Linear interpolation (n_joints, n_s) from the body grid to the joints (`joint_body_s`)."""
    return interpolation_matrix(body_grid(n_s), joint_body_s(n_joints))


@dataclass(frozen=True)
class RecurrentConfig(OutputScaling):
    """Architecture of `RecurrentPolicy`.

    Attributes:
        n_channels: field channels C. n_s: grid points S. window: ticks T per sample.
        n_joints: joints (outputs are K × n_joints). hidden: GRU width. n_layers: GRU layers.
        max_delta_*: output bounds, as in `OperatorConfig`.
        steer, max_head_offset_rad: the curvature-offset output channel, as in `OperatorConfig`.
        regimes: candidate fields and a committing regime head, as in `OperatorConfig`.
    """

    n_channels: int = N_CHANNELS
    n_s: int = 32
    window: int = 20
    n_joints: int = 15
    hidden: int = 64
    n_layers: int = 1
    max_delta_amplitude_rad: float = CorrectionBounds().amp_rad
    max_delta_phase_rad: float = CorrectionBounds().phase_rad
    max_delta_impedance: float = CorrectionBounds().impedance
    steer: bool = False
    max_head_offset_rad: float = CorrectionBounds().head_offset_rad
    regimes: int = 1

    def __post_init__(self) -> None:
        check_regimes(self.regimes)
        for name, lo, hi in (("n_channels", 1, 1024), ("n_s", 4, 4096), ("window", 1, 10_000),
                             ("n_joints", 1, 1024), ("hidden", 1, 4096), ("n_layers", 1, 16)):
            check_int(name, getattr(self, name), lo, hi)
        if not isinstance(self.steer, bool):
            raise ValueError(f"steer={self.steer!r} must be true or false")
        for name in ("max_delta_amplitude_rad", "max_delta_phase_rad", "max_delta_impedance", "max_head_offset_rad"):
            check_range(name, getattr(self, name), 0.0, 10.0, lo_open=True)


    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "RecurrentConfig":
        return cls(**known_kwargs(cls, data))


class RecurrentPolicy(nn.Module):
    """GRU policy: window (B, C, S, T) → corrections at the joints (B, K, n_joints), K = 3 or 4."""

    def __init__(self, config: RecurrentConfig) -> None:
        super().__init__()
        if not isinstance(config, RecurrentConfig):
            raise ValueError("config must be a RecurrentConfig")
        self.config = config
        c = config
        self.gru = nn.GRU(c.n_channels * c.n_s, c.hidden, num_layers=c.n_layers, batch_first=True)
        R = c.regimes
        self.head = nn.Linear(c.hidden, c.n_outputs * c.n_joints * R + (R if R > 1 else 0))
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)
        self.register_buffer("bounds", torch.tensor(c.bounds, dtype=torch.float32), persistent=False)

    def _candidates(self, h_last: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw candidates (B, R, K, n_joints) and regime logits (B, R) (zeros for one regime)."""
        c = self.config
        z = self.head(h_last)
        n = c.n_outputs * c.n_joints * c.regimes
        fields = z[:, :n].reshape(-1, c.regimes, c.n_outputs, c.n_joints)
        logits = z[:, n:] if c.regimes > 1 else torch.zeros(z.shape[0], 1, dtype=z.dtype, device=z.device)
        return fields, logits

    def _out(self, h_last: torch.Tensor) -> torch.Tensor:
        fields, logits = self._candidates(h_last)
        z = fields[:, 0] if self.config.regimes == 1 else commit(fields, logits)
        return torch.tanh(z) * self.bounds[None, :, None]

    def regime_outputs(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Every candidate, bounded, and the regime logits: ((B, R, K, n_joints), (B, R))."""
        fields, logits = self._candidates(self._last(x))
        return torch.tanh(fields) * self.bounds[None, None, :, None], logits

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Args: x (B, C, S, T), run from a zero hidden state. Returns (B, K, n_joints)."""
        c = self.config
        if x.dim() != 4 or x.shape[1] != c.n_channels or x.shape[2] != c.n_s:
            raise ValueError(f"x must be (B, {c.n_channels}, {c.n_s}, T), got {tuple(x.shape)}")
        return self._out(self._last(x))

    def _last(self, x: torch.Tensor) -> torch.Tensor:
        b, _, _, t = x.shape
        y, _ = self.gru(x.permute(0, 3, 1, 2).reshape(b, t, -1))
        return y[:, -1]

    def init_state(self, batch: int = 1) -> torch.Tensor:
        p = next(self.parameters())
        return torch.zeros(self.config.n_layers, batch, self.config.hidden, dtype=p.dtype, device=p.device)

    def step(self, x_t: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Streaming tick with carried hidden state: x_t (B, C, S) → (u (B, K, n_joints), h)."""
        y, h = self.gru(x_t.reshape(x_t.shape[0], 1, -1), h)
        return self._out(y[:, -1]), h
