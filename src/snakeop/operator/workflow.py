"""From teacher datasets to shipped checkpoints: the training workflow as one function.

    train_from_datasets(["data/targets"], "data/train", width=48, recurrent=True)

Writes ``OUT/operator/`` (safetensors + config.json + calibration.json), optionally
``OUT/recurrent/``, the CSV training logs and ``OUT/train_summary.json``. Validation
holds out whole passage geometries (fixture × clearance band), never a random split.
The output scaling of both networks is the one `CorrectionBounds`.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from snakeop.core.bounds import CorrectionBounds
from snakeop.core.errors import SpecError
from snakeop.core.spec import SnakeSpec
from snakeop.operator.dataset import DatasetReader
from snakeop.control.nominal import shipped_nominal
from snakeop.operator.from_targets import (GEOMETRY_GROUP, calibration_routine, envelope_labels, lag_labels,
                                          load_training_set)
from snakeop.operator.checkpoint import load_checkpoint
from snakeop.operator.model import OperatorConfig, dilations_for_window
from snakeop.operator.policies import ABLATIONS, AMPLITUDE_COORDINATES, PHASE_COORDINATES, ablation_channels
from snakeop.operator.recurrent import RecurrentConfig
from snakeop.operator.train import TrainConfig, train_operator, train_recurrent

__all__ = ["PATIENCE", "train_from_datasets"]

# early stopping of `train_from_datasets`: epochs without a validation improvement
PATIENCE = 8


def train_from_datasets(data: Sequence[str | Path], out: str | Path, *, spec: SnakeSpec | None = None,
                        width: int | None = None, epochs: int | None = None, seed: int = 0, recurrent: bool = False,
                        progress=None, batch_size: int | None = None, lambda_r: float | None = None,
                        weight_decay: float | None = None, bounds: CorrectionBounds | None = None,
                        min_scenes_per_group: int = 2, ablation: str = "none",
                        init_checkpoint: str | Path | None = None, lr: float | None = None,
                        operator: bool = True, fit_loss: str = "mse", regimes: int = 1,
                        patience: int | None = None, amplitude: str = "joint", phase: str = "joint",
                        clearance_head: bool = False, val_groups: Sequence[Any] = (),
                        exclude_groups: Sequence[str] = (), temporal_width: int | None = None,
                        temporal_kernel: int | None = None) -> dict:
    """Calibrate, load the datasets, train the operator (and optionally the GRU), save checkpoints.

    Args:
        data: dataset directories written by `snakeop.experiments.targets.generate_targets`.
        out: output directory (created).
        spec: the robot (default `SnakeSpec()`); the datasets must have been made with it.
        width, epochs, seed, batch_size, lambda_r, weight_decay: training settings; None takes the
            defaults of `OperatorConfig` and `TrainConfig`.
        recurrent: also train the recurrent baseline on the same data and budget.
        progress: None, ``"tqdm"`` or a callable (see `train_operator`).
        bounds: output scaling of both networks (default `CorrectionBounds()`).
        min_scenes_per_group: a held-out geometry group must hold this many scenes.
        ablation: train *without* these input channels (`ABLATIONS`: their values and validity
            masks are zero in every training window, as the deployed policy with the same
            ablation feeds them), the paper's ablation; the checkpoint records it.
        init_checkpoint: fine-tune: start the operator from this checkpoint (its width and
            window are used; ``width`` is ignored).
        lr: Adam learning rate (default `TrainConfig`'s).
        operator: train the operator (False with ``recurrent``: the recurrent baseline alone).
        fit_loss: the imitation penalty, "mse" (conditional mean) or "l1" (conditional
            median; see `TrainConfig.fit_loss`); the summary's ``val_mse`` compares either.
        regimes: candidate fields of both networks' regime heads (1: none;
            `snakeop.operator.regimes`); the summary adds each one's ``val_regime_agree``.
        patience: epochs without a validation improvement before stopping (default
            `PATIENCE`; ≥ ``epochs`` runs the whole learning-rate schedule). The model kept is
            the best validation epoch either way.
        amplitude: how the networks' amplitude output reads (`AMPLITUDE_COORDINATES`):
            ``joint`` (Eq. 3's ΔA) or ``envelope`` (the labels converted by `envelope_labels`
            around the shipped nominal, the gait every dataset here was collected around;
            the checkpoint records it and the deployed policy converts back around the
            nominal it runs with). Validation fits are in the coordinates trained on.
        phase: how the networks' phase output reads (`PHASE_COORDINATES`): ``joint`` (Eq.
            3's Δφ) or ``lag`` (the local phase-lag field, the labels converted by
            `lag_labels` after any amplitude conversion, which reads Eq. 3's Δφ; the
            checkpoint records it and the deployed policy reads Δφ back).
        clearance_head: give the operator the clearance head (`snakeop.operator.model`),
            trained on the scene clearance of every stored window (`load_training_set`'s
            ``every_window``: the windows that are not training pairs carry no imitation
            weight); the recurrent baseline trains on the training pairs alone, as without it.
        val_groups: the held-out geometry groups (empty: drawn with the seed), e.g. another
            checkpoint's, for a comparison on the same validation windows.
        temporal_width, temporal_kernel: the operator's temporal encoder (features per body
            point, causal kernel size; None: `OperatorConfig`'s). The dilations double until
            the receptive field spans the window, so a larger kernel needs fewer layers.
        exclude_groups: geometry groups left out of the data altogether: neither trained on
            nor used for the validation split or the trivial predictors (a cross-validation
            fold's test groups, `snakeop.experiments.crossval`); the summary and the
            checkpoint record them, and ``n_labels`` and ``n_scenes`` count what is left.

    The summary holds, beside each model's validation fit, the trivial predictors (zero,
    constant training mean, nearest-κ training scene) on the same validation windows.

    Returns:
        The summary also written to ``out/train_summary.json`` (paths relative to ``out``).
    """
    if amplitude not in AMPLITUDE_COORDINATES:
        raise SpecError(f"amplitude={amplitude!r}: valid amplitude coordinates are {', '.join(AMPLITUDE_COORDINATES)}")
    if phase not in PHASE_COORDINATES:
        raise SpecError(f"phase={phase!r}: valid phase coordinates are {', '.join(PHASE_COORDINATES)}")
    d = TrainConfig()
    width = OperatorConfig().width if width is None else width
    epochs = d.epochs if epochs is None else epochs
    batch_size = d.batch_size if batch_size is None else batch_size
    lambda_r = d.lambda_r if lambda_r is None else lambda_r
    weight_decay = d.weight_decay if weight_decay is None else weight_decay
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    spec = spec or SnakeSpec()
    b = bounds or CorrectionBounds()
    cal = calibration_routine(spec, seed=seed)
    cal.save(out / "calibration.json")
    if ablation not in ABLATIONS:
        raise SpecError(f"unknown ablation {ablation!r}: valid ablations are {', '.join(ABLATIONS)}")
    ds = load_training_set([str(d) for d in data], spec, cal, every_window=clearance_head)
    if exclude_groups:
        ds = _without_groups(ds, exclude_groups)
    drop = ablation_channels(ablation)
    if drop:
        ds.X[:, list(drop)] = 0.0
    pairs = np.ones(len(ds), dtype=bool) if ds.weights is None else ds.weights > 0
    data_info = {"datasets": [f"{Path(d).parent.name}/{Path(d).name}" for d in data], "n_labels": int(pairs.sum()),
                 "n_scenes": int(len(np.unique(ds.context["scene_id"][pairs]))), "n_windows": _n_windows(data),
                 "ablation": ablation}
    if exclude_groups:
        data_info["excluded_groups"] = sorted(str(g) for g in exclude_groups)
    scaling = dict(max_delta_amplitude_rad=b.amp_rad, max_delta_phase_rad=b.phase_rad,
                   max_delta_impedance=b.impedance)
    groups = np.unique(ds.context[GEOMETRY_GROUP])
    tc = TrainConfig(epochs=epochs, batch_size=batch_size, lr=d.lr if lr is None else lr, split_by=(GEOMETRY_GROUP,),
                     val_fraction=0.25, patience=PATIENCE if patience is None else patience, lambda_r=lambda_r,
                     weight_decay=weight_decay, min_scenes_per_group=min_scenes_per_group, fit_loss=fit_loss,
                     val_groups=tuple(val_groups))
    data_info["fit_loss"] = fit_loss
    if clearance_head:
        data_info["clearance_head"] = {"n_windows": int(len(ds)), "n_training_pairs": int(pairs.sum()),
                                       "n_scenes": int(len(np.unique(ds.context["scene_id"])))}
    if amplitude != "joint":
        nom = shipped_nominal()
        ds.U, n_clipped = envelope_labels(ds.U, b, amplitude_rad=nom.amplitude_rad, phase_lag_rad=nom.phase_lag_rad)
        data_info |= {"amplitude": amplitude, "n_amplitude_clipped": n_clipped,
                      "nominal": {"amplitude_rad": nom.amplitude_rad, "phase_lag_rad": nom.phase_lag_rad}}
    if phase != "joint":
        ds.U, n_clipped = lag_labels(ds.U, b, n_joints=spec.n_joints)
        data_info |= {"phase": phase, "n_phase_clipped": n_clipped}
    if regimes != 1:
        data_info["regimes"] = int(regimes)
    summary = {"n_samples": int(pairs.sum()), "n_geometry_groups": int(len(groups)),
               "datasets": [Path(d).name for d in data], "data": data_info}
    # the networks see the datasets' whole raw window; beyond the default 20 ticks the
    # temporal encoder's dilations grow so that its receptive field spans the window
    window = int(ds.X.shape[-1])
    dcfg = OperatorConfig()
    tw = dcfg.temporal_width if temporal_width is None else temporal_width
    tk = dcfg.temporal_kernel if temporal_kernel is None else temporal_kernel
    if tk == dcfg.temporal_kernel and window <= dcfg.window:
        dil = dcfg.temporal_dilations
    else:
        dil = dilations_for_window(window, tk)
    summary["window_ticks"] = window
    if init_checkpoint is None:
        ocfg = OperatorConfig(width=width, window=window, temporal_dilations=dil, temporal_width=tw,
                              temporal_kernel=tk, regimes=regimes,
                              clearance_head=clearance_head, **scaling)
    else:  # fine-tuning keeps the checkpoint's architecture (adding the clearance head if asked)
        ocfg = load_checkpoint(init_checkpoint, spec=spec, expect_kind="operator").config
        if clearance_head:
            ocfg = dataclasses.replace(ocfg, clearance_head=True)
        data_info["init_checkpoint"] = Path(init_checkpoint).name
    if not (operator or recurrent):
        raise SpecError("nothing to train: operator=False needs recurrent=True")
    if operator:
        res = train_operator(ds, ocfg, seed=seed, out_dir=out, train=tc, spec=spec, data_info=data_info,
                             init_from=init_checkpoint, progress=progress)
        shutil.copy(out / "calibration.json", res.checkpoint_dir / "calibration.json")
        summary["operator"] = {"checkpoint": _rel(res.checkpoint_dir, out), "best_epoch": res.best_epoch,
                               "best_val": res.best_val, "val_groups": [str(g) for g in res.val_groups],
                               "val_fit": res.history[res.best_epoch - 1]["val_fit"],
                               "val_mse": res.history[res.best_epoch - 1]["val_mse"],
                               "val_baselines": res.val_baselines}
        if regimes > 1:
            summary["operator"]["val_regime_agree"] = res.history[res.best_epoch - 1]["val_regime_agree"]
        if ocfg.clearance_head:
            best = res.history[res.best_epoch - 1]
            summary["operator"]["val_clearance_pinball"] = best["val_clearance_pinball"]
            summary["operator"]["val_clearance_mae"] = best["val_clearance_mae"]
    if recurrent:
        if not pairs.all():  # the baseline trains on the training pairs, as without the clearance head
            ds = ds.subset(np.flatnonzero(pairs))
            ds.weights, ds.channel_mask = None, None
        rr = train_recurrent(ds, RecurrentConfig(window=window, regimes=regimes, **scaling), seed=seed, out_dir=out,
                             train=tc, spec=spec, data_info=data_info, progress=progress)
        shutil.copy(out / "calibration.json", rr.checkpoint_dir / "calibration.json")
        summary["recurrent"] = {"checkpoint": _rel(rr.checkpoint_dir, out), "best_epoch": rr.best_epoch,
                                "best_val": rr.best_val, "val_fit": rr.history[rr.best_epoch - 1]["val_fit"],
                                "val_mse": rr.history[rr.best_epoch - 1]["val_mse"],
                                "val_baselines": rr.val_baselines}
        if regimes > 1:
            summary["recurrent"]["val_regime_agree"] = rr.history[rr.best_epoch - 1]["val_regime_agree"]
    (out / "train_summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _without_groups(ds, exclude: Sequence[str]):
    """``ds`` without the samples of the geometry groups ``exclude`` (each must occur)."""
    have = ds.context[GEOMETRY_GROUP]
    unknown = sorted(set(map(str, exclude)) - set(have.tolist()))
    if unknown:
        raise SpecError(f"exclude_groups {unknown} do not occur in the data (groups: {sorted(set(have.tolist()))})")
    keep = ~np.isin(have, [str(g) for g in exclude])
    if not keep.any():
        raise SpecError("exclude_groups leave no sample to train on")
    return ds.subset(np.flatnonzero(keep))


def _n_windows(data: Sequence[str | Path]) -> int:
    """Every stored window of the datasets (label-executing ones included): the unit labels are not."""
    return int(sum(DatasetReader(str(d)).n_samples for d in data))


def _rel(path: Path, root: Path) -> str:
    try:
        return str(Path(path).resolve().relative_to(root.resolve()))
    except ValueError:
        return Path(path).name
