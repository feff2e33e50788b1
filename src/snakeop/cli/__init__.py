"""The `snakeop` command line: scenes, single traversals, benchmarks, and the pipeline.

Each subcommand is one module of this package with ``add_arguments(parser)`` and
``run(args) -> int``; `COMMANDS` maps a subcommand to its module and one-line help.
Modules are imported lazily, only for the subcommand being run: ``snakeop --help``
must stay fast, so nothing here (nor in the table) may import the simulator, the
solvers or torch. Every subcommand validates through the dataclasses the Python API
uses, and every user error (a bad value, a bad file) is printed by one wrapper,
`main`, as ``snakeop <cmd>: error: ...`` on stderr with exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import shlex
import signal
import sqlite3
import sys

__all__ = ["main", "COMMANDS"]

# subcommand -> (module, help). Imported lazily (keep `snakeop --help` fast).
COMMANDS: dict[str, tuple[str, str]] = {
    "scene": ("snakeop.cli.scene", "write a scene's MJCF, a top-down PNG, and optionally a GIF of the nominal gait"),
    "run": ("snakeop.cli.run", "run one traversal and write its log and a GIF"),
    "bench": ("snakeop.cli.bench", "benchmarks (print JSON)"),
    "targets": ("snakeop.cli.targets", "generate (or resume) a teacher-labelled target-field dataset"),
    "card": ("snakeop.cli.card", "write the dataset card (labels per fixture × κ band × friction, acceptance, cost)"),
    "train": ("snakeop.cli.train", "train the operator (and the recurrent baseline) on teacher datasets"),
    "crossval": ("snakeop.cli.crossval", "cross-validate the students over geometry groups against the trivial "
                                         "predictors"),
    "clearance": ("snakeop.cli.clearance", "the clearance estimator from free supervision: rollouts with the true "
                                           "width, then training (no teacher)"),
    "steer": ("snakeop.cli.steer", "DAgger for the curvature channel: privileged expert labels, the student driving"),
    "finetune": ("snakeop.cli.finetune", "Eq. 4 in closed loop: RWR pairs from the student's states, then fine-tune"),
    "tune": ("snakeop.cli.tune", "tune the nominal gait (A, φ, f, stiffness) on the training scenes"),
    "limit": ("snakeop.cli.limit", "search the physical-limit speed per fixture × clearance into a store"),
    "ceiling": ("snakeop.cli.ceiling", "search the reachable ceiling (best gait, passable?) of every scene cell"),
    "evaluate": ("snakeop.cli.evaluate", "run an evaluation campaign (paired, resumable) into a results store"),
    "report": ("snakeop.cli.report", "write Table 1, the figures and report.md from a results store"),
    "demo": ("snakeop.cli.demo", "scenes, physical limit, the quick campaign and the report, end to end"),
}


def _chosen(argv: list[str]) -> str | None:
    """The subcommand named in ``argv`` (the first word that is one), if any."""
    for a in argv:
        if a in COMMANDS:
            return a
        if not a.startswith("-"):
            return None
    return None


def _on_sigterm(signum, frame):  # noqa: ARG001 - signal handler signature
    # unwind like Ctrl-C so every `finally` runs (process pools closed, a Ray we started shut down)
    raise KeyboardInterrupt(f"signal {signum}")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(prog="snakeop", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="{" + ",".join(COMMANDS) + "}")
    chosen = _chosen(argv)
    mod = None
    for name, (mod_name, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        if name == chosen:
            mod = importlib.import_module(mod_name)
            mod.add_arguments(p)
    try:
        args = ap.parse_args(argv)
    except SystemExit as exc:  # argparse's usage errors (status 2) and --help (0): a return value for callers
        return exc.code if isinstance(exc.code, int) else 2
    args.command_line = "snakeop " + shlex.join(argv)  # what a command records beside its results
    if mod is None:  # pragma: no cover - argparse exits on an unknown command
        return 2
    prev = signal.signal(signal.SIGTERM, _on_sigterm) if _main_thread() else None
    try:
        return int(mod.run(args) or 0)
    except (ValueError, OSError, ImportError, sqlite3.DatabaseError) as exc:
        print(f"snakeop {args.cmd}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"snakeop {args.cmd}: interrupted", file=sys.stderr)
        return 130
    except RuntimeError as exc:
        from snakeop.experiments.parallel import TaskError  # lazy: keeps `snakeop --help` fast

        if not isinstance(exc, TaskError):
            raise
        print(f"snakeop {args.cmd}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    finally:
        if prev is not None:
            signal.signal(signal.SIGTERM, prev)


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return " ".join(text.split("\n")[0].split()) if "\n" in text else text


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
