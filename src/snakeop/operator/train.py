"""Supervised training of the operator on teacher fields (paper Eq. 4).

    L = λ_fit ‖u − u*‖² + λ_r ‖∂_s u‖² + λ_p L_prog + λ_s L_slip + λ_e L_energy

- ``λ_fit ‖u − u*‖²``: the supervised term against the teacher's target field u*;
- ``λ_r ‖∂_s u‖²``: spatial roughness, ∫_0^1 (∂_s u)² ds by finite differences;
- progress / slip / energy: pluggable per-sample differentiable proxies
  (`Surrogate`). The built-in ones are first-order: if the dataset's ``aux`` holds the
  teacher's sensitivity g = ∂J/∂u (N, 3, S) of a criterion J at its field u*, the
  proxy is the linearised change of J, mean_s g·(u − u*), with the sign that makes
  lower better (−1 for progress, +1 for slip and energy). A term whose sensitivity
  is not supplied is off; by default only the progress term has a nonzero weight.

All terms are computed on u ÷ bounds (each channel in [−1, 1]) so that amplitude,
phase and impedance corrections weigh alike. Training applies random whole-channel
dropout of the pressure and inertial channels (values and masks set to "missing"),
holds out a validation split by fixture parameters (whole scenes / clearance levels,
never random samples), is seeded (torch + numpy), uses Adam with a cosine learning
rate, stops early on the validation objective, logs one CSV row per epoch and shows a
tqdm bar only when asked. DAgger is driven from outside with `merge_training_sets`;
`training_set_from_arrays` turns the raw windows of a target-field dataset
(`snakeop.operator.dataset`) into field windows with a `FieldBuilder`.
"""

from __future__ import annotations

import copy
import csv
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch
from torch import nn

from snakeop.core.config import known_kwargs
from snakeop.core.contract import Observation
from snakeop.core.errors import check_int, check_range
from snakeop.core.spec import SnakeSpec
from snakeop.operator.checkpoint import load_checkpoint, save_checkpoint
from snakeop.operator.clearance import pinball_loss, pinball_np
from snakeop.operator.fields import (
    INERTIAL_CHANNELS, PRESSURE_CHANNELS, Calibration, FieldBuilder, body_grid, interpolation_matrix,
)
from snakeop.operator.model import GaitOperator, OperatorConfig
from snakeop.operator.recurrent import RecurrentConfig, RecurrentPolicy, grid_to_joints
from snakeop.operator.regimes import commit, cross_entropy, fit_errors, winners

__all__ = [
    "CONTEXT_KEYS",
    "OperatorDataset",
    "merge_training_sets",
    "training_set_from_arrays",
    "TrainConfig",
    "TrainResult",
    "Surrogate",
    "linear_sensitivity",
    "default_surrogates",
    "split_by_fixture",
    "per_sample_fit",
    "reference_predictions",
    "reference_predictors",
    "apply_sensor_dropout",
    "roughness",
    "composite_loss",
    "regime_loss",
    "train_operator",
    "train_recurrent",
]

#: The per-sample context a dataset is expected to carry (only ``split_by`` keys are required).
CONTEXT_KEYS = ("fixture_id", "clearance", "friction", "bend_radius_m", "payload_offset_m", "scene_id")


# ---------------------------------------------------------------------------------
# Dataset
# ---------------------------------------------------------------------------------
@dataclass
class OperatorDataset:
    """Training samples.

    Attributes:
        X: (N, C, S, T) float32 field windows (newest tick last).
        U: (N, K, S) float32 teacher target fields (ΔA rad, Δφ rad, Δk and, K = 4, the
            curvature offset b rad of a steering model).
        context: per-sample arrays (N,), e.g. `CONTEXT_KEYS` (fixture id, clearance,
            friction, bend radius, payload offset, scene id).
        weights: optional (N,) non-negative sample weights.
        aux: optional per-sample arrays for surrogates, e.g. ``progress_sensitivity``
            (N, 3, S) = ∂progress/∂u at u*.
        channel_mask: optional (N, K) 0/1: which channels of each sample carry a label
            (a steering label without ΔA/Δφ/Δk, or a correction label without b); the
            loss and the validation metrics skip the unlabelled ones. None: all labelled.
    """

    X: np.ndarray
    U: np.ndarray
    context: dict[str, np.ndarray] = field(default_factory=dict)
    weights: np.ndarray | None = None
    aux: dict[str, np.ndarray] = field(default_factory=dict)
    channel_mask: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.X = np.ascontiguousarray(self.X, dtype=np.float32)
        self.U = np.ascontiguousarray(self.U, dtype=np.float32)
        if self.X.ndim != 4:
            raise ValueError(f"X must be (N, C, S, T), got shape {self.X.shape}")
        n, _, s, _ = self.X.shape
        if self.U.ndim != 3 or self.U.shape[0] != n or self.U.shape[1] not in (3, 4) or self.U.shape[2] != s:
            raise ValueError(f"U must be (N, K, S) with K 3 or 4, N = {n}, S = {s}, got {self.U.shape}")
        if not np.all(np.isfinite(self.X)) or not np.all(np.isfinite(self.U)):
            raise ValueError("X and U must be finite (fields mark missing samples by masks, not NaN)")
        ctx = {}
        for k, v in self.context.items():
            v = np.asarray(v)
            if v.shape != (n,):
                raise ValueError(f"context[{k!r}] must have shape ({n},), got {v.shape}")
            ctx[k] = v
        self.context = ctx
        if self.weights is not None:
            w = np.asarray(self.weights, dtype=np.float32)
            if w.shape != (n,) or not np.all(np.isfinite(w)) or np.any(w < 0):
                raise ValueError(f"weights must be finite, >= 0, shape ({n},)")
            self.weights = w
        aux = {}
        for k, v in self.aux.items():
            v = np.asarray(v, dtype=np.float32)
            if v.shape[:1] != (n,) or not np.all(np.isfinite(v)):
                raise ValueError(f"aux[{k!r}] must be finite with leading dimension {n}")
            aux[k] = v
        self.aux = aux
        if self.channel_mask is not None:
            m = np.asarray(self.channel_mask, dtype=np.float32)
            if m.shape != self.U.shape[:2] or not np.all((m == 0) | (m == 1)):
                raise ValueError(f"channel_mask must be 0/1 of shape {self.U.shape[:2]}, got {m.shape}")
            self.channel_mask = m

    @property
    def n_outputs(self) -> int:
        """Target channels K (3, or 4 with the curvature offset)."""
        return int(self.U.shape[1])

    def mask(self) -> np.ndarray:
        """The (N, K) channel mask (ones where none was given)."""
        return np.ones(self.U.shape[:2], np.float32) if self.channel_mask is None else self.channel_mask

    def with_outputs(self, k: int) -> "OperatorDataset":
        """The same samples with K = ``k`` target channels: a missing curvature channel is
        added unlabelled (mask 0), an extra one dropped."""
        if k == self.n_outputs:
            return self
        if k not in (3, 4):
            raise ValueError(f"k={k!r} must be 3 or 4")
        if k == 3:
            return OperatorDataset(self.X, self.U[:, :3], self.context, self.weights, self.aux, self.mask()[:, :3])
        u = np.concatenate([self.U, np.zeros_like(self.U[:, :1])], axis=1)
        m = np.concatenate([self.mask(), np.zeros((len(self), 1), np.float32)], axis=1)
        return OperatorDataset(self.X, u, self.context, self.weights, self.aux, m)

    def __len__(self) -> int:
        return self.X.shape[0]

    def subset(self, idx: np.ndarray) -> "OperatorDataset":
        """The samples ``idx`` (a new dataset)."""
        return OperatorDataset(self.X[idx], self.U[idx], {k: v[idx] for k, v in self.context.items()},
                               None if self.weights is None else self.weights[idx],
                               {k: v[idx] for k, v in self.aux.items()},
                               None if self.channel_mask is None else self.channel_mask[idx])

    def save(self, path: str | Path) -> Path:
        """Write as a compressed .npz (no pickled objects)."""
        arrays = {"X": self.X, "U": self.U}
        if self.weights is not None:
            arrays["weights"] = self.weights
        if self.channel_mask is not None:
            arrays["channel_mask"] = self.channel_mask
        for k, v in self.context.items():
            if v.dtype == object:
                raise ValueError(f"context[{k!r}] has dtype object: use numbers or fixed-width strings")
            arrays[f"context__{k}"] = v
        arrays.update({f"aux__{k}": v for k, v in self.aux.items()})
        path = Path(path)
        np.savez_compressed(path, **arrays)
        return path if path.suffix == ".npz" else path.with_suffix(path.suffix + ".npz")

    @classmethod
    def load(cls, path: str | Path) -> "OperatorDataset":
        """Read a dataset written by `save`."""
        try:
            with np.load(path, allow_pickle=False) as z:
                d = {k: z[k] for k in z.files}
        except (OSError, ValueError) as exc:
            raise ValueError(f"cannot read dataset {path}: {exc}") from exc
        if "X" not in d or "U" not in d:
            raise ValueError(f"dataset {path} lacks X or U")
        return cls(d["X"], d["U"], {k[9:]: v for k, v in d.items() if k.startswith("context__")},
                   d.get("weights"), {k[5:]: v for k, v in d.items() if k.startswith("aux__")},
                   d.get("channel_mask"))


