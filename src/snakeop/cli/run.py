"""``snakeop run``: one traversal of one controller; writes its log, metadata and a GIF."""

from __future__ import annotations

import argparse
import json
import math

from snakeop.cli._common import UserError, load_gait_arg, scene_arguments, writable_dir
from snakeop.cli.scene import passage_argument, scene_from_args
from snakeop.control.loop import LoopConfig
from snakeop.control.registry import make_controller
from snakeop.experiments.runlog import run_and_save


def add_arguments(p: argparse.ArgumentParser) -> None:

    scene_arguments(p)
    passage_argument(p)
    p.add_argument("--controller", default="fixed", help="a registered controller name (see `snakeop evaluate`)")
    p.add_argument("--controller-kwargs", default=None,
                   help='JSON arguments of the controller, e.g. \'{"checkpoint": "runs/train/operator"}\'')
    p.add_argument("--gait", default=None,
                   help="gait TOML (amplitude_rad, omega_rad_s or frequency_hz, phase_lag_rad[, offsets_rad]): "
                        "the controller's nominal gait")
    p.add_argument("--out", default="runs/run", help="output directory")
    p.add_argument("--time-limit", type=float, default=LoopConfig().time_limit_s, help="trial time limit (s, > 0)")
    p.add_argument("--no-gif", action="store_true")


def run(args: argparse.Namespace) -> int:

    if not (math.isfinite(args.time_limit) and args.time_limit > 0):
        raise UserError(f"--time-limit must be a finite number of seconds > 0, got {args.time_limit!r}")
    config = LoopConfig(time_limit_s=args.time_limit)
    kw = {}
    if args.controller_kwargs:
        try:
            kw = json.loads(args.controller_kwargs)
        except json.JSONDecodeError as exc:
            raise UserError(f"--controller-kwargs is not valid JSON: {exc}") from None
        if not isinstance(kw, dict):
            raise UserError(f"--controller-kwargs must be a JSON object, got {args.controller_kwargs!r}")
    nominal = load_gait_arg(args.gait)
    if nominal is not None:
        kw["nominal"] = nominal
    out = writable_dir(args.out, "--out")  # before simulating: a bad --out costs nothing
    scene = scene_from_args(args)
    try:
        ctrl = make_controller(args.controller, scene.snake, **kw)
    except TypeError as exc:
        raise UserError(f"controller {args.controller!r}: {exc}") from None


    res = run_and_save(scene, ctrl, out, seed=args.seed, config=config, gif=not args.no_gif)
    print(json.dumps(res, indent=2))
    return 0
