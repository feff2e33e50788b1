"""The whole control step with and without the width bound (clearance estimator + amplitude cap): prints one JSON object.

Observations are recorded from a real traversal (straight pipe, κ = 1.4, the fixed gait
driving); `gano_scale` and `gano_width` (the same checkpoint, plus the shipped clearance
estimator and the pipeline's width cap) step through the same observations, interleaved
pass by pass, single-threaded after a warm-up of more than the estimator's 2 s. Reported:
p50/p99/max (ms) of the step, the added p50, and deadline misses at 80 Hz.

    OMP_NUM_THREADS=1 python benchmarks/width_step.py [--n 3000] [--repeats 3] [--save]
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from snakeop.control.fixed import fixed_serpenoid  # noqa: E402
from snakeop.control.registry import make_controller  # noqa: E402
from snakeop.core.contract import SceneInfo  # noqa: E402
from snakeop.dynamics.rig import Rig  # noqa: E402
from snakeop.dynamics.scene import SceneParams, build_scene  # noqa: E402
from snakeop.experiments.bench import emit, machine_info  # noqa: E402


def _pass(name, spec, obs, warmup):
    ctrl = make_controller(name, spec)
    ctrl.reset(SceneInfo(spec=spec))
    times = []
    for k, o in enumerate(obs):
        t0 = time.perf_counter()
        ctrl.step(o)
        if k >= warmup:
            times.append(time.perf_counter() - t0)
    return np.asarray(times)


def _st(a):
    a = a * 1e3
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max())}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=3000)
    ap.add_argument("--warmup", type=int, default=240)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--save", action="store_true", help="also write docs/bench/width_step.json")
    a = ap.parse_args()
    if a.n < 10 or a.warmup < 200 or a.repeats < 1:
        raise SystemExit("error: --n >= 10, --warmup >= 200 (past the estimator's 2 s) and --repeats >= 1")
    machine = machine_info()
    scene = build_scene(SceneParams(fixture="straight", clearance=1.4, length_m=3.0))
    rig = Rig(scene, seed=0)
    drv = fixed_serpenoid(scene.snake)
    drv.reset(SceneInfo(spec=scene.snake))
    obs = [rig.observe()]
    for _ in range(a.n + a.warmup):
        rig.apply(drv.step(obs[-1]))
        obs.append(rig.observe())
    obs = obs[: a.n + a.warmup]
    runs = {"gano_scale": [], "gano_width": []}
    for _ in range(a.repeats):
        for name in runs:
            runs[name].append(_pass(name, scene.snake, obs, a.warmup))
    period = scene.snake.control_period_s
    out = {"benchmark": "width_step", "n": a.n, "repeats": a.repeats, "controllers": {}}
    for name, passes in runs.items():
        allt = np.concatenate(passes)
        out["controllers"][name] = {**_st(allt), "passes": [_st(p) for p in passes],
                                    "deadline_misses_80hz": int(np.sum(allt > period))}
    c = out["controllers"]
    out["added_p50_ms"] = c["gano_width"]["p50_ms"] - c["gano_scale"]["p50_ms"]
    emit("width_step", out, machine=machine, save=a.save)


if __name__ == "__main__":
    main()
