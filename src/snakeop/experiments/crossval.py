"""Grouped cross-validation of the students against the trivial predictors.

    cross_validate(["data/ocp_ab/grid_ocp"], "runs/cv", folds=5, workers=2)

One held-out split measures one draw of geometry groups, and the fit it reports is the
best over the epochs *on those very windows*: early stopping selects on them. Here every
geometry group (fixture × clearance band, `GEOMETRY_GROUP`) is a test group exactly once:

1. the groups are dealt into ``folds`` folds of near-equal label counts (`assign_folds`);
2. for each fold, the students are trained by `train_from_datasets` on the other folds'
   groups alone (``exclude_groups``), early stopping on an inner split of those groups;
   the test fold's windows are never seen, not even for the choice of epoch;
3. the test fold's training pairs are scored: each student, and the zero, constant-mean
   and nearest-κ predictors built from every other fold's training pairs (the data the
   student's whole procedure had; `reference_predictions`), by the training loop's fit
   term (`per_sample_fit`). The recurrent baseline and its trivial predictors are scored
   at the joints, as it is trained.

The summary pools the test windows of every fold: each predictor's fit, and each
student's paired difference from and ratio to the nearest-κ and constant-mean predictors
with bootstrap intervals over geometry groups (the unit that is held out) and over scenes
(`cluster_bootstrap`), and each fold's training (the last epoch's training fit beside the
epoch its inner split kept: a student that underfits its own data shows there). A fold
writes ``fold_<i>/fold.json`` (its test groups, each learning rate's inner fit and the
choice, its time and code version) and then ``fold_<i>/scores.npz``, last, so a killed run
resumes with the folds that had not finished; the plan (``folds.json``) must match to resume.
"""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from snakeop.analysis.stats import cluster_bootstrap
from snakeop.core.errors import SpecError, check_int
from snakeop.core.provenance import code_version, package_versions, write_json_atomic
from snakeop.core.spec import SnakeSpec
from snakeop.experiments.parallel import make_backend
from snakeop.operator.checkpoint import load_checkpoint
from snakeop.operator.fields import Calibration
from snakeop.operator.from_targets import GEOMETRY_GROUP, calibration_routine, load_training_set
from snakeop.operator.model import OperatorConfig
from snakeop.operator.recurrent import grid_to_joints
from snakeop.operator.train import TrainConfig, per_sample_fit, reference_predictions
from snakeop.operator.workflow import train_from_datasets

__all__ = ["PREDICTORS", "assign_folds", "cross_validate", "summarise_scores"]

#: The trivial predictors scored beside each student (`reference_predictions`).
PREDICTORS = ("zero", "constant_mean", "nearest_kappa")
#: What the students are compared with in the summary's paired differences.
AGAINST = ("nearest_kappa", "constant_mean")


def assign_folds(weights: Mapping[str, float], folds: int, *, seed: int) -> list[list[str]]:
    """Deal groups into ``folds`` folds of near-equal total weight.

    The groups are shuffled with ``seed``, ordered by weight (heaviest first, stable), and
    each goes to the fold with the least weight so far (ties: the lowest fold index).

    Returns:
        ``folds`` sorted lists of group names; every group in exactly one.
    """
    check_int("folds", folds, 2, 1000)
    names = sorted(weights)
    if len(names) < folds:
        raise SpecError(f"{folds} folds need at least {folds} geometry groups, the data has {len(names)}")
    order = [names[i] for i in np.random.default_rng(seed).permutation(len(names))]
    order.sort(key=lambda g: -float(weights[g]))
    load = [0.0] * folds
    out: list[list[str]] = [[] for _ in range(folds)]
    for g in order:
        i = min(range(folds), key=lambda j: (load[j], j))
        out[i].append(g)
        load[i] += float(weights[g])
    return [sorted(f) for f in out]


def _predict(model, x: np.ndarray, batch: int = 512) -> np.ndarray:
    import torch

    outs = []
    with torch.no_grad():
        for s in range(0, len(x), batch):
            outs.append(model(torch.from_numpy(np.ascontiguousarray(x[s:s + batch]))).numpy())
    return np.concatenate(outs).astype(np.float64)


