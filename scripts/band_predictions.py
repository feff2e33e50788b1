"""What students predict on the labelled windows, per clearance band, against the labels.

    PYTHONPATH=src python scripts/band_predictions.py --data DIR [DIR ...] \
        --checkpoint CKPT [CKPT ...] [--out FILE]

Over the accepted fresh labels of the datasets (elbows left out: their labels follow the
bend as much as κ), per κ band: the labels' mean ΔA and Δφ (means over the body: the
operator's grid, the recurrent network's joints), the share of
labels asking for a longer wave (body-mean Δφ > 0.05 rad), and each checkpoint's mean
prediction and share on the same windows. A checkpoint in envelope coordinates is
compared with the labels converted the way it was trained (`envelope_labels`). These are
training windows as much as validation ones: the table says how a network tells the κ
bands apart on its own data, not how it generalises. Prints one JSON object (written
with ``--out``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from snakeop.core.errors import SpecError
from snakeop.core.provenance import code_version, write_json_atomic
from snakeop.core.spec import SnakeSpec
from snakeop.operator.checkpoint import CheckpointError, load_checkpoint
from snakeop.operator.fields import Calibration
from snakeop.operator.from_targets import envelope_labels, load_training_set

BANDS = ((1.05, 1.3), (1.3, 1.38), (1.38, 1.45), (1.45, 1.55), (1.55, 1.7), (1.7, 1.85))
LONGER_RAD = 0.05  # a body-mean Δφ above this asks for a longer wave


def _band_rows(U: np.ndarray, P: np.ndarray | None, kappa: np.ndarray) -> list[dict]:
    rows = []
    for lo, hi in BANDS:
        m = (kappa >= lo) & (kappa < hi)
        if not m.any():
            continue
        row = {"kappa": [lo, hi], "n": int(m.sum()), "label_dA": float(U[m, 0].mean()),
               "label_dphi": float(U[m, 1].mean()),
               "label_longer_share": float(np.mean(U[m, 1].mean(axis=-1) > LONGER_RAD))}
        if P is not None:
            row |= {"pred_dA": float(P[m, 0].mean()), "pred_dphi": float(P[m, 1].mean()),
                    "pred_longer_share": float(np.mean(P[m, 1].mean(axis=-1) > LONGER_RAD))}
        rows.append(row)
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", nargs="+", required=True, help="dataset directories from `snakeop targets`")
    ap.add_argument("--checkpoint", nargs="+", required=True, help="operator or recurrent checkpoint directories")
    ap.add_argument("--out", help="JSON file (its folder must exist)")
    args = ap.parse_args(argv)
    if args.out and not Path(args.out).resolve().parent.is_dir():
        print(f"error: --out {args.out}: its folder does not exist", file=sys.stderr)
        return 2
    spec = SnakeSpec()
    try:
        cks = {c: load_checkpoint(c, spec=spec) for c in args.checkpoint}
        for d in args.data:
            if not Path(d).is_dir():
                raise SpecError(f"--data {d} is not a dataset directory")
        cal_path = Path(args.checkpoint[0]) / "calibration.json"
        cal = Calibration.load(cal_path) if cal_path.exists() else Calibration.default(spec)
        ds = load_training_set(list(args.data), spec, cal)
    except (SpecError, CheckpointError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    keep = np.flatnonzero(np.asarray(ds.context["fixture_id"]) != "elbow")
    X = torch.from_numpy(ds.X[keep])
    U = np.asarray(ds.U[keep, :3], np.float64)
    kappa = np.asarray(ds.context["clearance"], float)[keep]
    out: dict = {"datasets": [Path(d).name for d in args.data], "n_windows": int(len(keep)),
                 "labels": _band_rows(U, None, kappa), "checkpoints": {}, "code_version": code_version()}
    for path, ck in cks.items():
        data = ck.meta.get("extra", {}).get("data", {})
        target = U
        if data.get("amplitude", "joint") == "envelope":
            nom = data["nominal"]
            target, _ = envelope_labels(U, ck.config.correction_bounds(), amplitude_rad=nom["amplitude_rad"],
                                        phase_lag_rad=nom["phase_lag_rad"])  # as it was trained
        with torch.no_grad():
            P = np.concatenate([ck.model(X[i:i + 512]).numpy()[:, :3] for i in range(0, len(X), 512)])
        out["checkpoints"][Path(path).name] = {"amplitude": data.get("amplitude", "joint"),
                                               "bands": _band_rows(target, P, kappa)}
    if args.out:
        write_json_atomic(args.out, out)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
