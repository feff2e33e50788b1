"""The `snakeop` command line: scenes, single traversals, benchmarks, and the pipeline.

Every subcommand validates its arguments through the same dataclasses the Python API
uses (`SceneParams`, `SnakeSpec`, ...), so a bad value gets the same clear error.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.core.spec import SnakeSpec
from snakeop.dynamics.render import save_scene_png, save_traversal_gif
from snakeop.control.fixed import OpenLoopSerpenoid
from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.dynamics.rig import Rig
from snakeop.control.loop import LoopConfig
from snakeop.control.registry import make_controller
from snakeop.experiments.runlog import run_and_save
from snakeop.experiments.bench import bench_sim
from snakeop.core.spec import SpecError

__all__ = ["main"]


def _scene_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--fixture", default="straight", help="straight | elbow | rubble | tray")
    p.add_argument("--clearance", type=float, default=1.4, help="clearance ratio κ = width / body diameter (> 1)")
    p.add_argument("--friction", type=float, default=0.45, help="liner friction coefficient (> 0)")
    p.add_argument("--length", type=float, default=1.0, help="centreline distance to the exit (m)")
    p.add_argument("--bend-radius", type=float, default=0.5, help="elbow centreline radius (m)")
    p.add_argument("--payload", type=float, default=0.0, help="payload mass (kg)")
    p.add_argument("--payload-link", type=int, default=8)
    p.add_argument("--payload-offset", type=float, default=0.0, help="payload lateral offset (m)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--spec", type=Path, default=None, help="SnakeSpec TOML/JSON file (default: built-in)")


def _scene_from(args):

    spec = SnakeSpec.load(args.spec) if args.spec else SnakeSpec()
    params = SceneParams(fixture=args.fixture, clearance=args.clearance, friction=args.friction,
                         length_m=args.length, bend_radius_m=args.bend_radius, payload_kg=args.payload,
                         payload_link=args.payload_link, payload_offset_m=args.payload_offset, seed=args.seed)
    return build_scene(params, spec)


def cmd_scene(args) -> int:

    scene = _scene_from(args)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(scene.xml)
    print(f"wrote {out} (MJCF, {len(scene.xml)} bytes; width {scene.width_m * 1000:.1f} mm)")
    if args.png:
        print(f"wrote {save_scene_png(scene, args.png)}")
    if args.gif:

        tr = run_traversal(Rig(scene, seed=args.seed), OpenLoopSerpenoid(),
                           config=LoopConfig(time_limit_s=args.duration, jam_window_s=args.duration + 1))
        print(f"wrote {save_traversal_gif(scene, tr.log['link_pose'], args.gif, t=tr.log['t'])} "
              f"(nominal gait, {tr.log['t'][-1]:.1f} s, progress {tr.log['head_s'][-1]:+.3f} m)")
    return 0


def cmd_run(args) -> int:

    scene = _scene_from(args)
    ctrl = make_controller(args.controller, scene.snake)
    res = run_and_save(scene, ctrl, Path(args.out), seed=args.seed,
                       config=LoopConfig(time_limit_s=args.time_limit), gif=not args.no_gif)
    print(json.dumps(res, indent=2))
    return 0


def cmd_bench(args) -> int:
    if args.what == "sim":

        res = bench_sim(duration_s=args.duration)
    else:  # pragma: no cover - argparse restricts choices
        raise SystemExit(f"unknown benchmark {args.what}")
    print(json.dumps(res, indent=None if args.json else 2))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="snakeop", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)

    p = sub.add_parser("scene", help="write a scene's MJCF, a top-down PNG, and optionally a GIF of the nominal gait")
    _scene_args(p)
    p.add_argument("--out", default="scene.xml")
    p.add_argument("--png", default=None)
    p.add_argument("--gif", default=None)
    p.add_argument("--duration", type=float, default=10.0, help="GIF rollout duration (s)")
    p.set_defaults(fn=cmd_scene)

    p = sub.add_parser("run", help="run one traversal and write its log and a GIF")
    _scene_args(p)
    p.add_argument("--controller", default="fixed")
    p.add_argument("--out", default="runs/run")
    p.add_argument("--time-limit", type=float, default=60.0)
    p.add_argument("--no-gif", action="store_true")
    p.set_defaults(fn=cmd_run)

    p = sub.add_parser("bench", help="benchmarks (print JSON)")
    p.add_argument("what", choices=["sim"])
    p.add_argument("--json", action="store_true", help="one-line JSON")
    p.add_argument("--duration", type=float, default=20.0)
    p.set_defaults(fn=cmd_bench)

    _extend(sub)
    args = ap.parse_args(argv)

    try:
        return int(args.fn(args) or 0)
    except SpecError as exc:
        print(f"snakeop: error: {exc}", file=sys.stderr)
        return 2


def _extend(sub) -> None:
    """Subcommands of the later pipeline stages (targets, train, evaluate, report, demo)."""
    import importlib

    for mod in ("snakeop.cli.pipeline", "snakeop.cli.learning"):
        try:
            m = importlib.import_module(mod)
        except ImportError as exc:
            if exc.name != mod:  # a real import error inside the module: surface it
                raise
            continue
        m.register(sub)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
