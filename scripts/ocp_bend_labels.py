"""The curvature channel in the CasADi OCP: OCP, OCP + MuJoCo polish and the MuJoCo grid, per capture.

    # the rule drives (privileged), as in docs/analysis/ocp_bend.json:
    PYTHONPATH=src python scripts/ocp_bend_labels.py --out runs/ocp_bend --scenes 16 --workers 2
    # the same states, the OCP by single shooting, one annealing stage
    # (docs/analysis/ocp_bend_single_shooting.json):
    PYTHONPATH=src python scripts/ocp_bend_labels.py --out runs/ocp_bend_ss --scenes 16 --workers 2 \
        --method single_shooting --one-stage

Scenes: `steering_scenes` (seed disjoint from every campaign and check set; elbows,
one-arc passages, S-bends and straight passages at κ 1.4-1.8, the mix of
`scripts/bend_labels.py`). Along each traversal, every ``--every`` seconds, the same
captured state is labelled by the OCP with the curvature channel (`OCPConfig(bend=True)`:
the bend gain on the rule's bend with the ΔA/Δφ/Δk field), by its MuJoCo polish (a
line search from the rule to the OCP's proposal) and by the MuJoCo grid teacher
(`BendTeacher`), and each label is checked on the same 6 s continuation. Writes one JSON
per scene (resumable) and ``summary.json`` (`snakeop.experiments.ocp_bend`).
"""

from __future__ import annotations

import argparse
import json
import sys

from snakeop.cli._common import traversal_arguments, traversal_scenes
from snakeop.core.errors import SpecError
from snakeop.experiments.bend_teacher import BendTeacherConfig
from snakeop.experiments.ocp_bend import run_ocp_bend
from snakeop.mpc_baselines.ocp import OCPConfig
from snakeop.mpc_baselines.smooth_model import METHODS


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    traversal_arguments(ap, scenes=16)
    ap.add_argument("--gain-max", type=float, default=OCPConfig.gain_max, help="upper bound of the OCP's bend gain")
    ap.add_argument("--method", default=OCPConfig.method, choices=METHODS, help="the OCP's method")
    ap.add_argument("--one-stage", action="store_true",
                    help="only the sharp annealing stage (contact smoothing) of the OCP")
    args = ap.parse_args()
    try:
        ocp = OCPConfig(bend=True, gain_max=args.gain_max, method=args.method,
                        anneal=OCPConfig.anneal[-1:] if args.one_stage else OCPConfig.anneal)
        summary = run_ocp_bend(args.out, traversal_scenes(args), ocp=ocp, bend=BendTeacherConfig(),
                               every_s=args.every, warmup_s=args.warmup, time_limit_s=args.time_limit,
                               workers=args.workers, driver=args.driver)
    except (SpecError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(summary["stages"], indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
