"""The student's closed-loop progress in each DAgger round beside the tuned fixed gait's, paired.

    PYTHONPATH=src python scripts/dagger_vs_fixed.py --dagger data/dagger --seed 20261215

For every episode of rounds >= 1 (the student drove them), the fixed gait is run on the
same scene, initial phase and rig seed, from the same start (the episode's warm-up) for
the same duration; prints one JSON object: per round the mean speeds, the paired mean
difference with a bootstrap 95 % CI, and the share of episodes the student won.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from snakeop.control.registry import make_controller
from snakeop.core.contract import SceneInfo
from snakeop.core.spec import SnakeSpec
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import build_scene
from snakeop.experiments.targets import sample_episode_scene, scale_config
from snakeop.operator.dataset import DatasetReader


def fixed_speed(cfg, ep: int, duration_s: float, spec: SnakeSpec) -> float:
    """Head progress ÷ time of the fixed gait over the episode's scored window."""
    params, phase0 = sample_episode_scene(cfg, ep, spec)
    warm = float(np.random.default_rng([cfg.seed, ep, 1]).uniform(*cfg.warmup_s))  # the episode's first draw
    rig = Rig(build_scene(params, spec), seed=cfg.seed + ep)
    pipe = make_controller("fixed", spec)
    obs = rig.reset(seed=cfg.seed + ep)
    pipe.reset(SceneInfo(spec=spec), seed=ep)
    pipe.gait.reset(phase0_rad=phase0, start_amplitude_rad=0.0)
    while rig.t < warm:
        rig.apply(pipe.step(obs))
        obs = rig.observe()
    s0, t0 = float(rig.truth()["head_s"]), rig.t
    while rig.t < t0 + duration_s - 1e-9:
        rig.apply(pipe.step(obs))
        obs = rig.observe()
    return (float(rig.truth()["head_s"]) - s0) / (rig.t - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dagger", required=True, help="the DAgger run's folder (round<r>/data inside)")
    ap.add_argument("--seed", type=int, required=True, help="the run's --seed")
    ap.add_argument("--n-boot", type=int, default=2000)
    args = ap.parse_args()
    spec = SnakeSpec()
    out = {}
    for rdir in sorted(Path(args.dagger).glob("round*")):
        r = int(rdir.name[5:])
        if r == 0 or not (rdir / "data").is_dir():
            continue
        cfg = scale_config(n_episodes=1, seed=args.seed + 100_003 * r)  # run_dagger's per-round seed
        s, f = [], []
        for info in DatasetReader(str(rdir / "data")).chunks:
            prog = info.meta["progress"]
            s.append(prog["head_progress_m"] / prog["duration_s"])
            f.append(fixed_speed(cfg, info.chunk_id, prog["duration_s"], spec))
        d = np.array(s) - np.array(f)
        boot = np.random.default_rng(0).choice(d, (args.n_boot, len(d))).mean(axis=1)
        out[f"round{r}"] = {"n": len(d), "student_m_s": float(np.mean(s)), "fixed_m_s": float(np.mean(f)),
                            "diff_m_s": float(d.mean()), "diff_ci95": [float(np.percentile(boot, 2.5)),
                                                                       float(np.percentile(boot, 97.5))],
                            "student_better_frac": float(np.mean(d > 0))}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
