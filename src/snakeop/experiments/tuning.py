"""Tuning the impedance-only baseline on validation scenes (never the test scenes).

Procedure: a full grid over (g_k, g_a, load_threshold) is run on a fixed set of
validation scenes (seeds 10_000+, disjoint from every campaign design), each trial up
to ``time_limit_s``; configurations are ranked by success rate, then by mean
centreline progress. The budget is the grid size × the scene count traversals.
"""

from __future__ import annotations

import itertools
import json
from dataclasses import asdict

import numpy as np

from snakeop.control.impedance_baseline import impedance_adaptive, ImpedanceGains
from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.experiments.parallel import make_backend

__all__ = ["VALIDATION_SCENES", "tune_impedance_baseline"]

VALIDATION_SCENES = (
    SceneParams(fixture="straight", clearance=1.4, friction=0.45, length_m=0.6, seed=10_001),
    SceneParams(fixture="elbow", clearance=1.6, friction=0.32, length_m=1.0, bend_radius_m=0.5, seed=10_002),
    SceneParams(fixture="rubble", clearance=1.2, friction=0.56, length_m=0.6, seed=10_003),
    SceneParams(fixture="tray", clearance=1.8, friction=0.45, length_m=0.6, seed=10_004),
    SceneParams(fixture="straight", clearance=1.8, friction=0.24, length_m=0.6, seed=10_005),
    SceneParams(fixture="tray", clearance=1.2, friction=0.68, length_m=0.6, seed=10_006),
)


def _trial(args):
    gains, params, tl = args
    tr = run_traversal(Rig(build_scene(params), seed=params.seed), impedance_adaptive(gains=gains),
                       config=LoopConfig(time_limit_s=tl), seed=params.seed)
    return tr.meta["success"], float(tr.log["head_s"][-1])


def tune_impedance_baseline(*, g_k=(0.0, 1.0, 2.0), g_a=(0.4, 0.8), thresholds=(0.2, 0.4),
                            scenes=VALIDATION_SCENES, time_limit_s: float = 25.0, workers: int = 2) -> dict:
    """Grid search; returns every configuration's score and the best one."""
    grid = [ImpedanceGains(g_k=a, g_a=b, load_threshold=c) for a, b, c in itertools.product(g_k, g_a, thresholds)]
    tasks = [(g, p, time_limit_s) for g in grid for p in scenes]
    be = make_backend("local", workers=workers)
    try:
        results = list(be.map_unordered(_trial_indexed, list(enumerate(tasks))))
    finally:
        be.close()
    res = dict(results)
    rows = []
    for gi, g in enumerate(grid):
        r = [res[gi * len(scenes) + k] for k in range(len(scenes))]
        rows.append({"gains": asdict(g), "success_rate": float(np.mean([s for s, _ in r])),
                     "mean_progress_m": float(np.mean([d for _, d in r]))})
    rows.sort(key=lambda d: (d["success_rate"], d["mean_progress_m"]), reverse=True)
    return {"budget_traversals": len(tasks), "time_limit_s": time_limit_s, "n_scenes": len(scenes),
            "best": rows[0], "all": rows}


def _trial_indexed(item):
    i, task = item
    return i, _trial(task)


if __name__ == "__main__":  # python -m snakeop.experiments.tuning
    print(json.dumps(tune_impedance_baseline()))
