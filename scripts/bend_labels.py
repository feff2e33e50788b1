"""Bend-teacher labels along steering traversals, and where they depart from the rule.

    # the rule's traversals (privileged driver), as in docs/analysis/bend_labels.json:
    PYTHONPATH=src python scripts/bend_labels.py --out runs/bend_labels --scenes 24 --workers 2 \
        --grid-impedance 0
    # on-policy (DAgger): a steering student drives, its windows are recorded for training:
    PYTHONPATH=src python scripts/bend_labels.py --out runs/bend_dagger --scenes 40 --seed 20261217 \
        --every 3 --driver src/snakeop/assets/checkpoints/gano_w48_steer_dart --record --workers 2

Scenes: `steering_scenes` (the seed is disjoint from every campaign and check set) with
elbows, one-arc passages, S-bends and straight passages at κ 1.4-1.8. Along each
traversal the `BendTeacher` solves every ``--every`` seconds: gain g of the bend ×
constant (ΔA, Δφ, Δk), scored in MuJoCo, checked on a longer continuation against the
rule (g = 1) and no bend. Writes one JSON per scene (and with ``--record`` one .npz of
field windows and label fields) and ``summary.json`` (per fixture kind: the share of bend
states whose optimal gain is the rule's, the mean gain, the accepted share, and the
check's mean progress of label, rule and no bend).
"""

from __future__ import annotations

import argparse
import json
import sys

from snakeop.cli._common import traversal_arguments, traversal_scenes
from snakeop.core.errors import SpecError
from snakeop.experiments.bend_teacher import BendTeacherConfig, run_bend_teacher


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(x) for x in text.split(","))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    traversal_arguments(ap, scenes=24)
    ap.add_argument("--gains", type=_floats, default=BendTeacherConfig.gains, help="comma-separated bend gains")
    ap.add_argument("--grid-impedance", type=_floats, default=BendTeacherConfig.grid_impedance,
                    help="comma-separated Δk fractions of the bound")
    ap.add_argument("--record", action="store_true", help="record the driver's field windows and the label fields")
    args = ap.parse_args()
    try:
        if args.record and args.driver is None:
            raise SpecError("--record needs --driver (the checkpoint whose field windows are recorded)")
        cfg = BendTeacherConfig(gains=args.gains, grid_impedance=args.grid_impedance)
        summary = run_bend_teacher(args.out, traversal_scenes(args), config=cfg, every_s=args.every, warmup_s=args.warmup,
                                   time_limit_s=args.time_limit, workers=args.workers, driver=args.driver,
                                   record=args.driver if args.record else None)
    except (SpecError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(summary["groups"], indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
