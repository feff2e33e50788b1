"""Control-step latency of the baselines: prints one JSON object.

Observations are recorded from a real traversal (elbow, κ = 1.2), then each
controller's `step` is timed on them single-threaded after a warm-up; the projection's
share comes from the controller's own timing. All numbers in microseconds.
"""

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from snakeop.experiments.bench import emit, machine_info  # noqa: E402
from snakeop.core.contract import SceneInfo  # noqa: E402
from snakeop.control.fixed import OpenLoopSerpenoid  # noqa: E402
from snakeop.control.registry import make_controller  # noqa: E402
from snakeop.dynamics.rig import Rig  # noqa: E402
from snakeop.dynamics.scene import SceneParams, build_scene  # noqa: E402


def _stats(x):
    x = np.asarray(x) * 1e6
    return {"p50_us": float(np.percentile(x, 50)), "p99_us": float(np.percentile(x, 99)), "max_us": float(x.max())}


def main(n_ticks: int = 4000, warmup: int = 400) -> dict:
    scene = build_scene(SceneParams(fixture="elbow", clearance=1.2, length_m=3.0))
    rig = Rig(scene, seed=0)
    drv = OpenLoopSerpenoid()
    drv.reset(SceneInfo(spec=scene.snake))
    obs = [rig.observe()]
    for _ in range(n_ticks + warmup):
        rig.apply(drv.step(obs[-1]))
        obs.append(rig.observe())
    out = {"benchmark": "control_step", "n_ticks": n_ticks, "controllers": {}}
    for name in ("fixed", "impedance"):
        ctrl = make_controller(name)
        ctrl.reset(SceneInfo(spec=scene.snake))
        step, proj = [], []
        for k, o in enumerate(obs[: n_ticks + warmup]):
            t0 = time.perf_counter()
            ctrl.step(o)
            dt = time.perf_counter() - t0
            if k >= warmup:
                step.append(dt)
                proj.append(ctrl.timing()["projection"])
        out["controllers"][name] = {"step": _stats(step), "projection": _stats(proj),
                                    "projection_osqp_solves": ctrl.projector.n_solves,
                                    "projection_fallbacks": ctrl.projector.n_fallbacks}
    out["goal"] = {"projection_p99_us": 100}
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=4000, help="timed ticks")
    ap.add_argument("--save", action="store_true", help="also write docs/bench/control_step.json")
    a = ap.parse_args()
    machine = machine_info()
    emit("control_step", main(n_ticks=a.n), machine=machine, save=a.save)
