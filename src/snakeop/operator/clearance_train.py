"""Training the clearance estimator on free supervision (`snakeop clearance`).

The samples are (features, κ under the body) pairs from `snakeop.experiments.clearance`.
Validation holds out whole episodes (a stable hash of the episode's file, about
``val_frac`` of them), so no scene is in both splits. The model kept is the epoch of least
validation pinball loss; beside it the checkpoint records what a trivial predictor scores:
the training targets' τ-quantile as a constant (the best constant under the pinball loss).
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from snakeop.core.errors import SpecError, check_int, check_range
from snakeop.core.spec import SnakeSpec
from snakeop.operator.checkpoint import save_checkpoint
from snakeop.operator.clearance import (KAPPA_BANDS, ClearanceConfig, ClearanceNet, pinball_loss, pinball_np,
                                        same_features)

__all__ = ["ClearanceTrainConfig", "train_clearance", "clearance_metrics"]


@dataclass(frozen=True)
class ClearanceTrainConfig:
    """Optimiser settings (stored in the checkpoint)."""

    epochs: int = 30
    batch: int = 512
    lr: float = 3e-3
    weight_decay: float = 1e-4
    val_frac: float = 0.15
    seed: int = 0

    def __post_init__(self) -> None:
        check_int("epochs", self.epochs, 1, 10_000)
        check_int("batch", self.batch, 1, 1_000_000)
        check_range("lr", self.lr, 0.0, 1.0, lo_open=True)
        check_range("weight_decay", self.weight_decay, 0.0, 1.0)
        check_range("val_frac", self.val_frac, 0.0, 0.9, lo_open=True)
        check_int("seed", self.seed, 0, 2**31 - 1)


def _val_episode(name: str, val_frac: float) -> bool:
    h = int(hashlib.sha256(name.encode()).hexdigest()[:8], 16) / 16**8
    return h < val_frac


def clearance_metrics(pred: np.ndarray, kappa: np.ndarray, config: ClearanceConfig) -> dict[str, Any]:
    """Pinball loss, coverage (share with true clearance >= estimate), overestimate and RMSE,
    overall and per κ band (`KAPPA_BANDS`), against the capped target."""
    y = np.minimum(kappa, config.kappa_cap)
    d = y - pred
    tau = config.quantile

    def summary(m: np.ndarray) -> dict[str, float]:
        if not m.any():
            return {"n": 0}
        dm = d[m]
        return {"n": int(m.sum()), "pinball": pinball_np(dm, tau),
                "coverage": float(np.mean(dm >= 0)), "rmse": float(np.sqrt(np.mean(dm * dm))),
                "overestimate_p90": float(np.quantile(np.maximum(-dm, 0.0), 0.9)),
                "median_error": float(np.median(-dm))}

    bands = {}
    edges = KAPPA_BANDS + (np.inf,)
    for lo, hi in zip(edges[:-1], edges[1:]):
        bands[f"{lo:g}-{hi:g}"] = summary((kappa >= lo) & (kappa < hi))
    return {"all": summary(np.ones_like(kappa, dtype=bool)), "bands": bands}


def train_clearance(data: dict[str, Any], out: str | Path, *, config: ClearanceConfig | None = None,
                    train: ClearanceTrainConfig | None = None, spec: SnakeSpec | None = None,
                    log: Any = print) -> dict[str, Any]:
    """Train a `ClearanceNet` on ``data`` (`load_clearance_data`'s dict) and write its checkpoint to ``out``.

    Returns:
        The training summary (also stored in the checkpoint's ``extra``).
    """
    config = config or ClearanceConfig()
    train = train or ClearanceTrainConfig()
    spec = spec or SnakeSpec()
    feats, kappa, ep = data["features"], data["kappa"], data["episode"]
    if feats.shape[1:] != (config.n_features, config.n_s):
        raise SpecError(f"features are {feats.shape[1:]}, the config needs ({config.n_features}, {config.n_s}): "
                        f"collected with other feature settings")
    want = config.to_dict()
    for m in data["metas"]:
        got = m["config"]["features"]
        for key in same_features(got, want):
            raise SpecError(f"episode {m['episode']} was collected with {key}={got.get(key)!r}, the estimator "
                            f"is configured with {want[key]!r}")
    names = [f"{m['config']['seed']}/{m['episode']}" for m in data["metas"]]
    val_ep = np.array([_val_episode(n, train.val_frac) for n in names])
    is_val = val_ep[ep]
    if is_val.all() or not is_val.any():
        raise SpecError(f"{len(names)} episodes cannot be split into training and validation: collect more")
    torch.manual_seed(train.seed)
    rng = np.random.default_rng(train.seed)
    xtr, ytr = torch.tensor(feats[~is_val]), torch.tensor(np.minimum(kappa[~is_val], config.kappa_cap))
    xva, yva = torch.tensor(feats[is_val]), np.minimum(kappa[is_val], config.kappa_cap)
    model = ClearanceNet(config)
    flat = xtr.transpose(1, 2).reshape(-1, config.n_features)
    model.feature_mean.copy_(flat.mean(0))
    model.feature_std.copy_(flat.std(0).clamp_min(1e-3))
    opt = torch.optim.AdamW(model.parameters(), lr=train.lr, weight_decay=train.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=train.epochs)
    best, best_state, history = np.inf, None, []
    t0 = time.perf_counter()
    n = len(xtr)
    for epoch in range(train.epochs):
        model.train()
        perm = torch.tensor(rng.permutation(n))
        tot = 0.0
        for i in range(0, n, train.batch):
            idx = perm[i:i + train.batch]
            loss = pinball_loss(model(xtr[idx]), ytr[idx], config.quantile)
            opt.zero_grad()
            loss.backward()
            opt.step()
            tot += float(loss.detach()) * len(idx)
        sched.step()
        val = pinball_np(yva - _predict(model, xva), config.quantile)
        history.append({"epoch": epoch, "train_pinball": tot / n, "val_pinball": val})
        if log:
            log(f"epoch {epoch:3d}  train {tot / n:.5f}  val {val:.5f}")
        if val < best:
            best, best_state = val, {k: v.clone() for k, v in model.state_dict().items()}
    model.load_state_dict(best_state)
    model.eval()
    pred = _predict(model, xva)
    const = float(np.quantile(ytr.numpy(), config.quantile))
    summary = {
        "n_episodes": len(names), "n_val_episodes": int(val_ep.sum()), "n_train": int(n), "n_val": int(len(xva)),
        "best_epoch": int(np.argmin([h["val_pinball"] for h in history])), "train_config": asdict(train),
        "val": clearance_metrics(pred, kappa[is_val], config),
        "val_constant_quantile": {"value": const,
                                  **clearance_metrics(np.full(len(yva), const), kappa[is_val], config)["all"]},
        "history": history, "train_wall_s": time.perf_counter() - t0,
        "drivers": sorted({m["driver"] for m in data["metas"]}),
    }
    save_checkpoint(model, out, spec=spec, extra=summary)
    return summary


def _predict(model: ClearanceNet, x: torch.Tensor) -> np.ndarray:
    model.eval()
    with torch.no_grad():
        return np.concatenate([model(x[i:i + 4096]).numpy() for i in range(0, len(x), 4096)])