def merge_training_sets(*datasets: OperatorDataset) -> OperatorDataset:
    """Concatenate in-memory training sets (e.g. DAgger rounds); context and aux keys must agree.

    Missing weights count as 1. Sets with and without the curvature channel merge to K = 4,
    the channel unlabelled (mask 0) where a set has none.
    """
    if not datasets:
        raise ValueError("merge_training_sets needs at least one dataset")
    first = datasets[0]
    for i, d in enumerate(datasets[1:], 1):
        if d.X.shape[1:] != first.X.shape[1:]:
            raise ValueError(f"dataset {i} has field shape {d.X.shape[1:]}, dataset 0 has {first.X.shape[1:]}")
        if set(d.context) != set(first.context):
            raise ValueError(f"dataset {i} context keys {sorted(d.context)} differ from {sorted(first.context)}")
        if set(d.aux) != set(first.aux):
            raise ValueError(f"dataset {i} aux keys {sorted(d.aux)} differ from {sorted(first.aux)}")
    any_w = any(d.weights is not None for d in datasets)
    k = max(d.n_outputs for d in datasets)
    any_m = (k == 4 and any(d.n_outputs == 3 for d in datasets)) or any(d.channel_mask is not None for d in datasets)
    datasets = tuple(d.with_outputs(k) for d in datasets)
    return OperatorDataset(
        np.concatenate([d.X for d in datasets]),
        np.concatenate([d.U for d in datasets]),
        {k: np.concatenate([d.context[k] for d in datasets]) for k in first.context},
        np.concatenate([d.weights if d.weights is not None else np.ones(len(d), np.float32) for d in datasets])
        if any_w else None,
        {k: np.concatenate([d.aux[k] for d in datasets]) for k in first.aux},
        np.concatenate([d.mask() for d in datasets]) if any_m else None,
    )


#: Context keys of `training_set_from_arrays`: dataset field → training-set context key.
_CTX_FROM_ARRAYS = {
    "ctx_fixture": "fixture_id",
    "ctx_clearance": "clearance",
    "ctx_friction": "friction",
    "ctx_bend_radius_m": "bend_radius_m",
    "ctx_payload_offset_m": "payload_offset_m",
    "ctx_payload_kg": "payload_kg",
    "ctx_scene_hash": "scene_id",
    "dagger_round": "dagger_round",
}


