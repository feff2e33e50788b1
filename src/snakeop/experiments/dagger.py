"""The DAgger loop: collect (the current student drives) → train on every round so far → repeat.

    run_dagger("data/dagger", TargetsConfig(n_episodes=64), rounds=4)

Round 0 has no student: the behaviour is the nominal gait with held random corrections
(and followed teacher labels, ``follow_prob``), the supervisor on. Round r >= 1 drives
with the operator trained after round r - 1, through the deployed pipeline
(`snakeop.experiments.targets` builds it with ``make_controller("gano", checkpoint=...)``);
the teacher labels the states the student visits (``dagger_beta`` of the solves then let
the label drive). Each round's scenes are new (episode seeds offset by the round).

Layout under ``out``: ``round<r>/data`` (the round's dataset), ``round<r>/train`` (the
checkpoint trained on rounds 0..r), ``round<r>/round.json`` (the round's report, written
last: a round with it is done and skipped on resume), ``dagger.json`` (all rounds).

Per round the report gives the on-policy fraction (windows whose every tick the student
drove, over all windows of the round), the fresh training pairs, and the closed-loop
progress of the round's behaviour (head progress ÷ time from the first solve's warm-up
end to the episode end, mean over episodes).
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from snakeop.core.errors import SpecError
from snakeop.core.spec import SnakeSpec
from snakeop.experiments.targets import TargetsConfig, generate_targets
from snakeop.operator.dataset import DatasetReader
from snakeop.operator.workflow import train_from_datasets

__all__ = ["run_dagger", "round_stats", "default_trainer"]

#: trainer(dataset dirs of rounds 0..r, output dir, seed) -> operator checkpoint dir
Trainer = Callable[[Sequence[Path], Path, int], Path]


def default_trainer(epochs: int | None = None, width: int | None = None) -> Trainer:
    """`train_from_datasets` on all rounds so far (held-out geometry groups, >= 2 scenes each)."""

    def train(data: Sequence[Path], out: Path, seed: int) -> Path:
        res = train_from_datasets([str(d) for d in data], out, epochs=epochs, width=width, seed=seed)
        return out / res["operator"]["checkpoint"]

    return train


def round_stats(dataset: str | Path) -> dict:
    """On-policy fraction, fresh pairs and closed-loop progress of one round's dataset."""
    rd = DatasetReader(str(dataset))
    a = rd.arrays(["on_policy", "executing_label", "accepted"], accepted_only=False)
    n = int(len(a["on_policy"]))
    prog = [c.meta["progress"] for c in rd.chunks if c.meta and "progress" in c.meta]
    speeds = [p["head_progress_m"] / p["duration_s"] for p in prog if p["duration_s"] > 0]
    fresh = ~a["executing_label"]
    return {
        "n_windows": n,
        "n_fresh_pairs": int(fresh.sum()),
        "n_fresh_accepted": int((fresh & a["accepted"]).sum()),
        "on_policy_fraction": float(a["on_policy"].mean()) if n else float("nan"),
        "progress_m_s": float(np.mean(speeds)) if speeds else float("nan"),
        "n_episodes": len(prog),
    }


def run_dagger(out: str | Path, cfg: TargetsConfig, *, rounds: int, spec: SnakeSpec | None = None,
               trainer: Trainer | None = None, seed: int = 0, backend: str = "local", workers: int = 1,
               address: str | None = None, progress=None, round_episodes: Sequence[int] | None = None) -> dict:
    """Run (or resume) ``rounds`` DAgger rounds into ``out``; returns the per-round reports.

    ``round_episodes`` gives each round's scene count (default: ``cfg.n_episodes`` each).
    """
    if not (isinstance(rounds, int) and rounds >= 1):
        raise SpecError(f"rounds={rounds!r} must be an integer >= 1")
    if round_episodes is not None and (len(round_episodes) != rounds or any(int(n) < 1 for n in round_episodes)):
        raise SpecError(f"round_episodes={list(round_episodes)} must give {rounds} counts >= 1")
    if cfg.policy_checkpoint:
        raise SpecError("cfg.policy_checkpoint must be None: the loop sets each round's student")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    trainer = trainer or default_trainer()
    reports: list[dict] = []
    data_dirs: list[Path] = []
    ckpt: Path | None = None
    for r in range(rounds):
        rdir = out / f"round{r}"
        data, train_dir, done = rdir / "data", rdir / "train", rdir / "round.json"
        data_dirs.append(data)
        if done.exists():
            rep = json.loads(done.read_text())
            ckpt = rdir / rep["checkpoint"]
            reports.append(rep)
            continue
        n_ep = cfg.n_episodes if round_episodes is None else int(round_episodes[r])
        cfg_r = replace(cfg, dagger_round=r, seed=cfg.seed + 100_003 * r, n_episodes=n_ep,
                        policy_checkpoint=None if ckpt is None else str(ckpt))
        generate_targets(str(data), cfg_r, spec=spec, backend=backend, workers=workers, address=address,
                         progress=progress)
        rep = {"round": r, "student": None if ckpt is None else _rel(ckpt, out),
               **round_stats(data)}
        ckpt = Path(trainer(list(data_dirs), train_dir, seed + r))
        rep["checkpoint"] = _rel(ckpt, rdir)
        done.write_text(json.dumps(rep, indent=2))
        reports.append(rep)
    summary = {"rounds": reports}
    (out / "dagger.json").write_text(json.dumps(summary, indent=2))
    return summary


def _rel(path: Path, root: Path) -> str:
    try:
        return str(Path(path).resolve().relative_to(Path(root).resolve()))
    except ValueError:
        return str(path)
