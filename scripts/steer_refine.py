"""One more training pass over a steering run's rounds, with another base's corrections (and the clearance head).

    PYTHONPATH=src python scripts/steer_refine.py --rounds RUN/round0 RUN/round1 ... \\
        --base-operator CKPT --init-operator RUN/train3/operator --out DIR [--epochs 8] [--clearance-head]

The student's ΔA/Δφ/Δk are distilled from ``--base-operator`` on every recorded window, its
curvature channel b(s) keeps the privileged expert's labels and continues from
``--init-operator`` (a steering checkpoint of the same run), and ``--clearance-head`` adds
the operator's clearance head, trained on every window's scene clearance
(`snakeop.experiments.steer_dagger.refine_steering`). Writes ``DIR/operator`` and
``DIR/refine_summary.json``. Bad arguments get one line before any work.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from snakeop.cli._common import UserError, writable_dir
from snakeop.core.errors import SpecError
from snakeop.operator.checkpoint import CheckpointError


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", nargs="+", required=True, help="the run's round directories (scene files)")
    ap.add_argument("--base-operator", required=True, help="the checkpoint whose ΔA/Δφ/Δk are distilled")
    ap.add_argument("--init-operator", required=True, help="the steering checkpoint to continue from")
    ap.add_argument("--out", required=True)
    ap.add_argument("--epochs", type=int, default=8)
    ap.add_argument("--seed", type=int, default=20261219)
    ap.add_argument("--clearance-head", action="store_true")
    a = ap.parse_args(argv)
    try:
        for d in a.rounds:
            if not Path(d).is_dir() or not any(Path(d).glob("scene_*.npz")):
                raise UserError(f"--rounds {d}: not a round directory with scene files")
        for opt, path in (("--base-operator", a.base_operator), ("--init-operator", a.init_operator)):
            if not (Path(path) / "config.json").is_file():
                raise UserError(f"{opt} {path}: no checkpoint there")
        if a.epochs < 1:
            raise UserError(f"--epochs must be >= 1, got {a.epochs}")
        writable_dir(a.out, "--out")
        from snakeop.experiments.steer_dagger import refine_steering

        summary = refine_steering(a.rounds, a.out, base_operator=a.base_operator, init_operator=a.init_operator,
                                  epochs=a.epochs, seed=a.seed, clearance_head=a.clearance_head)
    except (UserError, SpecError, CheckpointError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
