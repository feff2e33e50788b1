"""``snakeop steer``: DAgger rounds for the curvature channel (privileged expert labels, student driving).

    snakeop steer --out runs/steer --rounds 2 --scenes 150,100 --workers 2

Round 0 lets the privileged centreline expert set b_0 over the base operator's ΔA/Δφ/Δk;
each later round lets the previous round's steering student drive. Every recorded window
is labelled with the expert's b(s) and the base student's own corrections
(`snakeop.experiments.steer_dagger`). Resumable: finished scenes and trained rounds are
kept in ``--out``. Prints the per-round summary as JSON.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from snakeop.cli._common import UserError, csv, progress, writable_dir

__all__ = ["add_arguments", "run"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="directory for the rounds' scene files and checkpoints")
    p.add_argument("--base-operator", default="gano_w48_boundary",
                   help="operator checkpoint (directory, or a shipped name) the student starts from")
    p.add_argument("--base-recurrent", default="recurrent_boundary",
                   help="recurrent checkpoint trained beside it ('none': operator only)")
    p.add_argument("--corrections", choices=("distil", "zero"), default="distil",
                   help="ΔA/Δφ/Δk labels of the steering windows: the base operator's own output, or 0 "
                        "(the curvature channel alone, round 0's expert on the nominal wave)")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--scenes", default="150,100", help="scenes per round, comma-separated")
    p.add_argument("--every", type=int, default=40, help="record a window every this many control ticks")
    p.add_argument("--time-limit", type=float, default=45.0,
                   help="seconds per scene (a resumed run may change it for the rounds it has not started)")
    p.add_argument("--gain", type=float, default=None, help="the expert's gain g (default: SteerExpertConfig's)")
    p.add_argument("--epochs", type=int, default=20, help="round 0's epochs (from the base checkpoints)")
    p.add_argument("--refine-epochs", type=int, default=None,
                   help="epochs of each later round, refining the previous round's students (default: epochs // 2)")
    p.add_argument("--driver-noise", type=float, default=0.0,
                   help="std (rad) of an Ornstein-Uhlenbeck offset on the driver's b_0 (0: none)")
    p.add_argument("--noise-rounds", type=int, default=1,
                   help="the first this many rounds get the driver noise (default 1: the expert's round only)")
    p.add_argument("--noise-tau", type=float, default=2.0, help="the driver noise's correlation time (s)")
    p.add_argument("--clearance-range", default=None, help="κ range of the scenes, 'low,high' (default: 1.35,1.9)")
    p.add_argument("--mix", default=None,
                   help="scene shares, e.g. 'elbow=0.35,arc=0.25,s_bend=0.1' (the rest straight; "
                        "default: elbow=0.45,arc=0.35,s_bend=0), and blocks=SHARE, the share of the arcs "
                        "and S-bends walled with blocks (default 0). A resumed run may change it and "
                        "--clearance-range for the rounds it has not started; each round records its own")
    p.add_argument("--mirror", action="store_true",
                   help="train on every window and its left-right mirror image (b negated): both turns from "
                        "elbows that all turn one way")
    p.add_argument("--seed", type=int, default=20261216)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--no-progress", action="store_true")


def _checkpoint(text: str, flag: str) -> Path:
    from snakeop.operator.policies import resolve_checkpoint  # lazy: torch

    p = resolve_checkpoint(text)
    if not (p / "config.json").exists():
        raise UserError(f"{flag} {text!r} is neither a checkpoint directory nor a shipped checkpoint")
    return p


def _mix(args: argparse.Namespace):
    from snakeop.experiments.steer_dagger import SceneMix  # lazy: mujoco, torch

    kw: dict = {}
    if args.clearance_range:
        try:
            lo, hi = (float(x) for x in csv(args.clearance_range) or [])
        except ValueError:
            raise UserError(f"--clearance-range {args.clearance_range!r} must be 'low,high'") from None
        kw["clearance"] = (lo, hi)
    for item in csv(args.mix) or []:
        key, _, val = item.partition("=")
        if key.strip() not in ("elbow", "arc", "s_bend", "blocks"):
            raise UserError(f"--mix: unknown share {key.strip()!r} (valid: elbow, arc, s_bend, blocks)")
        try:
            kw[key.strip()] = float(val)
        except ValueError:
            raise UserError(f"--mix: {item!r} must be kind=share") from None
    return SceneMix(**kw)


def run(args: argparse.Namespace) -> int:
    from snakeop.experiments.steer_dagger import DriverNoise, SteerExpertConfig, run_steer_dagger  # lazy

    out = writable_dir(args.out, "--out")
    try:
        scenes = [int(x) for x in csv(args.scenes) or []]
    except ValueError:
        raise UserError(f"--scenes {args.scenes!r} must be comma-separated integers") from None
    if args.rounds < 1 or len(scenes) < args.rounds or min(scenes) < 1:
        raise UserError(f"--scenes needs {args.rounds} positive counts (one per round), got {args.scenes!r}")
    if args.refine_epochs is not None and args.refine_epochs < 1:
        raise UserError(f"--refine-epochs must be >= 1, got {args.refine_epochs}")
    if args.noise_rounds < 0:
        raise UserError(f"--noise-rounds must be >= 0, got {args.noise_rounds}")
    for name in ("every", "epochs", "workers"):
        if getattr(args, name) < 1:
            raise UserError(f"--{name} must be >= 1, got {getattr(args, name)}")
    if not args.time_limit > 0:
        raise UserError(f"--time-limit must be > 0, got {args.time_limit}")
    mix = _mix(args)  # SpecError (a user error) on a bad range or shares
    noise = DriverNoise(std_rad=args.driver_noise, tau_s=args.noise_tau)
    base_op = _checkpoint(args.base_operator, "--base-operator")
    base_rec = None if args.base_recurrent == "none" else _checkpoint(args.base_recurrent, "--base-recurrent")
    expert = SteerExpertConfig() if args.gain is None else SteerExpertConfig(gain=args.gain)
    rep = run_steer_dagger(out, base_operator=base_op, base_recurrent=base_rec, rounds=args.rounds,
                           scenes_per_round=scenes, seed=args.seed, expert=expert, every=args.every,
                           time_limit_s=args.time_limit, epochs=args.epochs, refine_epochs=args.refine_epochs,
                           workers=args.workers, corrections=args.corrections, noise=noise,
                           noise_rounds=args.noise_rounds, mix=mix, mirror=args.mirror,
                           progress=progress(args, "steer"))
    print(json.dumps(rep["rounds"], indent=1))
    return 0
