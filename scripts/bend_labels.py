"""Bend-teacher labels along privileged steering traversals, and where they depart from the rule.

    PYTHONPATH=src python scripts/bend_labels.py --out runs/bend_labels --scenes 24 --workers 2

Scenes: `steering_scenes` (seed 20261215, disjoint from every campaign) with elbows, one-arc
passages, S-bends and straight passages at κ 1.4-1.8. Along each traversal of the
nominal wave with the rule's bend (`steering_privileged`), the `BendTeacher` solves every
6 s: gain g of the bend x constant (ΔA, Δφ), scored in MuJoCo, checked on a longer
continuation against the rule (g = 1) and no bend. Writes one JSON per scene and
``summary.json`` (per fixture kind: the share of bend states whose optimal gain is the
rule's, the mean gain, and the check's mean progress of label, rule and no bend).
"""

from __future__ import annotations

import argparse
import json

from snakeop.experiments.bend_teacher import BendTeacherConfig, run_bend_teacher
from snakeop.experiments.steer_dagger import SceneMix, steering_scenes


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--scenes", type=int, default=24)
    ap.add_argument("--seed", type=int, default=20261215)
    ap.add_argument("--every", type=float, default=6.0, help="seconds between solves")
    ap.add_argument("--time-limit", type=float, default=45.0)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    mix = SceneMix(clearance=(1.4, 1.8), elbow=0.35, arc=0.25, s_bend=0.15)
    scenes = steering_scenes(args.scenes, args.seed, mix)
    summary = run_bend_teacher(args.out, scenes, config=BendTeacherConfig(), every_s=args.every,
                               time_limit_s=args.time_limit, workers=args.workers)
    print(json.dumps(summary["groups"], indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