def training_set_from_arrays(
    arrays: Mapping[str, np.ndarray],
    spec: SnakeSpec,
    *,
    s_grid: np.ndarray,
    calibration: Calibration | None = None,
    n_s: int = 32,
    window: int = 20,
    accel_cutoff_hz: float = 15.0,
) -> OperatorDataset:
    """Field windows and targets from raw sample arrays (the target-field dataset schema).

    Each sample's raw window (``obs_q`` (N, W, n_joints), ``obs_qd``, ``obs_current``,
    ``obs_accel`` (N, W, n_links, 3), ``obs_pressure`` (N, W, n_strips),
    ``obs_module_ok`` (N, W, n_links), oldest first) is streamed through a fresh
    `FieldBuilder`, exactly as in deployment, and its last ``window`` columns kept
    (W < window leaves the older columns missing). ``target_u`` (N, 3, S_t) on
    ``s_grid`` is interpolated linearly to the builder's grid. Context: the
    `_CTX_FROM_ARRAYS` fields present (bytes decoded to str); ``scene_id`` is the scene hash.

    Returns:
        An `OperatorDataset` (X (N, C, n_s, window), U (N, 3, n_s), context).
    """
    need = ("obs_q", "obs_qd", "obs_current", "obs_accel", "obs_pressure", "obs_module_ok", "target_u")
    missing = [k for k in need if k not in arrays]
    if missing:
        raise ValueError(f"arrays lack {', '.join(missing)}")
    q = np.asarray(arrays["obs_q"])
    n, w = q.shape[:2]
    fb = FieldBuilder(spec, calibration, n_s=n_s, window=window, accel_cutoff_hz=accel_cutoff_hz)
    x = np.zeros((n, *fb.shape), np.float32)
    qd, cur, acc = arrays["obs_qd"], arrays["obs_current"], arrays["obs_accel"]
    prs, ok = arrays["obs_pressure"], arrays["obs_module_ok"]
    t = arrays.get("obs_t", np.zeros((n, w)))
    for i in range(n):
        fb.reset()
        for k in range(w):
            fb.update(Observation(float(t[i, k]), q[i, k], qd[i, k], cur[i, k], acc[i, k], prs[i, k], ok[i, k]))
        x[i] = fb.window_view()
    u = np.asarray(arrays["target_u"], np.float64)
    grid = body_grid(n_s)
    src = np.asarray(s_grid, float)
    if u.shape[1:] != (3, src.size):
        raise ValueError(f"target_u has shape {u.shape[1:]}, expected (3, {src.size}) for s_grid")
    u_grid = u if (src.size == n_s and np.allclose(src, grid)) else u @ interpolation_matrix(src, grid).T
    ctx = {}
    for key, name in _CTX_FROM_ARRAYS.items():
        if key in arrays:
            v = np.asarray(arrays[key])
            ctx[name] = v.astype(str) if v.dtype.kind == "S" else v
    return OperatorDataset(x, u_grid.astype(np.float32), ctx)


# ---------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------
#: The imitation term's penalties (`TrainConfig.fit_loss`).
FIT_LOSSES = ("mse", "l1")


@dataclass(frozen=True)
class TrainConfig:
    """Training hyper-parameters (shared by the operator and the recurrent baseline).

    Attributes:
        epochs: maximum epochs. batch_size: samples per step.
        lr: Adam learning rate; cosine-annealed to ``lr * lr_min_ratio`` over ``epochs``.
        weight_decay: Adam L2 weight decay.
        lambda_fit, lambda_r, lambda_p, lambda_s, lambda_e: Eq. 4 weights (fit,
            roughness, progress, slip, energy); surrogate terms need their aux data.
        dropout_pressure_p, dropout_inertial_p: per-sample probability of dropping the
            pressure / inertial channels (values and masks) in a training batch.
        fit_loss: the imitation term's per-value penalty on the normalised error:
            "mse" (squares: the student learns the conditional mean of the labels) or
            "l1" (absolute values: the conditional median, which does not blend two
            label regimes into a correction neither of them asked for). The validation
            log reports the squared error ("mse") whichever is trained.
        split_by: context key(s) whose value combination defines a fixture group.
        val_groups: held-out group values (scalars for one key, tuples for several);
            empty: ``val_fraction`` of the groups, drawn with the seed.
        min_scenes_per_group: a held-out group must hold at least this many distinct
            ``scene_id`` values (1: no check): a validation group of one scene measures
            that scene, not the geometry. Explicit ``val_groups`` below it are refused;
            drawn groups are drawn among the eligible ones only.
        lambda_regime: a regime head's (``regimes`` > 1) cross-entropy weight, towards the
            candidate that fits each label best (`snakeop.operator.regimes`).
        regime_eps: the share of its own fit every candidate is trained on beside the winner's.
        patience: epochs without a validation improvement > ``min_delta`` before stopping.
        grad_clip: gradient-norm clip (0 = off). num_threads: torch CPU threads.
        clearance_weight: weight of an operator's clearance-head term (``clearance_head``):
            the pinball loss of κ̂ against min(κ, ``kappa_cap``) of the window's scene,
            averaged over every window of the batch, labelled or not (sample weights and
            channel masks weigh the imitation terms only).
        clearance_quantile: τ of that pinball loss (0.5: the median, what the correction
            head is best served by; the standalone width estimator's low quantile is a bound).
    """

    epochs: int = 60
    batch_size: int = 64
    lr: float = 2e-3
    lr_min_ratio: float = 0.05
    weight_decay: float = 0.0
    lambda_fit: float = 1.0
    lambda_r: float = 1e-3
    lambda_p: float = 0.1
    lambda_s: float = 0.0
    lambda_e: float = 0.0
    fit_loss: str = "mse"
    dropout_pressure_p: float = 0.15
    dropout_inertial_p: float = 0.15
    split_by: tuple[str, ...] = ("scene_id",)
    val_groups: tuple = ()
    val_fraction: float = 0.2
    min_scenes_per_group: int = 1
    lambda_regime: float = 0.01
    regime_eps: float = 0.05
    patience: int = 10
    min_delta: float = 0.0
    grad_clip: float = 1.0
    num_threads: int = 1
    clearance_weight: float = 1.0
    clearance_quantile: float = 0.5

    def __post_init__(self) -> None:
        for name, lo, hi in (("epochs", 1, 100_000), ("batch_size", 1, 1 << 20), ("patience", 1, 100_000),
                             ("num_threads", 1, 1024), ("min_scenes_per_group", 1, 1 << 20)):
            check_int(name, getattr(self, name), lo, hi)
        check_range("lr", self.lr, 0.0, 10.0)
        check_range("lr_min_ratio", self.lr_min_ratio, 0.0, 1.0)
        check_range("weight_decay", self.weight_decay, 0.0, 10.0)
        for name in ("lambda_fit", "lambda_r", "lambda_p", "lambda_s", "lambda_e", "lambda_regime"):
            check_range(name, getattr(self, name), 0.0, 1e6)
        check_range("regime_eps", self.regime_eps, 0.0, 1.0)
        if self.fit_loss not in FIT_LOSSES:
            raise ValueError(f"fit_loss must be one of {FIT_LOSSES}, got {self.fit_loss!r}")
        check_range("dropout_pressure_p", self.dropout_pressure_p, 0.0, 1.0)
        check_range("dropout_inertial_p", self.dropout_inertial_p, 0.0, 1.0)
        check_range("val_fraction", self.val_fraction, 0.0, 1.0, lo_open=True)
        check_range("min_delta", self.min_delta, 0.0, 1e6)
        check_range("grad_clip", self.grad_clip, 0.0, 1e6)
        check_range("clearance_weight", self.clearance_weight, 0.0, 1e6)
        check_range("clearance_quantile", self.clearance_quantile, 0.0, 1.0, lo_open=True, hi_open=True)
        sb = (self.split_by,) if isinstance(self.split_by, str) else tuple(self.split_by)
        if not sb or not all(isinstance(k, str) for k in sb):
            raise ValueError(f"split_by={self.split_by!r} must be a context key or a tuple of keys")
        object.__setattr__(self, "split_by", sb)
        object.__setattr__(self, "val_groups", tuple(self.val_groups))

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["split_by"] = list(self.split_by)
        d["val_groups"] = [list(g) if isinstance(g, tuple) else g for g in self.val_groups]
        return _jsonable(d)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "TrainConfig":
        d = known_kwargs(cls, data)
        if "val_groups" in d:
            d["val_groups"] = tuple(tuple(g) if isinstance(g, list) else g for g in d["val_groups"])
        return cls(**d)


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


