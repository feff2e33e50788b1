"""``snakeop card``: the dataset card of teacher datasets (Markdown and JSON), counted as labels.

    snakeop card --data data/dagger/round0/data data/dagger/round1/data --out datasets/README.md

Writes the Markdown card to ``--out`` and its numbers beside it (``.json``); prints the totals.
"""

from __future__ import annotations

import argparse
import json

from snakeop.analysis.dataset_card import card_markdown, dataset_card
from snakeop.cli._common import writable_file

__all__ = ["add_arguments", "run"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", nargs="+", required=True, help="dataset directories from `snakeop targets`")
    p.add_argument("--out", required=True, help="Markdown file to write (its numbers go beside it as .json)")
    p.add_argument("--title", default="Teacher dataset card")
    p.add_argument("--command", default=None, help="the command that regenerates the data (quoted in the card)")


def run(args: argparse.Namespace) -> int:
    out = writable_file(args.out, "--out")
    card = dataset_card(args.data)
    out.write_text(card_markdown(card, title=args.title, command=args.command))
    out.with_suffix(".json").write_text(json.dumps(card, indent=1))
    t = card["total"]
    print(json.dumps({k: t[k] for k in ("n_scenes", "n_labels", "n_labels_accepted", "label_acceptance",
                                        "n_windows")}, indent=2))
    return 0
