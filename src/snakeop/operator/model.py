"""The gait-adaptive neural operator G_θ (paper Eq. 2).

    u(s) = Q_θ[ σ( P_θ x(s) + ∫_0^1 K_θ(s, ξ) P_θ x(ξ) dξ ) ]

Data flow for a field window x of shape (B, C, S, T):

1. temporal encoder: per body point, a stack of dilated *causal* Conv1d over τ
   (shared over s) turns the C×T window into ``temporal_width`` features of the
   newest tick. Its receptive field never exceeds the window, so the output at the
   newest tick is the same whether the window is processed whole (`forward`) or one
   column at a time with carried state (`step`).
2. P: pointwise lifting (a linear map per s point) to ``width`` channels.
3. ``n_layers`` operator layers h ← σ(W h + K h): W a pointwise residual path, K the
   spectral integral kernel along s (`SpectralConv`).
4. Q: pointwise projection (linear, σ, linear) to three channels (or, with ``regimes``
   R > 1, R candidate fields and R regime logits, committed to one: `snakeop.operator.regimes`), smoothly bounded as
   ``bound · tanh(·)``: ΔA (rad), Δφ (rad), Δk (dimensionless impedance correction);
   a steering operator (``steer=True``) has a fourth, the curvature offset field b(s)
   (rad per joint) whose value at the head joint is the travelling offset b_0.
   Q starts with a zero hidden layer, so an untrained operator outputs exactly zero:
   the pure serpenoid.
5. optionally (``clearance_head=True``) a clearance head: the last operator layer's
   field h(s) is integrated over the body (its mean and its maximum over s), then a
   small MLP gives the clearance estimate κ̂ = 1 + softplus(z) > 1; Q reads κ̂ as one more
   input channel at every s (standardised, ``(κ̂ − KAPPA_CENTRE) / KAPPA_SCALE``, with
   the gradient stopped, so the head's weights learn from its own loss alone while the
   shared layers below it learn from both; `snakeop.operator.train.TrainConfig.clearance_weight`).
   The head is trained on free supervision (the scene's κ, on every window, labelled or
   not), so the correction head is handed the clearance it would otherwise have to infer
   from the imitation labels.

The spectral kernel is built for a non-periodic body: the field on s ∈ [0, 1] is
evenly extended to a period-2 signal (continuous at head and tail, so no Gibbs jump),
transformed, its lowest ``n_modes`` modes multiplied by complex weights, transformed
back and restricted to [0, 1]. All transforms are fixed real matrices (no torch.fft),
so the model exports to ONNX and runs as plain matrix products.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from snakeop.operator.fields import N_CHANNELS
from snakeop.operator.regimes import check_regimes, commit, split_regimes
from snakeop.core.bounds import CorrectionBounds, OutputScaling
from snakeop.core.config import known_kwargs
from snakeop.core.errors import check_int

__all__ = [
    "OUTPUT_CHANNELS",
    "STEER_CHANNEL",
    "output_channels",
    "OperatorConfig",
    "spectral_basis",
    "SpectralConv",
    "CausalTemporalEncoder",
    "GaitOperator",
    "activation",
    "dilations_for_window",
    "KAPPA_CENTRE",
    "KAPPA_SCALE",
]

#: Standardisation of the clearance estimate where the correction head reads it:
#: (κ̂ − KAPPA_CENTRE) / KAPPA_SCALE is about −1 at κ 1.0 and +1 at κ 1.8.
KAPPA_CENTRE = 1.4
KAPPA_SCALE = 0.4

OUTPUT_CHANNELS: tuple[str, ...] = ("delta_amplitude_rad", "delta_phase_rad", "delta_impedance")
#: The fourth output channel of a steering model (``steer=True``): the curvature offset field
#: b(s) (rad per joint); its value at joint 0 is the travelling head offset b_0.
STEER_CHANNEL = "head_offset_rad"


def output_channels(config) -> tuple[str, ...]:
    """The output channel names of a model config (`OperatorConfig` or `RecurrentConfig`)."""
    return OUTPUT_CHANNELS + ((STEER_CHANNEL,) if config.steers else ())


@dataclass(frozen=True)
class OperatorConfig(OutputScaling):
    """Architecture of `GaitOperator` (validated; unknown keys are errors in `from_dict`).

    Attributes:
        n_channels: input channels C (value + mask channels of the field).
        window: ticks T of the input window.
        n_s: body-grid points S the precomputed basis is built for (other S work too).
        width: operator width (24, 48 or 64 in the paper's study).
        n_modes: spectral modes kept (<= n_s − 1).
        n_layers: operator layers.
        temporal_width: features per body point from the temporal encoder.
        temporal_kernel: causal Conv1d kernel size.
        temporal_dilations: one dilation per temporal layer; the receptive field
            1 + (kernel − 1)·Σ dilations must not exceed ``window``.
        projection_width: hidden width of Q.
        activation: "silu" or "gelu" (tanh approximation), both smooth.
        max_delta_amplitude_rad: bound on ΔA (rad).
        max_delta_phase_rad: bound on Δφ (rad).
        max_delta_impedance: bound on Δk (dimensionless).
        steer: add the curvature-offset channel b(s) (a fourth output, `STEER_CHANNEL`).
        max_head_offset_rad: bound on b (rad per joint; used when ``steer``).
        regimes: candidate fields R; above 1, a regime head that commits to the candidate
            of the largest logit (`snakeop.operator.regimes`).
        clearance_head: add the clearance head (module docstring, step 5), whose estimate
            κ̂ the correction head Q reads.
        kappa_cap: the clearance head's training target is min(κ, kappa_cap) (> 1): beyond
            it the gait's body shape does not touch the walls, so κ is not observable.
    """

    n_channels: int = N_CHANNELS
    window: int = 20
    n_s: int = 32
    width: int = 48
    n_modes: int = 12
    n_layers: int = 3
    temporal_width: int = 16
    temporal_kernel: int = 3
    temporal_dilations: tuple[int, ...] = (1, 2, 4)
    projection_width: int = 32
    activation: str = "silu"
    # output scaling: defaults from the one bounds object (snakeop.core.bounds)
    max_delta_amplitude_rad: float = CorrectionBounds().amp_rad
    max_delta_phase_rad: float = CorrectionBounds().phase_rad
    max_delta_impedance: float = CorrectionBounds().impedance
    steer: bool = False
    max_head_offset_rad: float = CorrectionBounds().head_offset_rad
    regimes: int = 1
    clearance_head: bool = False
    kappa_cap: float = 1.8

    def __post_init__(self) -> None:
        check_regimes(self.regimes)
        if not isinstance(self.clearance_head, bool):
            raise ValueError(f"clearance_head={self.clearance_head!r} must be true or false")
        if self.clearance_head and self.regimes > 1:
            raise ValueError("clearance_head and regimes > 1 are not supported together")
        if (not isinstance(self.kappa_cap, (int, float)) or isinstance(self.kappa_cap, bool)
                or not math.isfinite(self.kappa_cap) or not 1.0 < self.kappa_cap <= 5.0):
            raise ValueError(f"kappa_cap={self.kappa_cap!r} must be a number in (1, 5]")
        check_int("n_channels", self.n_channels, 1, 1024)
        check_int("window", self.window, 1, 10_000)
        check_int("n_s", self.n_s, 4, 4096)
        check_int("width", self.width, 1, 1024)
        check_int("n_modes", self.n_modes, 1, self.n_s - 1)
        check_int("n_layers", self.n_layers, 0, 64)
        check_int("temporal_width", self.temporal_width, 1, 1024)
        check_int("temporal_kernel", self.temporal_kernel, 1, 64)
        check_int("projection_width", self.projection_width, 1, 1024)
        dil = tuple(self.temporal_dilations)
        if not dil:
            raise ValueError("temporal_dilations must hold at least one dilation")
        for d in dil:
            check_int("temporal_dilations[i]", d, 1, 1024)
        object.__setattr__(self, "temporal_dilations", dil)
        if self.receptive_field > self.window:
            raise ValueError(
                f"temporal receptive field {self.receptive_field} (1 + (temporal_kernel-1)*sum(temporal_dilations)) "
                f"exceeds window={self.window}"
            )
        if self.activation not in ("silu", "gelu"):
            raise ValueError(f"activation={self.activation!r} must be 'silu' or 'gelu'")
        if not isinstance(self.steer, bool):
            raise ValueError(f"steer={self.steer!r} must be true or false")
        for name in ("max_delta_amplitude_rad", "max_delta_phase_rad", "max_delta_impedance", "max_head_offset_rad"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not (0 < v <= 10) or not math.isfinite(v):
                raise ValueError(f"{name}={v!r} must be a number in (0, 10]")

    @property
    def receptive_field(self) -> int:
        """Ticks the temporal encoder's newest output depends on."""
        return 1 + (self.temporal_kernel - 1) * sum(self.temporal_dilations)


    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["temporal_dilations"] = list(self.temporal_dilations)
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "OperatorConfig":
        d = known_kwargs(cls, data)
        if "temporal_dilations" in d:
            d["temporal_dilations"] = tuple(d["temporal_dilations"])
        return cls(**d)


def dilations_for_window(window: int, kernel: int = 3) -> tuple[int, ...]:
    """Doubling dilations (1, 2, 4, ...) whose receptive field reaches as far into ``window``
    as they can; the last one is cut so that 1 + (kernel − 1)·Σ d <= window.

    ``dilations_for_window(96)`` is (1, 2, 4, 8, 16, 16): a 95-tick field, more than one
    gait cycle at 80 Hz (82 ticks at the tuned nominal's 0.97 Hz).
    """
    check_int("window", window, 1, 10_000)
    check_int("kernel", kernel, 2, 64)
    dil: list[int] = []
    reach = (window - 1) // (kernel - 1)  # Σ d may not exceed this
    d = 1
    while reach > 0:
        dil.append(min(d, reach))
        reach -= dil[-1]
        d *= 2
    return tuple(dil) or (1,)


def activation(name: str):
    """The smooth activation σ by name (torch callable)."""
    if name == "silu":
        return F.silu
    if name == "gelu":
        return lambda x: F.gelu(x, approximate="tanh")
    raise ValueError(f"activation={name!r} must be 'silu' or 'gelu'")


def spectral_basis(n_s: int, n_modes: int) -> tuple[np.ndarray, np.ndarray]:
    """Real matrices of the even-extension transform pair on the grid s_j = j/(n_s − 1).

    The grid values v_0..v_{S−1} are extended evenly to N = 2(S − 1) samples
    (v_0..v_{S−1}, v_{S−2}..v_1). For an even real sequence the DFT is real, so

        C_k = Σ_n v_ext[n] cos(2π k n / N) = (F v)_k,        k < n_modes,

    and numpy's ``irfft(Y, N)[:S]`` of a spectrum Y truncated to n_modes modes is

        y = G [Re Y; Im Y],   G[n, k] = a_k cos(2πkn/N)/N,  G[n, M+k] = −a_k sin(2πkn/N)/N,

    with a_0 = 1, a_k = 2 (the imaginary part of the k = 0 term is discarded, as irfft
    does). C_k/N approximates ∫_0^1 v(s) cos(πks) ds, so the operator is independent of
    the grid resolution up to quadrature error.

    Returns:
        F (n_modes, n_s) and G (n_s, 2 n_modes), float64.
    """
    if n_modes > n_s - 1:
        raise ValueError(f"n_modes={n_modes} must be <= n_s - 1 = {n_s - 1}")
    big_n = 2 * (n_s - 1)
    k = np.arange(n_modes)[:, None]
    j = np.arange(n_s)[None, :]
    ang = 2.0 * np.pi * k * j / big_n
    mult = np.full(n_s, 2.0)
    mult[0] = 1.0
    mult[-1] = 1.0
    f = np.cos(ang) * mult[None, :]
    a = np.full(n_modes, 2.0)
    a[0] = 1.0
    g = np.concatenate([(a[:, None] * np.cos(ang)).T, (-a[:, None] * np.sin(ang)).T], axis=1) / big_n
    return f, g


class SpectralConv(nn.Module):
    """Spectral integral kernel K along s: h (B, S, W) → (B, S, W).

    Per mode k the complex weight R_k = weight_re[k] + i weight_im[k] (W_in × W_out)
    acts on the (real) even-extension coefficient C_k; as a real block that is
    C_k @ [weight_re[k] | weight_im[k]], giving [Re Y_k | Im Y_k].
    """

    def __init__(self, width: int, n_modes: int, n_s: int) -> None:
        super().__init__()
        self.width = width
        self.n_modes = n_modes
        scale = 1.0 / math.sqrt(width * n_modes)
        self.weight_re = nn.Parameter(scale * torch.randn(n_modes, width, width))
        self.weight_im = nn.Parameter(scale * torch.randn(n_modes, width, width))
        f, g = spectral_basis(n_s, n_modes)
        self.register_buffer("basis_fwd", torch.tensor(f, dtype=torch.float32), persistent=False)
        self.register_buffer("basis_inv", torch.tensor(g, dtype=torch.float32), persistent=False)
        self._cache: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}

    def bases(self, n_s: int, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(F, G) for a grid of n_s points (the built-in one or a cached one)."""
        if n_s == self.basis_fwd.shape[1]:
            return self.basis_fwd, self.basis_inv
        key = n_s
        if key not in self._cache or self._cache[key][0].device != like.device:
            f, g = spectral_basis(n_s, self.n_modes)
            self._cache[key] = (torch.tensor(f, dtype=like.dtype, device=like.device),
                                torch.tensor(g, dtype=like.dtype, device=like.device))
        return self._cache[key]

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        n_s = int(h.shape[1])  # static under ONNX tracing: the basis becomes a constant
        f, g = self.bases(n_s, h)
        c = torch.matmul(f, h)                                   # (B, M, W)
        wcat = torch.cat([self.weight_re, self.weight_im], dim=2)  # (M, W, 2W)
        y = torch.matmul(c.transpose(0, 1), wcat)                # (M, B, 2W)
        w = self.width
        y = torch.cat([y[:, :, :w], y[:, :, w:]], dim=0)         # (2M, B, W): [Re; Im]
        return torch.matmul(g, y.transpose(0, 1))                # (B, S, W)


class CausalTemporalEncoder(nn.Module):
    """Dilated causal Conv1d stack over τ: (N, C, T) → features of the newest tick (N, F)."""

    def __init__(self, c_in: int, width: int, kernel: int, dilations: tuple[int, ...], act: str) -> None:
        super().__init__()
        self.kernel = kernel
        self.dilations = tuple(dilations)
        self.act = activation(act)
        chans = [c_in] + [width] * len(dilations)
        self.convs = nn.ModuleList(
            nn.Conv1d(chans[i], chans[i + 1], kernel, dilation=d) for i, d in enumerate(dilations)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x
        for conv, d in zip(self.convs, self.dilations):
            h = self.act(conv(F.pad(h, ((self.kernel - 1) * d, 0))))
        return h[:, :, -1]

    def init_state(self, n: int, *, dtype=torch.float32, device=None) -> list[torch.Tensor]:
        """State after an infinitely long all-zero input history, for n sequences.

        Zero input columns are what a reset `FieldBuilder` holds (values and masks 0,
        i.e. all samples missing), so streaming from this state reproduces `forward`
        on a freshly reset window exactly, from the first tick on.
        """
        states = []
        h = torch.zeros(n, self.convs[0].in_channels, dtype=dtype, device=device)
        with torch.no_grad():
            for conv, d in zip(self.convs, self.dilations):
                states.append(h[:, :, None].expand(-1, -1, (self.kernel - 1) * d).clone())
                h = self.act(h @ conv.weight.sum(dim=2).T.to(dtype) + conv.bias.to(dtype))
        return states

    def step(self, x_t: torch.Tensor, state: list[torch.Tensor]) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """One tick: x_t (N, C) → features (N, F), new state (one conv evaluation per layer)."""
        h = x_t[:, :, None]
        new_state = []
        for conv, d, st in zip(self.convs, self.dilations, state):
            full = torch.cat([st, h], dim=2)           # (N, C_l, (k-1)d + 1)
            new_state.append(full[:, :, 1:])
            h = self.act(F.conv1d(full[:, :, ::d], conv.weight, conv.bias))
        return h[:, :, 0], new_state


class GaitOperator(nn.Module):
    """The operator G_θ: field window (B, C, S, T) → bounded correction field (B, K, S), K = 3 or 4 (steering)."""

    def __init__(self, config: OperatorConfig) -> None:
        super().__init__()
        if not isinstance(config, OperatorConfig):
            raise ValueError("config must be an OperatorConfig")
        self.config = config
        c = config
        self.act = activation(c.activation)
        self.temporal = CausalTemporalEncoder(c.n_channels, c.temporal_width, c.temporal_kernel,
                                              c.temporal_dilations, c.activation)
        self.lift = nn.Linear(c.temporal_width, c.width)
        self.spectral = nn.ModuleList(SpectralConv(c.width, c.n_modes, c.n_s) for _ in range(c.n_layers))
        self.pointwise = nn.ModuleList(nn.Linear(c.width, c.width) for _ in range(c.n_layers))
        # with the clearance head, Q reads one more channel: the standardised estimate κ̂
        self.proj1 = nn.Linear(c.width + (1 if c.clearance_head else 0), c.projection_width)
        if c.clearance_head:
            self.kappa1 = nn.Linear(2 * c.width, c.projection_width)
            self.kappa2 = nn.Linear(c.projection_width, 1)
        R = c.regimes
        self.proj2 = nn.Linear(c.projection_width, c.n_outputs * R + (R if R > 1 else 0))
        # Exact zero output at initialisation (pure serpenoid): Q's hidden layer starts at
        # zero, σ(0) = 0 for SiLU and GELU, and the last bias is zero. The last weight
        # stays random, so each output channel receives its own gradient from the first
        # step (a zero last weight instead lets one channel capture the shared features
        # first and stalls the others on a plateau).
        nn.init.zeros_(self.proj1.weight)
        nn.init.zeros_(self.proj1.bias)
        nn.init.zeros_(self.proj2.bias)
        self.register_buffer("bounds", torch.tensor(c.bounds, dtype=torch.float32), persistent=False)

    def _features(self, x: torch.Tensor) -> torch.Tensor:
        b, c, s, t = x.shape
        return self.temporal(x.permute(0, 2, 1, 3).reshape(b * s, c, t)).reshape(b, s, -1)

    def _trunk(self, feat: torch.Tensor) -> torch.Tensor:
        """P and the operator layers: per-point features (B, S, F) → h (B, S, W)."""
        h = self.lift(feat)
        for k, w in zip(self.spectral, self.pointwise):
            h = self.act(w(h) + k(h))
        return h

    def _kappa(self, h: torch.Tensor) -> torch.Tensor:
        """The clearance head: h (B, S, W) → κ̂ (B,) > 1 (body mean and maximum, then the MLP)."""
        pooled = torch.cat([h.mean(dim=1), h.amax(dim=1)], dim=1)
        return 1.0 + F.softplus(self.kappa2(self.act(self.kappa1(pooled))))[:, 0]

    def _project(self, h: torch.Tensor, kappa: torch.Tensor | None) -> torch.Tensor:
        """Q's pre-bound output (B, S, ·); with the clearance head it also reads κ̂ (gradient stopped)."""
        if kappa is not None:
            k = ((kappa.detach() - KAPPA_CENTRE) / KAPPA_SCALE)[:, None, None].expand(-1, h.shape[1], 1)
            h = torch.cat([h, k.to(h.dtype)], dim=2)
        return self.proj2(self.act(self.proj1(h)))

    def _pre_bound_and_kappa(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        h = self._trunk(feat)
        kappa = self._kappa(h) if self.config.clearance_head else None
        return self._project(h, kappa), kappa

    def _pre_bound(self, feat: torch.Tensor) -> torch.Tensor:
        return self._pre_bound_and_kappa(feat)[0]

    def _committed(self, z: torch.Tensor) -> torch.Tensor:
        """Pre-bound outputs (B, S, ·) → the committed raw field (B, K, S)."""
        if self.config.regimes == 1:
            return z.transpose(1, 2)
        return commit(*split_regimes(z, self.config.n_outputs, self.config.regimes))

    def head(self, feat: torch.Tensor) -> torch.Tensor:
        """Spatial part: per-point temporal features (B, S, F) → corrections (B, K, S)."""
        return torch.tanh(self._committed(self._pre_bound(feat))) * self.bounds[None, :, None]

    def raw(self, x: torch.Tensor) -> torch.Tensor:
        """Pre-saturation outputs (B, K, S): u = bounds · tanh(raw), for saturation diagnostics."""
        return self._committed(self._pre_bound(self._features(x)))

    def regime_outputs(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Every candidate, bounded, and the regime logits: x (B, C, S, T) → ((B, R, K, S), (B, R))
        (a one-regime model: its field as the one candidate, and zero logits)."""
        z = self._pre_bound(self._features(x))
        if self.config.regimes == 1:
            u = torch.tanh(z.transpose(1, 2)) * self.bounds[None, :, None]
            return u[:, None], torch.zeros(u.shape[0], 1, dtype=u.dtype, device=u.device)
        fields, logits = split_regimes(z, self.config.n_outputs, self.config.regimes)
        return torch.tanh(fields) * self.bounds[None, None, :, None], logits

    def _check_input(self, x: torch.Tensor) -> None:
        if x.dim() != 4 or x.shape[1] != self.config.n_channels:
            raise ValueError(f"x must be (B, {self.config.n_channels}, S, T), got {tuple(x.shape)}")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Args: x (B, C, S, T) field window, newest tick last. Returns (B, K, S)."""
        self._check_input(x)
        return self.head(self._features(x))

    def outputs(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Corrections (B, K, S) and the clearance estimate κ̂ (B,) of a model with the clearance head."""
        if not self.config.clearance_head:
            raise ValueError("this operator has no clearance head (OperatorConfig.clearance_head)")
        self._check_input(x)
        z, kappa = self._pre_bound_and_kappa(self._features(x))
        return torch.tanh(self._committed(z)) * self.bounds[None, :, None], kappa

    def clearance(self, x: torch.Tensor) -> torch.Tensor:
        """The clearance estimate κ̂ (B,) of a model with the clearance head."""
        return self.outputs(x)[1]

    def init_state(self, batch: int = 1, n_s: int | None = None) -> list[torch.Tensor]:
        """Streaming state (zero history) for `step`."""
        n_s = self.config.n_s if n_s is None else n_s
        p = next(self.parameters())
        return self.temporal.init_state(batch * n_s, dtype=p.dtype, device=p.device)

    def step(self, x_t: torch.Tensor, state: list[torch.Tensor]) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """Streaming tick: newest column x_t (B, C, S) → (u (B, K, S), new state).

        After ``window`` or more ticks from `init_state`, u equals `forward` of the
        last ``window`` columns exactly (the receptive field fits in the window).
        """
        b, c, s = x_t.shape
        feat, state = self.temporal.step(x_t.transpose(1, 2).reshape(b * s, c), state)
        return self.head(feat.reshape(b, s, -1)), state
