"""Helpers shared by the subcommand modules (argument groups, output checks, progress).

Kept free of heavy imports: every subcommand imports this module.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["UserError", "scene_arguments", "scene_from", "backend_arguments", "csv", "floats", "listed",
           "progress_kind", "meter", "progress", "writable_dir", "writable_file", "load_gait_arg",
           "traversal_arguments", "traversal_scenes"]


class UserError(ValueError):
    """A bad argument or file: printed as one ``snakeop <cmd>: error:`` line, exit status 2."""


def scene_arguments(p: argparse.ArgumentParser) -> None:
    """The scene flags of ``scene`` and ``run``; defaults are `SceneParams`' own."""
    from snakeop.dynamics.scene import FIXTURES, SceneParams  # lazy: _common loads for --help

    d = SceneParams()
    p.add_argument("--fixture", default=d.fixture, help=" | ".join(FIXTURES))
    p.add_argument("--clearance", type=float, default=d.clearance,
                   help=f"clearance ratio κ = width / body diameter (> 1; default {d.clearance:g})")
    p.add_argument("--friction", type=float, default=d.friction, help=f"liner friction (> 0; default {d.friction:g})")
    p.add_argument("--length", type=float, default=d.length_m, help="centreline distance to the exit (m)")
    p.add_argument("--bend-radius", type=float, default=d.bend_radius_m, help="elbow centreline radius (m)")
    p.add_argument("--payload", type=float, default=d.payload_kg, help="payload mass (kg)")
    p.add_argument("--payload-link", type=int, default=d.payload_link)
    p.add_argument("--payload-offset", type=float, default=d.payload_offset_m, help="payload lateral offset (m)")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--spec", type=Path, default=None, help="SnakeSpec TOML/JSON file (default: built-in)")


def scene_from(args: argparse.Namespace):
    from snakeop.core.spec import SnakeSpec  # lazy: _common loads for --help
    from snakeop.dynamics.scene import SceneParams, build_scene  # lazy: _common loads for --help

    spec = SnakeSpec.load(args.spec) if args.spec else SnakeSpec()
    params = SceneParams(fixture=args.fixture, clearance=args.clearance, friction=args.friction,
                         length_m=args.length, bend_radius_m=args.bend_radius, payload_kg=args.payload,
                         payload_link=args.payload_link, payload_offset_m=args.payload_offset, seed=args.seed)
    return build_scene(params, spec)


def load_gait_arg(path: str | Path | None):
    """``--gait FILE`` as a `SerpenoidParams` (None when not given)."""
    if path is None:
        return None
    from snakeop.serpenoid.gait_file import load_gait  # lazy: _common loads for --help

    return load_gait(path)


def backend_arguments(p: argparse.ArgumentParser, *, workers_default: int | None = None) -> None:
    from snakeop.experiments.parallel import BACKENDS  # lazy: _common loads for --help

    p.add_argument("--workers", type=int, default=workers_default,
                   help="processes (local; 1 runs inline) or tasks in flight (ray); default: "
                        + ("all CPUs" if workers_default is None else str(workers_default)))
    p.add_argument("--backend", default="local", choices=BACKENDS)
    p.add_argument("--address", default=None, help="Ray cluster address, host:port (ray only)")
    p.add_argument("--no-progress", action="store_true", help="no progress meter")


def csv(text: str | None) -> list[str] | None:
    if text is None:
        return None
    return [x.strip() for x in text.split(",") if x.strip()]


def floats(name: str, text: str | None) -> list[float] | None:
    items = csv(text)
    if items is None:
        return None
    try:
        return [float(x) for x in items]
    except ValueError:
        raise UserError(f"--{name} must be comma-separated numbers, got {text!r}") from None


def listed(text: str, flag: str, conv: Callable[[str], Any] = str) -> list:
    """A non-empty comma-separated list of ``flag``'s values, each converted by ``conv``.

    Raises:
        UserError: a value does not convert, or no value is given.
    """
    try:
        vals = [conv(v.strip()) for v in text.split(",") if v.strip()]
    except ValueError:
        raise UserError(f"{flag} must be a comma-separated list, got {text!r}") from None
    if not vals:
        raise UserError(f"{flag} is empty")
    return vals


def progress_kind(args: argparse.Namespace) -> str | None:
    """tqdm on a terminal, a text line with ETA otherwise, nothing with --no-progress."""
    if getattr(args, "no_progress", False):
        return None
    return "tqdm" if sys.stderr.isatty() else "text"


def meter(kind: str | None, desc: str) -> Any:
    """A fresh `snakeop.experiments.parallel` progress argument of a kind (None, "tqdm", "text")."""
    if kind == "text":
        from snakeop.experiments.parallel import TextProgress  # lazy: _common loads for --help

        return TextProgress(desc=desc, min_interval_s=5.0)
    if kind not in (None, "tqdm"):
        raise UserError(f"progress must be None, 'tqdm' or 'text', got {kind!r}")
    return kind