# ---------------------------------------------------------------------------------
# Loss
# ---------------------------------------------------------------------------------
#: A surrogate maps (u (B, 3, S') physical units, u* (B, 3, S'), aux batch) to a per-sample loss (B,).
Surrogate = Callable[[torch.Tensor, torch.Tensor, Mapping[str, torch.Tensor]], torch.Tensor]


def linear_sensitivity(key: str, sign: float) -> Surrogate:
    """First-order proxy sign · mean_s ⟨g, u − u*⟩ with g = aux[key] (B, 3, S')."""

    def term(u: torch.Tensor, target: torch.Tensor, aux: Mapping[str, torch.Tensor]) -> torch.Tensor:
        g = aux[key]
        k = g.shape[1]  # the sensitivities cover (ΔA, Δφ, Δk): a curvature channel is not in them
        return sign * (g * (u[:, :k] - target[:, :k])).mean(dim=(1, 2))

    term.aux_key = key  # type: ignore[attr-defined]
    return term


def default_surrogates(tc: TrainConfig) -> dict[str, tuple[float, Surrogate]]:
    """The built-in Eq. 4 proxies: progress (maximised), slip and energy (minimised)."""
    return {
        "progress": (tc.lambda_p, linear_sensitivity("progress_sensitivity", -1.0)),
        "slip": (tc.lambda_s, linear_sensitivity("slip_sensitivity", +1.0)),
        "energy": (tc.lambda_e, linear_sensitivity("energy_sensitivity", +1.0)),
    }


def roughness(u_n: torch.Tensor, ds: float) -> torch.Tensor:
    """Per-sample ∫ (∂_s u)² ds averaged over channels: u_n (B, K, S') on spacing ds → (B,)."""
    d = u_n[:, :, 1:] - u_n[:, :, :-1]
    return (d * d).sum(dim=2).mean(dim=1) / ds


