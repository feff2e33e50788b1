"""How much of the clearance ratio κ a student can read from its proprioceptive window.

    PYTHONPATH=src python scripts/kappa_probe.py --data DIR [DIR ...] [--checkpoint CKPT] [--out FILE]

The teacher's labels change regime with κ (ΔA < 0 below κ ≈ 1.35, Δφ > 0 from κ ≈ 1.5),
so a student must tell from its fields which side of the boundary it is on. Linear
(ridge) probes, scored on scenes held out in 5 folds (a scene's windows never split):

* R² of κ from (a) hand features of the window (per value channel: mean |x|, rms and
  temporal std, averaged over the body) and (b) the operator's own temporal features at
  the last tick (mean and max over the body), per fixture (elbows left out: their
  labels follow the bend as much as κ);
* inside κ ∈ [1.3, 1.7], the accuracy of telling κ ≥ 1.5 from κ < 1.5 against always
  answering the majority side.

Each side-of-the-boundary probe is also run as a small nonlinear one (a 64-64 MLP with a
logistic loss, the same folds): probes bound what is readable from below.
Also the labels' joint-mean ΔA and Δφ per κ band. Prints one JSON object (and writes it
with ``--out``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from snakeop.core.provenance import write_json_atomic
from snakeop.core.spec import SnakeSpec
from snakeop.operator.checkpoint import load_checkpoint
from snakeop.operator.from_targets import calibration_routine, load_training_set
from snakeop.operator.policies import asset_checkpoint

BANDS = ((1.05, 1.3), (1.3, 1.4), (1.4, 1.5), (1.5, 1.6), (1.6, 1.85))


def ridge_cv(F: np.ndarray, y: np.ndarray, groups: np.ndarray, folds: list[np.ndarray], lam: float = 1.0) -> np.ndarray:
    """Out-of-fold predictions of a ridge regression on standardised features."""
    pred = np.empty_like(y, dtype=float)
    for fo in folds:
        te = np.isin(groups, fo)
        tr = ~te
        if not te.any() or tr.sum() < 2:
            continue
        mu, sd = F[tr].mean(0), F[tr].std(0) + 1e-9
        a = np.c_[(F[tr] - mu) / sd, np.ones(tr.sum())]
        w = np.linalg.solve(a.T @ a + lam * np.eye(a.shape[1]), a.T @ y[tr])
        pred[te] = np.c_[(F[te] - mu) / sd, np.ones(te.sum())] @ w
    return pred


def mlp_cv(F: np.ndarray, y: np.ndarray, groups: np.ndarray, folds: list[np.ndarray], *, seed: int = 0,
           steps: int = 400) -> np.ndarray:
    """Out-of-fold logits of a small nonlinear probe (64-64 SiLU MLP, logistic loss, Adam)."""
    pred = np.empty_like(y, dtype=float)
    for k, fo in enumerate(folds):
        te = np.isin(groups, fo)
        tr = ~te
        if not te.any() or tr.sum() < 2:
            continue
        mu, sd = F[tr].mean(0), F[tr].std(0) + 1e-9
        xt = torch.tensor((F[tr] - mu) / sd, dtype=torch.float32)
        yt = torch.tensor(y[tr], dtype=torch.float32)
        torch.manual_seed(seed + k)
        net = torch.nn.Sequential(torch.nn.Linear(F.shape[1], 64), torch.nn.SiLU(), torch.nn.Linear(64, 64),
                                  torch.nn.SiLU(), torch.nn.Linear(64, 1))
        opt = torch.optim.Adam(net.parameters(), lr=3e-3, weight_decay=1e-3)
        for _ in range(steps):
            opt.zero_grad()
            torch.nn.functional.binary_cross_entropy_with_logits(net(xt)[:, 0], yt).backward()
            opt.step()
        with torch.no_grad():
            pred[te] = net(torch.tensor((F[te] - mu) / sd, dtype=torch.float32))[:, 0].numpy()
    return pred


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", nargs="+", required=True, help="dataset directories from `snakeop targets`")
    ap.add_argument("--checkpoint", default=str(asset_checkpoint("gano_w48")), help="operator whose features to probe")
    ap.add_argument("--seed", type=int, default=0, help="fold assignment of the scenes")
    ap.add_argument("--out", default=None, help="also write the JSON object here")
    a = ap.parse_args()
    spec = SnakeSpec()
    ds = load_training_set(a.data, spec, calibration_routine(spec, seed=2))
    X, U, ctx = ds.X, ds.U, ds.context
    kappa = ctx["clearance"].astype(float)
    fixture = np.asarray(ctx["fixture_id"])
    scene = np.asarray(ctx["scene_id"])
    values = X[:, : X.shape[1] // 2]  # value channels (the rest are their validity masks)
    f_hand = np.concatenate([np.abs(values).mean((2, 3)), np.sqrt((values ** 2).mean((2, 3))),
                             values.std(3).mean(2)], 1)
    model = load_checkpoint(a.checkpoint, spec=spec, expect_kind="operator").model
    with torch.no_grad():
        feats = [model._features(torch.from_numpy(X[i:i + 256])) for i in range(0, len(X), 256)]
    f_net = np.concatenate([torch.cat([f.mean(1), f.amax(1)], 1).numpy() for f in feats])
    rng = np.random.default_rng(a.seed)
    scenes = np.unique(scene)
    rng.shuffle(scenes)
    folds = np.array_split(scenes, 5)

    def r2(F, m):
        y = kappa[m]
        p = ridge_cv(F[m], y, scene[m], folds)
        return float(1 - ((p - y) ** 2).sum() / ((y - y.mean()) ** 2).sum())

    def side(F, m):
        y = (kappa[m] >= 1.5).astype(float)
        p = ridge_cv(F[m], y, scene[m], folds)
        q = mlp_cv(F[m], y, scene[m], folds, seed=a.seed)
        return {"accuracy": float(((p > 0.5) == (y > 0.5)).mean()),
                "accuracy_mlp": float(((q > 0.0) == (y > 0.5)).mean()),
                "majority": float(max(y.mean(), 1 - y.mean())), "n": int(m.sum())}

    out: dict = {"data": [f"{Path(d).parent.name}/{Path(d).name}" for d in a.data],
                 "checkpoint": Path(a.checkpoint).name, "n_windows": int(len(X)), "probes": {}}
    for name in ("straight", "rubble", "tray", "all_but_elbow"):
        m = (fixture != "elbow") if name == "all_but_elbow" else (fixture == name)
        band = m & (kappa >= 1.3) & (kappa <= 1.7)
        out["probes"][name] = {"n": int(m.sum()), "kappa_r2_hand": r2(f_hand, m), "kappa_r2_operator": r2(f_net, m),
                               "side_of_1.5_hand": side(f_hand, band), "side_of_1.5_operator": side(f_net, band)}
    out["labels_by_kappa"] = {}
    for lo, hi in BANDS:
        m = (kappa >= lo) & (kappa < hi) & (fixture != "elbow")
        out["labels_by_kappa"][f"{lo}-{hi}"] = {
            "n": int(m.sum()), "mean_dA_rad": float(U[m, 0].mean()), "mean_dphi_rad": float(U[m, 1].mean()),
            "share_dphi_above_0.05": float((U[m, 1].mean(1) > 0.05).mean()),
            "share_dA_below_-0.05": float((U[m, 0].mean(1) < -0.05).mean())}
    print(json.dumps(out, indent=1))
    if a.out:
        write_json_atomic(a.out, out)


if __name__ == "__main__":
    main()