def _run_fold(task: Mapping[str, Any]) -> dict:
    """Train one fold's students without its test groups, then score its test windows."""
    import torch

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    out = Path(task["out"])
    test = list(task["test_groups"])
    lrs = list(task["lrs"])
    kinds = [k for k, on in (("operator", task["operator"]), ("recurrent", task["recurrent"])) if on]
    # one learning rate trains into the fold's folder; several each into their own, and each
    # student keeps the one whose inner validation (never the test groups) was best
    dirs = [out] if len(lrs) == 1 else [out / f"lr_{j}" for j in range(len(lrs))]
    inner: dict[str, list[float]] = {k: [] for k in kinds}
    for lr, d in zip(lrs, dirs):
        summary = train_from_datasets(task["data"], d, width=task["width"], epochs=task["epochs"],
                                      seed=task["seed"], recurrent=task["recurrent"], operator=task["operator"],
                                      patience=task["patience"], weight_decay=task["weight_decay"],
                                      clearance_head=task["clearance_head"], exclude_groups=test, lr=lr,
                                      temporal_width=task["temporal_width"], temporal_kernel=task["temporal_kernel"])
        for k in kinds:
            inner[k].append(float(summary[k]["best_val"]))
    chosen = {k: int(np.argmin(v)) for k, v in inner.items()}
    spec = SnakeSpec()
    ds = load_training_set(task["data"], spec, Calibration.load(dirs[0] / "calibration.json"))
    groups = np.asarray(ds.context[GEOMETRY_GROUP]).astype(str)
    is_test = np.isin(groups, test)
    te, rest = np.flatnonzero(is_test), np.flatnonzero(~is_test)
    w = np.ones(len(ds)) if ds.weights is None else np.asarray(ds.weights, np.float64)
    ctx_rest = {k: v[rest] for k, v in ds.context.items()}
    ctx_test = {k: v[te] for k, v in ds.context.items()}
    arrays: dict[str, np.ndarray] = {
        "group": groups[te], "scene": np.asarray(ds.context["scene_id"])[te].astype(str), "weight": w[te],
        "fixture": np.asarray(ds.context["fixture_id"])[te].astype(str),
        "clearance": np.asarray(ds.context["clearance"], np.float64)[te]}
    for kind in kinds:
        U = np.asarray(ds.U, np.float64)
        if kind == "recurrent":  # trained and scored at the joints
            U = np.einsum("js,nks->nkj", grid_to_joints(U.shape[2], spec.n_joints), U)
        for j, d in enumerate(dirs):
            ck = load_checkpoint(d / kind, spec=spec, expect_kind=kind)
            bounds = ck.model.bounds.detach().numpy()
            Uk = U[:, :len(bounds)]
            fit = per_sample_fit(_predict(ck.model, ds.X[te]), Uk[te], bounds)
            if len(dirs) > 1:  # every candidate's test fit, for the record: none was chosen on it
                arrays[f"{kind}/lr_{j}"] = fit
            if j == chosen[kind]:
                arrays[f"{kind}/{kind}"] = fit
                preds, _ = reference_predictions(Uk[rest], len(te), ctx_train=ctx_rest, ctx_val=ctx_test)
                for name, u in preds.items():
                    arrays[f"{kind}/{name}"] = per_sample_fit(u, Uk[te], bounds)
    info = {"fold": task["fold"], "test_groups": test, "n_test": int(len(te)), "n_rest": int(len(rest)),
            "lrs": lrs, "inner_val": inner, "chosen_lr": {k: lrs[j] for k, j in chosen.items()},
            "time_s": time.perf_counter() - t0, "code_version": code_version()}
    write_json_atomic(out / "fold.json", info)
    np.savez(out / "scores.tmp.npz", **arrays)
    (out / "scores.tmp.npz").replace(out / "scores.npz")  # last: its presence marks the fold done
    return info


