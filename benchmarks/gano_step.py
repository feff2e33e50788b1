"""Whole GANO control step (fields → operator → Eq. 3 → projection → command): prints one JSON object.

Observations are recorded from a real traversal (elbow, κ = 1.2); the GANO controller
(shipped checkpoint, or ``--checkpoint``) steps through them single-threaded after a
warm-up, per backend; reported: p50/p99/max (ms) of the whole step and of its parts
(field update, inference, projection) and deadline misses at 80 Hz, all wall clock, and
the whole step on this thread's CPU time (``step_thread_cpu``: on a shared machine the
wall-clock tail includes the time other jobs took the core).

    OMP_NUM_THREADS=1 python benchmarks/gano_step.py [--checkpoint DIR] [--n 3000] [--repeats 1] [--save]

``--repeats R`` steps the fast backend R − 1 more times through the same observations
(a fresh controller each) and keeps every pass's p50/p99 under ``backends/fast/passes``:
the spread the machine gives one code (the headline figures are the first pass's).
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from snakeop.experiments.bench import emit, machine_info  # noqa: E402
from snakeop.core.contract import SceneInfo  # noqa: E402
from snakeop.control.fixed import OpenLoopSerpenoid  # noqa: E402
from snakeop.operator.policies import asset_checkpoint, gano  # noqa: E402
from snakeop.dynamics.rig import Rig  # noqa: E402
from snakeop.dynamics.scene import SceneParams, build_scene  # noqa: E402


def _st(x):
    a = np.asarray(x) * 1e3
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max())}


def _pass(scene, checkpoint, backend, obs, warmup):
    """One pass of a fresh controller through the observations: per-step times (s) after warm-up."""
    ctrl = gano(scene.snake, checkpoint=checkpoint, backend=backend)
    ctrl.reset(SceneInfo(spec=scene.snake))
    rows = {"step": [], "step_thread_cpu": [], "field": [], "inference": [], "projection": []}
    for k, o in enumerate(obs):
        t0, c0 = time.perf_counter(), time.thread_time()
        ctrl.step(o)
        dt, dc = time.perf_counter() - t0, time.thread_time() - c0
        if k >= warmup:
            rows["step"].append(dt)
            rows["step_thread_cpu"].append(dc)
            for key in ("field", "inference", "projection"):
                rows[key].append(ctrl.timing()[key])
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", default=str(asset_checkpoint("gano_w48")))
    ap.add_argument("--n", type=int, default=3000)
    ap.add_argument("--warmup", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=1, help="passes of the fast backend (the spread is kept)")
    ap.add_argument("--save", action="store_true", help="also write docs/bench/gano_step.json")
    a = ap.parse_args()
    machine = machine_info()
    scene = build_scene(SceneParams(fixture="elbow", clearance=1.2, length_m=3.0))
    rig = Rig(scene, seed=0)
    drv = OpenLoopSerpenoid()
    drv.reset(SceneInfo(spec=scene.snake))
    obs = [rig.observe()]
    for _ in range(a.n + a.warmup):
        rig.apply(drv.step(obs[-1]))
        obs.append(rig.observe())
    shipped = Path(a.checkpoint).resolve().parent == asset_checkpoint("gano_w48").resolve().parent
    label = f"shipped:{Path(a.checkpoint).name}" if shipped else a.checkpoint  # no machine paths in kept results
    out = {"benchmark": "gano_step", "checkpoint": label, "n": a.n, "backends": {}}
    period = scene.snake.control_period_s
    for backend in ("fast", "torch", "onnx"):
        rows = _pass(scene, a.checkpoint, backend, obs[: a.n + a.warmup], a.warmup)
        res = {k: _st(v) for k, v in rows.items()}
        # Where the tail comes from: each part's mean on the slowest 5 % of steps ÷ its
        # mean on the rest. Parts slowing alike (ratios ~equal) is the core running
        # slower for a while (pre-emption, frequency, cache); one part alone standing out
        # would be work that varies from tick to tick (e.g. a solver tick).
        st = np.asarray(rows["step"])
        slow = st > np.percentile(st, 95)
        parts = {k: np.asarray(rows[k]) for k in ("field", "inference", "projection")}
        parts["rest"] = st - sum(parts.values())
        res["tail_ratio_slowest_5pct"] = {k: float(v[slow].mean() / max(v[~slow].mean(), 1e-12))
                                          for k, v in parts.items()}
        res["deadline_misses_80hz"] = int(np.sum(np.asarray(rows["step"]) > period))
        if backend == "fast" and a.repeats > 1:
            res["passes"] = [_st(rows["step"])] + [
                _st(_pass(scene, a.checkpoint, backend, obs[: a.n + a.warmup], a.warmup)["step"])
                for _ in range(a.repeats - 1)]
        out["backends"][backend] = res
    out["goal"] = {"inference_p50_ms": 0.1, "step_p99_ms": 0.5}
    emit("gano_step", out, machine=machine, save=a.save)


if __name__ == "__main__":
    main()
