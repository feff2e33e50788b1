"""``snakeop scene``: a scene's MJCF, a top-down PNG and optionally a GIF of the nominal gait."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from snakeop.cli._common import UserError, scene_arguments, scene_from, writable_file
from snakeop.control.fixed import OpenLoopSerpenoid
from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.core.spec import SnakeSpec
from snakeop.dynamics.passage import load_passage
from snakeop.dynamics.render import save_scene_png, save_traversal_gif
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene

# flags a passage file sets itself: giving one with --passage is an error, not a silent no-op
_PASSAGE_SETS = (("--fixture", "fixture", "fixture"), ("--clearance", "clearance", "clearance"),
                 ("--friction", "friction", "friction"), ("--length", "length", "length_m"),
                 ("--bend-radius", "bend_radius", "bend_radius_m"), ("--payload", "payload", "payload_kg"),
                 ("--payload-link", "payload_link", "payload_link"),
                 ("--payload-offset", "payload_offset", "payload_offset_m"))

# the GIF rollout is a preview, not a trial: shorter than a trial's `LoopConfig().time_limit_s`
GIF_DURATION_S = 10.0


def passage_argument(p: argparse.ArgumentParser) -> None:
    """``--passage FILE`` (for ``scene`` and ``run``), beside `scene_arguments`."""
    p.add_argument("--passage", type=Path, default=None, metavar="FILE",
                   help="passage TOML (pieces, clearance, wall, friction; see snakeop.dynamics.passage) "
                        "instead of --fixture and its flags")


def scene_from_args(args: argparse.Namespace):
    """The scene of ``--passage FILE`` (with ``--spec``), else of the fixture flags."""
    if getattr(args, "passage", None) is None:
        return scene_from(args)
    d = SceneParams()
    given = [flag for flag, dest, field in _PASSAGE_SETS if getattr(args, dest) != getattr(d, field)]
    if given:
        raise UserError(f"{', '.join(given)} cannot be combined with --passage: the passage file sets the scene "
                        "(payload_kg, payload_link, payload_offset_m and seed are keys of the file)")
    spec = SnakeSpec.load(args.spec) if args.spec else SnakeSpec()
    return build_scene(load_passage(args.passage), spec)


def add_arguments(p: argparse.ArgumentParser) -> None:
    scene_arguments(p)
    passage_argument(p)
    p.add_argument("--out", default="scene.xml", help="MJCF file to write")
    p.add_argument("--png", default=None, help="top-down PNG to write")
    p.add_argument("--gif", default=None, help="GIF of the nominal gait to write")
    p.add_argument("--duration", type=float, default=GIF_DURATION_S, help="GIF rollout duration (s, > 0)")


def run(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.duration) and args.duration > 0):
        raise UserError(f"--duration must be a finite number of seconds > 0, got {args.duration!r}")
    loop = LoopConfig(time_limit_s=args.duration, jam_window_s=args.duration + 1)
    out = writable_file(args.out, "--out")
    png = writable_file(args.png, "--png") if args.png else None
    gif = writable_file(args.gif, "--gif") if args.gif else None
    scene = scene_from_args(args)
    out.write_text(scene.xml)
    print(f"wrote {out} (MJCF, {len(scene.xml)} bytes; width {scene.width_m * 1000:.1f} mm)")
    if png:
        print(f"wrote {save_scene_png(scene, png)}")
    if gif:
        tr = run_traversal(Rig(scene, seed=args.seed), OpenLoopSerpenoid(), config=loop)
        print(f"wrote {save_traversal_gif(scene, tr.log['link_pose'], Path(gif), t=tr.log['t'])} "
              f"(nominal gait, {tr.log['t'][-1]:.1f} s, progress {tr.log['head_s'][-1]:+.3f} m)")
    return 0