def _load_scores(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise SpecError(f"{path}: not a readable fold score file ({exc}); delete it to run the fold again") from None


def _fold_training(fold_dir: Path, run: Mapping[str, Any] | None, lrs: Sequence[float]) -> dict:
    """Each student's training in a fold, from its log: the last epoch's training fit and the
    epoch its inner split kept (the trained-on data's fit tells under- from over-fitting)."""
    out: dict[str, Any] = {}
    for kind in ("operator", "recurrent"):
        chosen = (run or {}).get("chosen_lr", {}).get(kind)
        if len(lrs) > 1 and chosen not in lrs:  # no record of the kept rate: no training to report
            continue
        d = fold_dir if len(lrs) == 1 else fold_dir / f"lr_{list(lrs).index(chosen)}"
        try:
            with open(d / f"train_log_{kind}.csv", newline="") as fh:
                rows = list(csv.DictReader(fh))
            best = min(rows, key=lambda r: float(r["val_loss"]))
        except (OSError, ValueError, KeyError):
            continue
        out[kind] = {"train_fit_last": float(rows[-1]["train_fit"]), "epochs": len(rows),
                     "best_epoch": int(best["epoch"]), "inner_val_fit": float(best["val_fit"])}
    return out


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def summarise_scores(scores: Sequence[Mapping[str, np.ndarray]], *, n_boot: int = 2000, seed: int = 0) -> dict:
    """Pool the folds' test scores: each predictor's fit and each student against `AGAINST`."""
    cat = {k: np.concatenate([np.asarray(s[k]) for s in scores]) for k in scores[0]}
    w = cat["weight"]
    out: dict[str, Any] = {"n_test_windows": int(len(w)), "n_test_groups": int(len(set(cat["group"].tolist()))),
                           "n_test_scenes": int(len(set(cat["scene"].tolist())))}
    kinds = sorted({k.split("/")[0] for k in cat if "/" in k})
    def mean(sc: Mapping[str, np.ndarray], key: str) -> float:  # the windows' weighted mean
        return float((np.asarray(sc[key]) * sc["weight"]).sum() / np.sum(sc["weight"]))

    for kind in kinds:
        fits = {name: mean(cat, f"{kind}/{name}") for name in (kind,) + PREDICTORS}
        per_fold = [{name: mean(s, f"{kind}/{name}") for name in (kind,) + PREDICTORS} for s in scores]
        paired = {}
        for against in AGAINST:
            paired[against] = {
                by: cluster_bootstrap(cat[f"{kind}/{kind}"], cat[f"{kind}/{against}"], cat[col], weights=w,
                                      n_boot=n_boot, seed=seed)
                for by, col in (("geometry_groups", "group"), ("scenes", "scene"))}
        by_group = {}
        for g in sorted(set(cat["group"].tolist())):  # a group's windows, for any subset of groups to be re-pooled
            sel = {k: v[cat["group"] == g] for k, v in cat.items()}
            by_group[g] = {name: mean(sel, f"{kind}/{name}") for name in (kind,) + PREDICTORS}
            by_group[g]["weight"] = float(np.sum(sel["weight"]))
        out[kind] = {"fit": fits, "per_fold": per_fold, "per_group": by_group, "paired": paired}
        cands = sorted(k.split("/")[1] for k in cat if k.startswith(f"{kind}/lr_"))
        if cands:  # each candidate's pooled test fit: a record, not a selection
            out[kind]["fit_per_lr"] = {c: mean(cat, f"{kind}/{c}") for c in cands}
    return out


def cross_validate(data: Sequence[str | Path], out: str | Path, *, folds: int = 5, seed: int = 2, width: int = 48,
                   epochs: int = 30, patience: int = 30, operator: bool = True, recurrent: bool = True,
                   weight_decay: float = 0.0, clearance_head: bool = False, lrs: Sequence[float] | None = None,
                   temporal_width: int | None = None, temporal_kernel: int | None = None,
                   workers: int = 1,
                   n_boot: int = 2000, command: str | None = None) -> dict:
    """Cross-validate the students over geometry groups; see the module docstring.

    Args:
        data: teacher dataset directories (`snakeop targets`).
        out: run directory: ``folds.json`` (the plan), ``fold_<i>/`` (each fold's
            `train_from_datasets` output and ``scores.npz``) and ``crossval.json``.
        folds: number of folds (each geometry group is a test group once).
        seed: the fold deal and every fold's training seed (its inner split, initialisation,
            batching); width, epochs, patience, weight_decay, clearance_head: the training
            settings of `train_from_datasets`, the same in every fold; temporal_width and
            temporal_kernel: the operator's temporal encoder (None: `OperatorConfig`'s).
        operator, recurrent: which students to cross-validate.
        lrs: Adam learning rates (default: `TrainConfig`'s one). With several, every fold
            trains each, and each student keeps the one whose inner validation fit is best:
            the choice is made inside the fold, so the pooled test fit is that of the whole
            procedure (nested selection); every candidate's test fit is recorded beside it.
        workers: folds trained at once (a local process pool; 1 runs inline).
        n_boot: bootstrap resamples of the summary's intervals.
        command: the command line to record in the summary.

    Returns:
        The summary written to ``out/crossval.json``.
    """
    if not (operator or recurrent):
        raise SpecError("nothing to cross-validate: operator and recurrent are both off")
    check_int("workers", workers, 1, 1024)
    check_int("n_boot", n_boot, 1, 10**6)
    lrs = [float(TrainConfig().lr)] if not lrs else [float(x) for x in lrs]
    for x in lrs:
        if not 0.0 < x <= 10.0:
            raise SpecError(f"learning rates must be in (0, 10], got {x:g}")
    data = [str(d) for d in data]
    for d in data:
        if not Path(d).is_dir():
            raise SpecError(f"{d} is not a dataset directory")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    spec = SnakeSpec()
    ds = load_training_set(data, spec, calibration_routine(spec, seed=seed))
    groups = np.asarray(ds.context[GEOMETRY_GROUP]).astype(str)
    counts = {g: int(n) for g, n in zip(*np.unique(groups, return_counts=True))}
    plan = {"data": data, "folds": assign_folds(counts, folds, seed=seed), "seed": seed, "width": width,
            "epochs": epochs, "patience": patience, "operator": operator, "recurrent": recurrent,
            "weight_decay": weight_decay, "clearance_head": clearance_head, "lrs": lrs, "group_labels": counts}
    d = OperatorConfig()
    temporal_width = d.temporal_width if temporal_width is None else int(temporal_width)
    temporal_kernel = d.temporal_kernel if temporal_kernel is None else int(temporal_kernel)
    if (temporal_width, temporal_kernel) != (d.temporal_width, d.temporal_kernel):  # the default's plan has no key
        plan["temporal"] = {"width": temporal_width, "kernel": temporal_kernel}
    plan_path = out / "folds.json"
    if plan_path.exists():
        try:
            old = json.loads(plan_path.read_text())
            old.setdefault("lrs", [float(TrainConfig().lr)])  # a plan written before the option: one default rate
        except (OSError, ValueError, AttributeError):
            raise SpecError(f"{plan_path} is not readable JSON: delete the run directory to start again") from None
        if old != json.loads(json.dumps(plan)):
            raise SpecError(f"{out} holds a cross-validation with another plan (folds.json differs): "
                            f"use another --out or delete it")
    else:
        write_json_atomic(plan_path, plan)
    tasks = [{"task_id": f"fold_{i}", "fold": i, "out": str(out / f"fold_{i}"), "test_groups": test, "data": data,
              "seed": seed, "width": width, "epochs": epochs, "patience": patience, "operator": operator,
              "recurrent": recurrent, "weight_decay": weight_decay, "clearance_head": clearance_head, "lrs": lrs,
              "temporal_width": temporal_width, "temporal_kernel": temporal_kernel}
             for i, test in enumerate(plan["folds"]) if not (out / f"fold_{i}" / "scores.npz").exists()]
    if tasks:
        with make_backend("local", workers=min(workers, len(tasks))) as backend:
            for _ in backend.map_unordered(_run_fold, tasks):
                pass
    scores = [_load_scores(out / f"fold_{i}" / "scores.npz") for i in range(folds)]
    summary = {"command": command, "code_version": code_version(), "packages": package_versions(),
               "plan": plan, "n_labels": int(len(ds)), "n_scenes": int(len(np.unique(ds.context["scene_id"])))}
    summary["fold_runs"] = [_read_json(out / f"fold_{i}" / "fold.json") for i in range(folds)]
    summary["fold_training"] = [_fold_training(out / f"fold_{i}", summary["fold_runs"][i], lrs) for i in range(folds)]
    summary |= summarise_scores(scores, n_boot=n_boot, seed=seed)
    for kind in ("operator", "recurrent"):
        last = [f[kind]["train_fit_last"] for f in summary["fold_training"] if kind in f]
        if kind in summary and last:
            summary[kind]["train_fit_last_mean"] = float(np.mean(last))
    write_json_atomic(out / "crossval.json", summary)
    return summary
