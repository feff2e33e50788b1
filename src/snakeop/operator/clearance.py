"""A clearance estimator: the passage width under the body, read from the proprioceptive fields.

Free supervision from the simulator: every tick of every rollout knows the passage's width
under the body, so this head needs no teacher label. It reads the same body-coordinate
field columns as the operator (`snakeop.operator.fields.FieldBuilder`, C channels × S body
points) through per-point running statistics over about one gait cycle, and gives a
conservative estimate of the clearance ratio κ = width ÷ diameter:

1. features (`ClearanceFeatures`, streaming, numpy): per body point s and channel c, the
   exponential running mean m and standard deviation of the column over ``tau_s``
   (2C features per point);
2. the estimator (`ClearanceNet`): a pointwise network shared over s (the lifting of a
   neural operator), then the body integral as a mean and a maximum over s, then a
   small MLP to one number z; κ̂ = 1 + softplus(z) > 1;
3. trained for the ``quantile`` τ of κ given the features (the pinball loss,
   `pinball_loss`), with κ clipped to ``kappa_cap``: an estimate the true clearance
   exceeds with probability 1 − τ. Beyond ``kappa_cap`` no body shape the gait makes
   touches the walls, so the clearance is not observable and not needed.

The estimate bounds the wave's width (`snakeop.serpenoid.WidthFit`, applied by the
pipeline to ``Corrections.envelope_width_m``): a wave wider than the passage backs up
(docs/results.md §17), so an estimate that errs narrow costs speed and one that errs wide
costs the passage; hence a low quantile.

`ClearanceEstimator` is the 80 Hz runtime: numpy only, one column in, the width (m) out,
None until the running statistics have seen ``warmup_s`` of data.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from snakeop.core.config import known_kwargs
from snakeop.core.errors import check_int, check_range
from snakeop.operator.fields import N_CHANNELS

__all__ = ["ClearanceConfig", "ClearanceFeatures", "ClearanceNet", "ClearanceEstimator", "pinball_loss",
           "pinball_np", "N_FEATURES_PER_CHANNEL", "FEATURE_KEYS", "KAPPA_BANDS", "same_features"]

#: features per field channel and body point: the running mean and standard deviation
N_FEATURES_PER_CHANNEL = 2
#: the `ClearanceConfig` fields that define the features (data and estimator must agree on them)
FEATURE_KEYS = ("n_channels", "n_s", "tau_s", "control_hz")
#: κ bands of the validation table and the data card (lower edges; the last band is open)
KAPPA_BANDS: tuple[float, ...] = (1.0, 1.2, 1.35, 1.45, 1.6, 1.8)


@dataclass(frozen=True)
class ClearanceConfig:
    """Architecture and target of `ClearanceNet` (validated; unknown keys are errors in `from_dict`).

    Attributes:
        n_channels: field channels C (values and masks, as the operator's input).
        n_s: body-grid points S.
        hidden: width of the pointwise network and of the MLP after pooling.
        tau_s: time constant of the running statistics (s); about one gait cycle.
        control_hz: tick rate the running statistics are updated at (Hz).
        warmup_s: the estimate is withheld (None) for this long after a reset (s).
        quantile: τ of the pinball loss, in (0, 1): the estimate is exceeded by the true
            clearance with probability 1 − τ.
        kappa_cap: the training target is min(κ, kappa_cap) (> 1).
    """

    n_channels: int = N_CHANNELS
    n_s: int = 32
    hidden: int = 32
    tau_s: float = 1.0
    control_hz: float = 80.0
    warmup_s: float = 2.0
    quantile: float = 0.05
    kappa_cap: float = 1.8

    def __post_init__(self) -> None:
        check_int("n_channels", self.n_channels, 1, 1024)
        check_int("n_s", self.n_s, 2, 4096)
        check_int("hidden", self.hidden, 1, 4096)
        check_range("tau_s", self.tau_s, 0.0, 60.0, lo_open=True)
        check_range("control_hz", self.control_hz, 0.0, 10_000.0, lo_open=True)
        check_range("warmup_s", self.warmup_s, 0.0, 600.0)
        check_range("quantile", self.quantile, 0.0, 1.0, lo_open=True, hi_open=True)
        check_range("kappa_cap", self.kappa_cap, 1.0, 10.0, lo_open=True)

    @property
    def n_features(self) -> int:
        """Features per body point."""
        return N_FEATURES_PER_CHANNEL * self.n_channels

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ClearanceConfig":
        return cls(**known_kwargs(cls, data))


def same_features(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """The `FEATURE_KEYS` on which two config dicts disagree (empty: the same features)."""
    return [k for k in FEATURE_KEYS if a.get(k) != b.get(k)]


class ClearanceFeatures:
    """Streaming per-point running mean and standard deviation of the field columns.

    ``update(column)`` with a (C, S) column returns the (2C, S) features: rows 0..C−1 the
    running means, rows C..2C−1 the running standard deviations, both exponential with
    factor α = 1 / (tau_s · control_hz) per tick, started from the first column. A
    non-finite entry of the column counts as 0 (the field builder already encodes a
    missing sample as value 0 with mask 0). ``latest`` holds the last features returned.
    """

    def __init__(self, config: ClearanceConfig) -> None:
        self.config = config
        self.alpha = 1.0 / (config.tau_s * config.control_hz)
        self.reset()

    def reset(self) -> None:
        self.n = 0
        self._m: np.ndarray | None = None
        self._q: np.ndarray | None = None
        self.latest: np.ndarray | None = None

    def get_state(self) -> dict:
        return {"n": self.n, "m": None if self._m is None else self._m.copy(),
                "q": None if self._q is None else self._q.copy(),
                "latest": None if self.latest is None else self.latest.copy()}

    def set_state(self, state: dict) -> None:
        self.n = int(state["n"])
        self._m, self._q, self.latest = (None if state[k] is None else np.array(state[k], dtype=float)
                                         for k in ("m", "q", "latest"))

    @property
    def elapsed_s(self) -> float:
        """Seconds of columns seen since the reset."""
        return self.n / self.config.control_hz

    def update(self, column: np.ndarray) -> np.ndarray:
        x = np.nan_to_num(np.asarray(column, dtype=float), nan=0.0, posinf=0.0, neginf=0.0)
        c = self.config
        if x.shape != (c.n_channels, c.n_s):
            raise ValueError(f"column must be ({c.n_channels}, {c.n_s}), got {x.shape}")
        if self._m is None:
            self._m, self._q = x.copy(), x * x
        else:
            a = self.alpha
            self._m += a * (x - self._m)
            self._q += a * (x * x - self._q)
        self.n += 1
        sd = np.sqrt(np.maximum(self._q - self._m * self._m, 0.0))
        self.latest = np.concatenate([self._m, sd], axis=0)
        return self.latest


class ClearanceNet(nn.Module):
    """Features (B, 2C, S) → κ̂ (B,): pointwise network, mean and max over s, MLP, 1 + softplus.

    The input is standardised by the buffers ``feature_mean`` / ``feature_std`` (set from
    the training data, stored with the weights); an untrained net's last layer is zero, so
    it returns 1 + softplus(bias) for every input.
    """

    def __init__(self, config: ClearanceConfig) -> None:
        super().__init__()
        if not isinstance(config, ClearanceConfig):
            raise ValueError("config must be a ClearanceConfig")
        self.config = config
        f, h = config.n_features, config.hidden
        self.register_buffer("feature_mean", torch.zeros(f))
        self.register_buffer("feature_std", torch.ones(f))
        self.point1 = nn.Linear(f, h)
        self.point2 = nn.Linear(h, h)
        self.mix = nn.Linear(2 * h, h)
        self.out = nn.Linear(h, 1)
        nn.init.zeros_(self.out.weight)
        # κ̂ starts at the cap's middle: softplus(b) = (kappa_cap - 1) / 2
        y = 0.5 * (config.kappa_cap - 1.0)
        nn.init.constant_(self.out.bias, math.log(math.expm1(y)))

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        if feat.dim() != 3 or feat.shape[1] != self.config.n_features:
            raise ValueError(f"features must be (B, {self.config.n_features}, S), got {tuple(feat.shape)}")
        x = (feat.transpose(1, 2) - self.feature_mean) / self.feature_std       # (B, S, F)
        h = nn.functional.silu(self.point2(nn.functional.silu(self.point1(x))))  # (B, S, H)
        pooled = torch.cat([h.mean(dim=1), h.amax(dim=1)], dim=1)               # (B, 2H)
        z = self.out(nn.functional.silu(self.mix(pooled)))[:, 0]
        return 1.0 + nn.functional.softplus(z)


def pinball_loss(pred: torch.Tensor, target: torch.Tensor, quantile: float) -> torch.Tensor:
    """Mean quantile (pinball) loss: τ·(y − ŷ) where y ≥ ŷ, (1 − τ)·(ŷ − y) where y < ŷ.

    Minimised over a constant ŷ by the τ-quantile of y."""
    d = target - pred
    return torch.mean(torch.maximum(quantile * d, (quantile - 1.0) * d))


def pinball_np(d: np.ndarray, quantile: float) -> float:
    """`pinball_loss` in numpy, of the errors d = target − prediction (in their dtype)."""
    return float(np.mean(np.maximum(quantile * d, (quantile - 1.0) * d)))


def _silu(x: np.ndarray) -> np.ndarray:
    """x·sigmoid(x); for x below about −709, exp(−x) overflows to inf and the result is −0, as it should be."""
    with np.errstate(over="ignore"):
        return x / (1.0 + np.exp(-x))


class ClearanceEstimator:
    """The numpy runtime of a trained `ClearanceNet`: field column in, width estimate (m) out.

    Args:
        model: the trained net (its weights are copied to numpy).
        diameter_m: the body diameter the clearance ratio is relative to (m).

    ``update(column)`` advances the running statistics one tick and returns κ̂ · diameter,
    or None during the first ``warmup_s`` after a reset.
    """

    def __init__(self, model: ClearanceNet, *, diameter_m: float) -> None:
        self.config = model.config
        self.diameter_m = check_range("diameter_m", diameter_m, 0.0, 10.0, lo_open=True)
        sd = {k: v.detach().cpu().double().numpy() for k, v in model.state_dict().items()}
        self._mu, self._inv_sd = sd["feature_mean"], 1.0 / sd["feature_std"]
        self._w1, self._b1 = sd["point1.weight"].T.copy(), sd["point1.bias"]
        self._w2, self._b2 = sd["point2.weight"].T.copy(), sd["point2.bias"]
        self._wm, self._bm = sd["mix.weight"].T.copy(), sd["mix.bias"]
        self._wo, self._bo = sd["out.weight"][0].copy(), float(sd["out.bias"][0])
        self.features = ClearanceFeatures(self.config)
        self.last_kappa: float | None = None

    def reset(self) -> None:
        self.features.reset()
        self.last_kappa = None

    def kappa(self, feat: np.ndarray) -> float:
        """κ̂ of one (2C, S) feature array (the net's forward, in numpy)."""
        x = (feat.T - self._mu) * self._inv_sd
        h = _silu(_silu(x @ self._w1 + self._b1) @ self._w2 + self._b2)
        pooled = np.concatenate([h.mean(axis=0), h.max(axis=0)])
        z = float(_silu(pooled @ self._wm + self._bm) @ self._wo + self._bo)
        return 1.0 + (z + math.log1p(math.exp(-z)) if z > 0 else math.log1p(math.exp(z)))

    def update(self, column: np.ndarray) -> float | None:
        feat = self.features.update(column)
        if self.features.elapsed_s < self.config.warmup_s:
            return None
        self.last_kappa = self.kappa(feat)
        return self.last_kappa * self.diameter_m

    def get_state(self) -> dict:
        return {"features": self.features.get_state(), "last_kappa": self.last_kappa}

    def set_state(self, state: dict) -> None:
        self.features.set_state(state["features"])
        self.last_kappa = state["last_kappa"]