def progress(args: argparse.Namespace, desc: str) -> Any:
    return meter(progress_kind(args), desc)


def check_temporal(args: argparse.Namespace) -> None:
    """``--temporal-width`` (≥ 1) and ``--temporal-kernel`` (≥ 2), before any work."""
    if not 1 <= args.temporal_width <= 1024:
        raise UserError(f"--temporal-width must be a whole number in [1, 1024], got {args.temporal_width}")
    if not 2 <= args.temporal_kernel <= 64:
        raise UserError(f"--temporal-kernel must be a whole number in [2, 64], got {args.temporal_kernel}")


def writable_dir(path: str | Path, flag: str) -> Path:
    """Create ``path`` as a directory (with parents) and prove a file can be written in it.

    Called before any simulation, so a bad ``--out`` costs nothing.

    Raises:
        UserError: ``path`` (or a parent) is a file, or the place is not writable.
    """
    path = Path(path)
    for p in (path, *path.parents):
        if p.exists():
            if not p.is_dir():
                what = "is a file" if p == path else f"lies below the file {p}"
                raise UserError(f"{flag} {path} {what}: give a directory")
            break
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        raise UserError(f"{flag} {path} is not writable: {exc.strerror or exc}") from None
    return path


def checkpoint_candidate(text: str, flag: str = "--candidate") -> tuple[str, str, str]:
    """``NAME=FACTORY:CHECKPOINT`` → (name, factory, checkpoint directory), checked.

    A registered controller factory that takes a ``checkpoint`` (``gano``, ``recurrent``,
    ...) given another checkpoint directory, run under its own name: a training
    experiment measured in closed loop before (or without) shipping it.

    Raises:
        UserError: the text is not of that form, the factory is not registered, or the
            directory holds no checkpoint.
    """
    from snakeop.control.registry import REGISTRY  # lazy: _common loads for --help

    name, sep, rest = text.partition("=")
    factory, sep2, ckpt = rest.partition(":")
    if not (sep and sep2 and name and factory and ckpt):
        raise UserError(f"{flag} {text!r} must read NAME=FACTORY:CHECKPOINT")
    if factory not in REGISTRY:
        raise UserError(f"{flag} {text!r}: {factory!r} is not a registered controller")
    if not (Path(ckpt) / "config.json").is_file():
        raise UserError(f"{flag} {text!r}: no checkpoint at {ckpt}")
    return name, factory, ckpt


def writable_file(path: str | Path, flag: str, *, create: bool = True) -> Path:
    """Check that the file ``path`` can be written (the file is not created; its folder is,
    unless ``create`` is False, when the folder must already exist and be writable)."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{flag} {path} is a directory: give a file name")
    folder = path.parent if str(path.parent) else Path(".")
    if not create:
        if not (folder.is_dir() and os.access(folder, os.W_OK)):
            raise UserError(f"{flag} {path}: its folder does not exist or is not writable")
    else:
        writable_dir(folder, flag)
    if path.exists() and not os.access(path, os.W_OK):
        raise UserError(f"{flag} {path} is not writable")
    return path


def traversal_arguments(p: argparse.ArgumentParser, *, scenes: int) -> None:
    """The flags of a script that labels steering traversals: where, which scenes, how often, who drives."""
    p.add_argument("--out", required=True)
    p.add_argument("--scenes", type=int, default=scenes)
    p.add_argument("--seed", type=int, default=20261215)
    p.add_argument("--every", type=float, default=6.0, help="seconds between solves")
    p.add_argument("--warmup", type=float, default=3.0, help="seconds before the first solve")
    p.add_argument("--time-limit", type=float, default=45.0)
    p.add_argument("--elbow", type=float, default=0.35, help="share of elbows in the scene mix")
    p.add_argument("--driver", default=None, help="a steering checkpoint that drives (default: the rule)")
    p.add_argument("--workers", type=int, default=2)


def traversal_scenes(args: argparse.Namespace) -> list:
    """The scenes `traversal_arguments` name: `steering_scenes` with ``--elbow`` elbows, 25 % arcs,
    15 % S-bends, κ 1.4-1.8 (`UserError` for fewer than one scene or worker)."""
    # imported here: the steering module pulls in torch, which the other commands need not load
    from snakeop.experiments.steer_dagger import SceneMix, steering_scenes  # noqa: PLC0415

    if args.scenes < 1 or args.workers < 1:
        raise UserError("--scenes and --workers must be at least 1")
    return steering_scenes(args.scenes, args.seed, SceneMix(clearance=(1.4, 1.8), elbow=args.elbow, arc=0.25,
                                                            s_bend=0.15))
