"""``snakeop report``: Table 1, the figures and report.md from a results store (read only)."""

from __future__ import annotations

import argparse
import inspect
from pathlib import Path

from snakeop.analysis.ceiling import load_ceiling
from snakeop.analysis.report import write_report
from snakeop.analysis.store import ResultsStore
from snakeop.cli._common import writable_dir


def _defaults() -> dict:

    return {k: v.default for k, v in inspect.signature(write_report).parameters.items()
            if v.default is not inspect.Parameter.empty}


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = _defaults()
    p.add_argument("--store", required=True, help="results store (opened read-only)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--campaign", default=None, help="only this campaign's rows (default: all)")
    p.add_argument("--focus", default=None, help="controller compared against the others (default: gano)")
    p.add_argument("--n-boot", type=int, default=d.get("n_boot", 2000), help="bootstrap resamples")
    p.add_argument("--seed", type=int, default=d.get("seed", 0), help="bootstrap seed")
    p.add_argument("--no-paper", action="store_true", help="leave the paper's numbers out")
    p.add_argument("--ceiling", default=None,
                   help="the reachable-ceiling table that decides the passable cells (a `snakeop ceiling` CSV; "
                        "default: the shipped open-loop table; snakeop/assets/ceiling_supervised.csv is the same "
                        "cells verified under the safety supervisor)")


def run(args: argparse.Namespace) -> int:

    # a reader never writes its input: validate read-only (a 0-byte or foreign file stays untouched)
    with ResultsStore(args.store, readonly=True) as st:
        if st.count(args.campaign) == 0:
            raise ValueError(f"the store {args.store} holds no traversals"
                             + (f" for campaign {args.campaign!r}" if args.campaign else ""))
    ceiling = None
    if args.ceiling is not None:
        if not Path(args.ceiling).is_file():
            raise ValueError(f"--ceiling {args.ceiling}: no such file")
        ceiling = load_ceiling(args.ceiling)
        if not len(ceiling):
            raise ValueError(f"--ceiling {args.ceiling}: the table has no cells")
    writable_dir(args.out, "--out")
    rep = write_report(args.store, args.out, paper_reference=not args.no_paper, campaign=args.campaign,
                       focus=args.focus, n_boot=args.n_boot, seed=args.seed, ceiling=ceiling)
    n_fig = sum(f.path is not None for f in rep.figures)
    print(f"report {rep.report_md}\ntable {rep.table_md} ({rep.table_csv})\nfigures {n_fig} in "
          f"{Path(args.out) / 'figures'}")
    return 0