def composite_loss(
    u: torch.Tensor,
    target: torch.Tensor,
    bounds: torch.Tensor,
    *,
    ds: float,
    tc: TrainConfig,
    aux: Mapping[str, torch.Tensor] | None = None,
    weights: torch.Tensor | None = None,
    surrogates: Mapping[str, tuple[float, Surrogate]] | None = None,
    mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The Eq. 4 objective for one batch.

    Args:
        u, target: (B, K, S') prediction and teacher field, physical units.
        bounds: (K,) output bounds (the terms use u / bounds).
        ds: body-coordinate spacing of the S' points.
        tc: the loss weights.
        aux: per-sample surrogate inputs; a surrogate whose ``aux_key`` is absent is off.
        weights: (B,) sample weights.
        surrogates: name → (λ, term); `default_surrogates(tc)` if None.
        mask: (B, K) 0/1 labelled channels; the fit terms average over the labelled
            channels of each sample (a sample with none contributes 0). None: all.

    Returns:
        (scalar loss, {term: batch value}).
    """
    aux = aux or {}
    b = bounds[None, :, None]
    un, tn = u / b, target / b
    err = un - tn
    sq = fit_errors(u[:, None], target, bounds, mask)[:, 0]  # one candidate: the field itself
    if tc.fit_loss == "mse":
        fit = sq
    elif mask is None:
        fit = err.abs().mean(dim=(1, 2))
    else:
        n_lab = (mask.sum(dim=1) * err.shape[2]).clamp_min(1.0)
        fit = (err.abs() * mask[:, :, None]).sum(dim=(1, 2)) / n_lab
    per = {"fit": fit, "mse": sq, "rough": roughness(un, ds)}
    total = tc.lambda_fit * per["fit"] + tc.lambda_r * per["rough"]
    for name, (lam, fn) in (default_surrogates(tc) if surrogates is None else surrogates).items():
        key = getattr(fn, "aux_key", None)
        if lam == 0 or (key is not None and key not in aux):
            continue
        per[name] = fn(u, target, aux)
        total = total + lam * per[name]
    if weights is None:
        wsum = float(u.shape[0])
        red = lambda v: v.sum() / wsum
    else:
        wsum = weights.sum().clamp_min(1e-12)
        red = lambda v: (v * weights).sum() / wsum
    loss = red(total)
    return loss, {k: float(red(v).detach()) for k, v in per.items()} | {"loss": float(loss.detach())}


def regime_loss(u_all: torch.Tensor, logits: torch.Tensor, target: torch.Tensor, bounds: torch.Tensor, *,
                tc: TrainConfig, weights: torch.Tensor | None = None, mask: torch.Tensor | None = None,
                **kw: Any) -> tuple[torch.Tensor, dict[str, float]]:
    """The objective of a model with a regime head (`snakeop.operator.regimes`), from its
    candidates and logits (``model.regime_outputs(x)``): the Eq. 4 objective
    (`composite_loss`, which gets ``kw``: ``ds``, ``aux``, ``surrogates``) of each label's
    best-fitting candidate, plus ``regime_eps`` of every candidate's fit and ``lambda_regime``
    of the logits' cross-entropy towards the winner. Terms also report ``regime_ce`` and
    ``regime_agree`` (share of samples whose largest logit is the winner: what the committed
    output gets right)."""
    err = fit_errors(u_all, target, bounds, mask)
    win = winners(err)
    u_w = u_all[torch.arange(u_all.shape[0]), win]
    loss, terms = composite_loss(u_w, target, bounds, tc=tc, weights=weights, mask=mask, **kw)
    ce = cross_entropy(logits, win)
    extra = tc.regime_eps * err.mean(dim=1) + tc.lambda_regime * ce
    agree = (torch.argmax(logits, dim=1) == win).to(err.dtype)
    if weights is None:
        red = lambda v: v.mean()
    else:
        red = lambda v: (v * weights).sum() / weights.sum().clamp_min(1e-12)
    loss = loss + red(extra)
    terms = terms | {"regime_ce": float(red(ce).detach()), "regime_agree": float(red(agree).detach()),
                     "loss": float(loss.detach())}
    return loss, terms


# ---------------------------------------------------------------------------------
# Split and dropout
# ---------------------------------------------------------------------------------
def split_by_fixture(context: Mapping[str, np.ndarray], tc: TrainConfig, *, seed: int) -> tuple[np.ndarray, np.ndarray, list]:
    """Train / validation indices holding out whole fixture groups.

    A group is one combination of the ``tc.split_by`` context values; the held-out
    groups are ``tc.val_groups`` or a seeded ``tc.val_fraction`` of the groups.

    Returns:
        (train indices, validation indices, held-out groups).
    """
    for k in tc.split_by:
        if k not in context:
            raise ValueError(f"split_by key {k!r} is not in the dataset context (have: {sorted(context)})")
    cols = [np.asarray(context[k]) for k in tc.split_by]
    n = cols[0].shape[0]
    keys = [tuple(c[i].item() if hasattr(c[i], "item") else c[i] for c in cols) for i in range(n)]
    groups = sorted(set(keys), key=repr)
    if len(groups) < 2:
        raise ValueError(f"need at least 2 distinct values of {tc.split_by} to hold out by fixture, got {groups}")
    m = tc.min_scenes_per_group
    if m > 1:
        if "scene_id" not in context:
            raise ValueError("min_scenes_per_group > 1 needs a 'scene_id' context key")
        sid = np.asarray(context["scene_id"])
        n_scenes = {g: len(set(sid[[i for i, k in enumerate(keys) if k == g]].tolist())) for g in groups}
    if tc.val_groups:
        val = [g if isinstance(g, tuple) else (g,) for g in tc.val_groups]
        unknown = [g for g in val if g not in set(groups)]
        if unknown:
            raise ValueError(f"val_groups {unknown} do not occur in context {tc.split_by}")
        thin = [g for g in val if m > 1 and n_scenes[g] < m]
        if thin:
            raise ValueError(f"validation groups {thin} hold fewer than {m} scenes: a held-out group must hold "
                             f"several scenes of its geometry (merge groups or add scenes)")
    else:
        rng = np.random.default_rng(seed)
        eligible = [g for g in groups if m <= 1 or n_scenes[g] >= m]
        if not eligible or (len(eligible) == len(groups) and len(groups) < 2):
            raise ValueError(f"no group of {tc.split_by} holds {m} or more scenes: nothing to hold out "
                             f"(merge groups or add scenes)")
        n_val = min(len(groups) - 1, len(eligible), max(1, int(round(tc.val_fraction * len(groups)))))
        pick = rng.choice(len(eligible), size=n_val, replace=False)
        val = [eligible[i] for i in sorted(pick)]
    vset = set(val)
    is_val = np.array([k in vset for k in keys])
    if is_val.all():
        raise ValueError("the validation groups cover every sample: nothing left to train on")
    return np.flatnonzero(~is_val), np.flatnonzero(is_val), [g[0] if len(g) == 1 else g for g in val]


#: Per-channel RMSE names of the validation metrics (physical units), in output-channel order.
RMSE_NAMES = ("rmse_dA", "rmse_dphi", "rmse_dk", "rmse_b")


def per_sample_fit(u: np.ndarray, target: np.ndarray, bounds, mask: np.ndarray | None = None) -> np.ndarray:
    """Each sample's fit term, mean(((u − u*) / b)²) over its labelled channels and body points: (N,).

    The numpy form of the training loop's ``fit`` (`composite_loss` with ``fit_loss="mse"``):
    ``u``, ``target`` (N, K, S'), ``bounds`` (K,), ``mask`` (N, K) 0/1 labelled channels
    (None: all); a sample with no labelled channel scores 0.
    """
    u, t = np.asarray(u, np.float64), np.asarray(target, np.float64)
    b = np.asarray(bounds, np.float64).reshape(1, t.shape[1], 1)
    m = np.ones(t.shape[:2]) if mask is None else np.asarray(mask, np.float64)
    n_lab = np.maximum(m.sum(axis=1) * t.shape[2], 1.0)
    return ((((u - t) / b) ** 2) * m[:, :, None]).sum(axis=(1, 2)) / n_lab


def reference_predictions(U_train: np.ndarray, n_val: int, *, ctx_train: Mapping[str, np.ndarray],
                          ctx_val: Mapping[str, np.ndarray], mask_train: np.ndarray | None = None
                          ) -> tuple[dict[str, np.ndarray], int | None]:
    """What the trivial predictors of `reference_predictors` predict for ``n_val`` windows.

    Returns:
        ({name: (n_val, K, S') prediction}, the number of nearest-κ fallbacks or None when
        the contexts lack ``scene_id``, ``fixture_id`` or ``clearance``, and there is no
        nearest-κ predictor).
    """
    Ut = np.asarray(U_train, np.float64)
    shape = (int(n_val),) + Ut.shape[1:]
    mt = np.ones(Ut.shape[:2]) if mask_train is None else np.asarray(mask_train, np.float64)
    mean = (Ut * mt[:, :, None]).sum(axis=0) / np.maximum(mt.sum(axis=0), 1.0)[:, None]
    preds = {"zero": np.zeros(shape), "constant_mean": np.broadcast_to(mean, shape)}
    if not all(k in ctx_train and k in ctx_val for k in ("scene_id", "fixture_id", "clearance")):
        return preds, None
    st, ft, kt = (np.asarray(ctx_train[k]) for k in ("scene_id", "fixture_id", "clearance"))
    scenes = {}
    for sc in sorted(set(st.tolist()), key=repr):
        sel = st == sc
        ms = mt[sel]
        um = (Ut[sel] * ms[:, :, None]).sum(axis=0) / np.maximum(ms.sum(axis=0), 1.0)[:, None]
        scenes[sc] = (ft[sel][0], float(kt[sel][0]), np.where(ms.sum(axis=0)[:, None] > 0, um, mean))
    nk = np.empty(shape)
    n_fallback = 0
    for i, (f, k) in enumerate(zip(np.asarray(ctx_val["fixture_id"]), np.asarray(ctx_val["clearance"], float))):
        cand = [(abs(kk - k), kk, repr(sc), u) for sc, (ff, kk, u) in scenes.items() if ff == f]
        if cand:
            nk[i] = min(cand, key=lambda c: c[:3])[3]
        else:
            nk[i] = mean
            n_fallback += 1
    preds["nearest_kappa"] = nk
    return preds, n_fallback


def reference_predictors(U_train: np.ndarray, U_val: np.ndarray, bounds, *, ctx_train: Mapping[str, np.ndarray],
                         ctx_val: Mapping[str, np.ndarray], w_val: np.ndarray | None = None,
                         mask_train: np.ndarray | None = None, mask_val: np.ndarray | None = None) -> dict[str, dict]:
    """Trivial predictors on the validation windows, scored like the model's ``fit`` term.

    * ``zero``: u = 0 (the nominal gait);
    * ``constant_mean``: the mean training target (per channel and body point);
    * ``nearest_kappa``: the mean training target of the training scene (``scene_id``) of the
      same fixture (``fixture_id``) whose clearance is nearest (ties: the lower clearance,
      then the first scene id); a sample whose fixture has no training scene gets the
      constant mean (counted in ``n_fallback``).

    Each entry: ``fit`` = weighted mean over samples of mean((u − u*)/b)² (the model's
    ``val_fit``), and the per-channel RMSE (physical units) ``rmse_dA``, ``rmse_dphi``, ``rmse_dk``
    (and ``rmse_b`` with the curvature channel). With channel masks (N, K) the means run
    over the labelled channels only (a training mean per channel over its labelled samples).
    """
    Uv = np.asarray(U_val, np.float64)
    k_out = Uv.shape[1]
    w = np.ones(len(Uv)) if w_val is None else np.asarray(w_val, np.float64)
    mv = np.ones(Uv.shape[:2]) if mask_val is None else np.asarray(mask_val, np.float64)
    preds, n_fallback = reference_predictions(U_train, len(Uv), ctx_train=ctx_train, ctx_val=ctx_val,
                                              mask_train=mask_train)
    out = {}
    for name, u in preds.items():
        per = per_sample_fit(u, Uv, bounds, mv)
        rm = ((u - Uv) ** 2).mean(axis=2)
        out[name] = {"fit": float((per * w).sum() / max(w.sum(), 1e-12))} | {
            nm: float(np.sqrt((rm[:, c] * mv[:, c]).sum() / max(mv[:, c].sum(), 1.0)))
            for c, nm in enumerate(RMSE_NAMES[:k_out])}
    if n_fallback is not None:
        out["nearest_kappa"]["n_fallback"] = int(n_fallback)
    return out


def apply_sensor_dropout(x: torch.Tensor, p_pressure: float, p_inertial: float, generator: torch.Generator) -> torch.Tensor:
    """Per sample, set the pressure / inertial channels (values and masks) to missing (0).

    Args:
        x: (B, C, S, T) batch (not modified). p_pressure, p_inertial: probabilities.

    Returns:
        The batch with dropped channels zeroed (a new tensor if anything dropped).
    """
    b = x.shape[0]
    out = x
    for chans, p in ((PRESSURE_CHANNELS, p_pressure), (INERTIAL_CHANNELS, p_inertial)):
        if p <= 0:
            continue
        drop = torch.rand(b, generator=generator) < p
        if drop.any():
            if out is x:
                out = x.clone()
            idx = torch.tensor(chans)
            sel = out[:, idx]
            sel[drop] = 0.0
            out[:, idx] = sel
    return out


# ---------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------
@dataclass
class TrainResult:
    """Outcome of a training run.

    Attributes:
        model: the best (lowest validation objective) model, eval mode.
        history: one dict per epoch (the CSV rows).
        best_epoch: 1-based epoch of the best model. best_val: its validation objective.
        checkpoint_dir: where the best model was saved. log_path: the CSV log.
        val_groups: the held-out fixture groups. stopped_early: patience ran out.
        val_baselines: `reference_predictors` on the same validation windows (compare
            with ``history[best_epoch - 1]["val_fit"]``).
    """

    model: nn.Module
    history: list[dict[str, float]]
    best_epoch: int
    best_val: float
    checkpoint_dir: Path
    log_path: Path
    val_groups: list
    stopped_early: bool
    val_baselines: dict = field(default_factory=dict)


def _progress(progress: Any, epochs: int):
    if progress is None or progress is False:
        return None, None
    if callable(progress) and not isinstance(progress, (bool, str)):
        return None, progress
    if progress is True or progress == "tqdm":
        from tqdm.auto import tqdm

        return tqdm(total=epochs, desc="train", unit="epoch"), None
    raise ValueError(f"progress={progress!r} must be None, False, True, 'tqdm' or a callable(epoch, metrics)")


def _fit(model: nn.Module, kind: str, dataset: OperatorDataset, tc: TrainConfig, *, seed: int, out_dir: Path,
         spec: SnakeSpec, progress: Any, surrogates, target_map: np.ndarray | None, ds: float,
         data_info: Mapping[str, Any] | None = None) -> TrainResult:
    torch.set_num_threads(tc.num_threads)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tr_idx, va_idx, val_groups = split_by_fixture(dataset.context, tc, seed=seed)
    gen = torch.Generator().manual_seed(seed)
    k_out = int(model.bounds.numel())
    regimes = int(getattr(model.config, "regimes", 1))
    dataset = dataset.with_outputs(k_out)
    x_all = torch.from_numpy(dataset.X)
    u_all = torch.from_numpy(dataset.U)
    m_np = dataset.mask()
    m_all = None if dataset.channel_mask is None else torch.from_numpy(m_np)
    aux_all = {k: torch.from_numpy(v) for k, v in dataset.aux.items()}
    w_all = None if dataset.weights is None else torch.from_numpy(dataset.weights)
    if target_map is not None:  # the recurrent baseline predicts at the joints
        jm = torch.from_numpy(target_map.astype(np.float32))
        u_all = u_all @ jm.T
        aux_all = {k: (v @ jm.T if v.dim() == 3 and v.shape[-1] == jm.shape[1] else v) for k, v in aux_all.items()}
    bounds = model.bounds
    kappa_head = bool(getattr(model.config, "clearance_head", False))
    kappa_all = None
    if kappa_head:
        if "clearance" not in dataset.context:
            raise ValueError("an operator with the clearance head trains on the windows' scene clearance: "
                             "the dataset's context has no 'clearance'")
        cap = float(model.config.kappa_cap)
        kappa_all = torch.from_numpy(np.minimum(np.asarray(dataset.context["clearance"], np.float64), cap)
                                     .astype(np.float32))
    val_baselines = reference_predictors(
        u_all.numpy()[tr_idx], u_all.numpy()[va_idx], bounds.detach().numpy(),
        ctx_train={k: v[tr_idx] for k, v in dataset.context.items()},
        ctx_val={k: v[va_idx] for k, v in dataset.context.items()},
        w_val=None if dataset.weights is None else dataset.weights[va_idx],
        mask_train=m_np[tr_idx], mask_val=m_np[va_idx])
    if kappa_head:  # the best constant under the pinball loss: the training targets' τ-quantile
        kt, kv = kappa_all.numpy()[tr_idx].astype(np.float64), kappa_all.numpy()[va_idx].astype(np.float64)
        const = float(np.quantile(kt, tc.clearance_quantile))
        val_baselines["clearance_constant"] = {
            "value": const, "pinball": pinball_np(kv - const, tc.clearance_quantile),
            "mae": float(np.mean(np.abs(kv - const))) if kv.size else float("nan")}
    opt = torch.optim.Adam(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=tc.epochs, eta_min=tc.lr * tc.lr_min_ratio)

    def batch(idx: torch.Tensor):
        aux = {k: v[idx] for k, v in aux_all.items()}
        return (x_all[idx], u_all[idx], aux, None if w_all is None else w_all[idx],
                None if m_all is None else m_all[idx])

    def evaluate(idx: np.ndarray) -> dict[str, float]:
        model.eval()
        sums: dict[str, float] = {}
        wtot = 0.0
        with torch.no_grad():
            for start in range(0, len(idx), 1024):
                ii = torch.from_numpy(idx[start:start + 1024])
                x, u_t, aux, w, m = batch(ii)
                if regimes > 1:  # one forward pass: the candidates, and the committed field from them
                    u_all, logits = model.regime_outputs(x)
                    u = commit(u_all, logits)
                elif kappa_head:
                    u, kh = model.outputs(x)
                else:
                    u = model(x)
                _, terms = composite_loss(u, u_t, bounds, ds=ds, tc=tc, aux=aux, weights=w, surrogates=surrogates,
                                          mask=m)
                if kappa_head:  # per window; the window count weighs it below
                    kt = kappa_all[ii]
                    sums["_kpin"] = sums.get("_kpin", 0.0) + float(pinball_loss(kh, kt, tc.clearance_quantile)) * len(ii)
                    sums["_kabs"] = sums.get("_kabs", 0.0) + float((kh - kt).abs().sum())
                    sums["_kn"] = sums.get("_kn", 0.0) + len(ii)
                if regimes > 1:  # selected on its own objective; fit and mse stay the committed output's
                    _, rt = regime_loss(u_all, logits, u_t, bounds, ds=ds, tc=tc, aux=aux, weights=w,
                                        surrogates=surrogates, mask=m)
                    terms |= {"loss": rt["loss"], "winner_fit": rt["fit"], "regime_ce": rt["regime_ce"],
                              "regime_agree": rt["regime_agree"]}
                bw = float(len(ii) if w is None else w.sum())
                for k, v in terms.items():
                    sums[k] = sums.get(k, 0.0) + v * bw
                rm = ((u - u_t) ** 2).mean(dim=2)  # (B, K) unweighted
                mm = torch.ones_like(rm) if m is None else m
                for c, nm in enumerate(RMSE_NAMES[:k_out]):
                    sums["_" + nm] = sums.get("_" + nm, 0.0) + float((rm[:, c] * mm[:, c]).sum())
                    sums["_n" + nm] = sums.get("_n" + nm, 0.0) + float(mm[:, c].sum())
                wtot += bw
        out = {k: v / max(wtot, 1e-12) for k, v in sums.items() if not k.startswith("_")}
        for nm in RMSE_NAMES[:k_out]:
            out[nm] = math.sqrt(sums["_" + nm] / max(sums["_n" + nm], 1.0))
        if kappa_head:  # the selection objective is the training one: imitation + weighted clearance
            n = max(sums.get("_kn", 0.0), 1.0)
            out["clearance_pinball"] = sums.get("_kpin", 0.0) / n
            out["clearance_mae"] = sums.get("_kabs", 0.0) / n
            out["loss"] = out["loss"] + tc.clearance_weight * out["clearance_pinball"]
        return out

    log_path = out_dir / f"train_log_{kind}.csv"
    history: list[dict[str, float]] = []
    best = (math.inf, 0, copy.deepcopy(model.state_dict()))
    bar, callback = _progress(progress, tc.epochs)
    stale = 0
    stopped = False
    writer = None
    tr_t = torch.from_numpy(tr_idx)
    with open(log_path, "w", newline="") as fh:
        for epoch in range(1, tc.epochs + 1):
            t0 = time.perf_counter()
            model.train()
            perm = tr_t[torch.randperm(len(tr_t), generator=gen)]
            sums: dict[str, float] = {}
            nb = 0
            for start in range(0, len(perm), tc.batch_size):
                x, u_t, aux, w, m = batch(perm[start:start + tc.batch_size])
                x = apply_sensor_dropout(x, tc.dropout_pressure_p, tc.dropout_inertial_p, gen)
                if regimes > 1:
                    loss, terms = regime_loss(*model.regime_outputs(x), u_t, bounds, ds=ds, tc=tc, aux=aux,
                                              weights=w, surrogates=surrogates, mask=m)
                elif kappa_head:
                    ii = perm[start:start + tc.batch_size]
                    u, kh = model.outputs(x)
                    loss, terms = composite_loss(u, u_t, bounds, ds=ds, tc=tc, aux=aux, weights=w,
                                                 surrogates=surrogates, mask=m)
                    kpin = pinball_loss(kh, kappa_all[ii], tc.clearance_quantile)
                    loss = loss + tc.clearance_weight * kpin
                    terms |= {"clearance_pinball": float(kpin.detach()), "loss": float(loss.detach())}
                else:
                    loss, terms = composite_loss(model(x), u_t, bounds, ds=ds, tc=tc, aux=aux, weights=w,
                                                 surrogates=surrogates, mask=m)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                if tc.grad_clip > 0:
                    nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
                opt.step()
                for k, v in terms.items():
                    sums[k] = sums.get(k, 0.0) + v
                nb += 1
            lr = opt.param_groups[0]["lr"]
            sched.step()
            val = evaluate(va_idx)
            row = {"epoch": epoch, "lr": lr}
            row |= {f"train_{k}": v / max(nb, 1) for k, v in sums.items()}
            row |= {f"val_{k}": v for k, v in val.items()}
            row["time_s"] = time.perf_counter() - t0
            history.append(row)
            if writer is None:
                writer = csv.DictWriter(fh, fieldnames=list(row))
                writer.writeheader()
            writer.writerow({k: row.get(k, "") for k in writer.fieldnames})
            fh.flush()
            if val["loss"] < best[0] - tc.min_delta:
                best = (val["loss"], epoch, copy.deepcopy(model.state_dict()))
                stale = 0
            else:
                stale += 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix(val=f"{val['loss']:.4g}")
            if callback is not None:
                callback(epoch, row)
            if stale >= tc.patience:
                stopped = True
                break
    if bar is not None:
        bar.close()
    model.load_state_dict(best[2])
    model.eval()
    ck = save_checkpoint(model, out_dir / kind, spec=spec, extra={
        "train_config": tc.to_dict(), "seed": seed, "best_epoch": best[1], "best_val_loss": best[0],
        "val_groups": _jsonable(val_groups), "n_train": int(len(tr_idx)), "n_val": int(len(va_idx)),
        "val_baselines": val_baselines, "data": _jsonable(dict(data_info or {})),
    })
    return TrainResult(model, history, best[1], best[0], ck, log_path, val_groups, stopped, val_baselines)


def _seed_all(seed: int) -> None:
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed={seed!r} must be a non-negative integer")
    torch.manual_seed(seed)
    np.random.seed(seed % (2**32))


def train_operator(
    dataset: OperatorDataset,
    config: OperatorConfig,
    *,
    seed: int,
    out_dir: str | Path,
    train: TrainConfig | None = None,
    spec: SnakeSpec | None = None,
    progress: Any = None,
    surrogates: Mapping[str, tuple[float, Surrogate]] | None = None,
    data_info: Mapping[str, Any] | None = None,
    init_from: str | Path | None = None,
) -> TrainResult:
    """Train a `GaitOperator` on teacher fields with the Eq. 4 objective.

    Args:
        dataset: fields X (N, C, S, T), targets U (N, K, S) (a 3-channel set trains a
            steering model with the curvature channel unlabelled), context with the
            ``train.split_by`` keys; C, S, T must match ``config``.
        config: the operator architecture.
        seed: seeds the initialisation, the split, batching and dropout.
        out_dir: receives ``operator/`` (checkpoint) and ``train_log_operator.csv``.
        train: hyper-parameters (`TrainConfig()` if None).
        spec: the robot, recorded in the checkpoint (`SnakeSpec()` if None).
        progress: None/False (quiet), True/"tqdm", or a callable(epoch, metrics).
        surrogates: name → (λ, term), replacing the built-in progress/slip/energy proxies.
        data_info: what the training data is (e.g. ``n_labels``, ``n_scenes``, ``n_windows``),
            stored in the checkpoint metadata under ``data``.
        init_from: an operator checkpoint to start from (fine-tuning); its architecture must
            equal ``config``.

    Returns:
        `TrainResult` with the best-validation model.
    """
    tc = train or TrainConfig()
    _check_data(dataset, config.n_channels, config.n_s, config.window)
    _seed_all(seed)
    model = GaitOperator(config)
    if init_from is not None:
        model.load_state_dict(_initial_state(model, init_from, spec=spec))
    return _fit(model, "operator", dataset, tc, seed=seed, out_dir=Path(out_dir), spec=spec or SnakeSpec(),
                progress=progress, surrogates=surrogates, target_map=None, ds=1.0 / (config.n_s - 1),
                data_info=data_info)


def _initial_state(model: nn.Module, init_from: str | Path, *, spec: SnakeSpec | None) -> dict:
    """The weights to fine-tune ``model`` from: the checkpoint's, whose architecture must equal
    the model's, except that the model may add the curvature channel (its ΔA/Δφ/Δk rows of the
    last layer are copied, the new row keeps its initialisation) and, an operator, the
    clearance head (Q's weights on the new κ̂ input start at zero and the head keeps its
    initialisation, so the corrections start exactly as the checkpoint's)."""
    cfg = model.config
    start = load_checkpoint(init_from, spec=spec)
    additions = [{}]
    if cfg.steers:
        additions.append({"steer": False})
    if getattr(cfg, "clearance_head", False):
        additions += [a | {"clearance_head": False} for a in list(additions)]
    if not any(start.config == type(cfg).from_dict(cfg.to_dict() | a) for a in additions):
        raise ValueError(f"checkpoint {init_from} has another architecture than the config "
                         f"(a model may add the curvature channel or the clearance head to it)")
    state = start.model.state_dict()
    if start.config == cfg:
        return state
    own = model.state_dict()
    for key, value in own.items():
        if key not in state:  # the clearance head: its initialisation
            state[key] = value.clone()
        elif state[key].shape != value.shape:
            merged = value.clone()
            if key == "proj1.weight" and value.shape[1] == state[key].shape[1] + 1:  # Q's new κ̂ input
                merged[:, :-1] = state[key]
                merged[:, -1] = 0.0
            else:  # the last layer: one more output row
                merged[: state[key].shape[0]] = state[key]
            state[key] = merged
    return state


def train_recurrent(
    dataset: OperatorDataset,
    config: RecurrentConfig | None = None,
    *,
    seed: int,
    out_dir: str | Path,
    train: TrainConfig | None = None,
    spec: SnakeSpec | None = None,
    progress: Any = None,
    surrogates: Mapping[str, tuple[float, Surrogate]] | None = None,
    data_info: Mapping[str, Any] | None = None,
    init_from: str | Path | None = None,
) -> TrainResult:
    """Train the recurrent baseline on the same data, split, objective and budget.

    Targets (and grid-shaped surrogate sensitivities) are sampled at the joints by
    linear interpolation; roughness uses the joint spacing. ``init_from``: a recurrent
    checkpoint to start from, as in `train_operator`.
    """
    tc = train or TrainConfig()
    spec = spec or SnakeSpec()
    n, c, s, t = dataset.X.shape
    config = config or RecurrentConfig(n_channels=c, n_s=s, window=t, n_joints=spec.n_joints)
    _check_data(dataset, config.n_channels, config.n_s, config.window)
    _seed_all(seed)
    model = RecurrentPolicy(config)
    if init_from is not None:
        model.load_state_dict(_initial_state(model, init_from, spec=spec))
    jm = grid_to_joints(config.n_s, config.n_joints)
    return _fit(model, "recurrent", dataset, tc, seed=seed, out_dir=Path(out_dir), spec=spec, progress=progress,
                surrogates=surrogates, target_map=jm, ds=1.0 / (config.n_joints + 1), data_info=data_info)


def _check_data(ds: OperatorDataset, c: int, s: int, t: int) -> None:
    if not isinstance(ds, OperatorDataset):
        raise ValueError("dataset must be an OperatorDataset")
    if ds.X.shape[1:] != (c, s, t):
        raise ValueError(f"dataset fields have shape (C, S, T) = {ds.X.shape[1:]}, the config needs {(c, s, t)}")
