"""Refine a steering student on a steering DAgger's rounds plus on-policy bend-teacher labels.

    PYTHONPATH=src python scripts/bend_train.py --out runs/bend_train \
        --steer-run runs/steer_dart --bend runs/bend_dagger \
        --init src/snakeop/assets/checkpoints/gano_w48_steer_dart \
        --base src/snakeop/assets/checkpoints/gano_w48_boundary --epochs 8 --bend-share 0.25

``--steer-run``: a `snakeop steer --corrections zero` run (its ``round*`` directories);
``--bend``: `scripts/bend_labels.py --driver ... --record` outputs. The bend labels carry
``--bend-share`` of the total sample weight; the rounds' ΔA/Δφ/Δk channels are unlabelled
(masked) unless ``--round-corrections zero`` (labelled 0) or ``straight_zero`` (0 where
the window's rule bend is nowhere above 1 mrad). Writes ``OUT/<kind>`` (the kind of ``--init``: operator or recurrent) and ``OUT/bend_train_<kind>.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from snakeop.core.errors import SpecError
from snakeop.experiments.bend_teacher import ROUND_CORRECTIONS, train_on_bend_labels


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--steer-run", required=True, help="a steering DAgger run directory (its round* folders)")
    ap.add_argument("--bend", required=True, nargs="+", help="bend-teacher label directories (recorded)")
    ap.add_argument("--init", required=True, help="the steering checkpoint to refine")
    ap.add_argument("--base", required=True, help="the plain operator the steering run distilled from")
    ap.add_argument("--epochs", type=int, default=8)
    ap.add_argument("--bend-share", type=float, default=0.25)
    ap.add_argument("--round-corrections", choices=ROUND_CORRECTIONS, default="unlabelled",
                    help="the rounds' ΔA/Δφ/Δk: masked out of the loss (default), labelled 0, or 0 where no bend")
    ap.add_argument("--seed", type=int, default=20261218)
    args = ap.parse_args()
    rounds = sorted(p for p in Path(args.steer_run).glob("round*") if p.is_dir())
    try:
        if not rounds:
            raise SpecError(f"no round* directories in {args.steer_run}")
        info = train_on_bend_labels(args.out, steer_rounds=rounds, bend_dirs=args.bend, init_from=args.init,
                                    base_operator=args.base, epochs=args.epochs, bend_share=args.bend_share,
                                    round_corrections=args.round_corrections, seed=args.seed)
    except (SpecError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(info, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
