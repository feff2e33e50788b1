"""Benchmarks shared by ``benchmarks/*.py`` and ``snakeop bench`` (each returns one JSON-able dict)."""

from __future__ import annotations

import os
import platform
import time

import numpy as np
from snakeop.control.fixed import OpenLoopSerpenoid
from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene

__all__ = ["bench_sim"]


def bench_sim(*, duration_s: float = 20.0, fixtures: tuple[str, ...] = ("straight", "elbow", "rubble", "tray"),
              clearance: float = 1.4) -> dict:
    """Closed-loop real-time factor per fixture, and its cost over bare physics.

    For each fixture: run the 80 Hz Python loop with the nominal gait for
    ``duration_s`` of simulated time (no early stop), then replay the same command
    sequence through bare ``mj_step`` calls (one C call of ``substeps`` steps per tick,
    nothing else) on the same model. Reports real-time factors and their ratio.
    Single process; MuJoCo is single-threaded here.
    """
    import mujoco


    out: dict = {"benchmark": "sim", "duration_s": duration_s, "clearance": clearance,
                 "python": platform.python_version(), "mujoco": mujoco.__version__, "cpu_count": os.cpu_count(),
                 "fixtures": {}}
    cfg = LoopConfig(time_limit_s=duration_s, jam_window_s=duration_s * 2, jam_eps_m=1e-9)
    for fx in fixtures:
        scene = build_scene(SceneParams(fixture=fx, clearance=clearance, length_m=5.0))
        rig = Rig(scene, seed=0)
        # warm-up: one short run so imports and caches do not count
        run_traversal(rig, OpenLoopSerpenoid(), config=LoopConfig(time_limit_s=0.5, jam_window_s=1.0))
        t0 = time.perf_counter()
        tr = run_traversal(rig, OpenLoopSerpenoid(), config=cfg)
        loop_s = time.perf_counter() - t0
        sim_s = float(tr.log["t"][-1])
        ctrl = tr.log["q_cmd"]
        rig.reset(seed=0)  # restores the nominal gains in the model
        m = rig.model
        d = mujoco.MjData(m)
        n = rig.spec.substeps
        t0 = time.perf_counter()
        for k in range(ctrl.shape[0]):
            d.ctrl[:] = ctrl[k]
            mujoco.mj_step(m, d, nstep=n)
        bare_s = time.perf_counter() - t0
        out["fixtures"][fx] = {
            "sim_s": sim_s,
            "loop_wall_s": round(loop_s, 4),
            "bare_wall_s": round(bare_s, 4),
            "real_time_factor": round(sim_s / loop_s, 2),
            "bare_real_time_factor": round(sim_s / bare_s, 2),
            "loop_over_bare": round(loop_s / bare_s, 3),
        }
    rtf = [v["real_time_factor"] for v in out["fixtures"].values()]
    ratio = [v["loop_over_bare"] for v in out["fixtures"].values()]
    out["min_real_time_factor"] = float(np.min(rtf))
    out["max_loop_over_bare"] = float(np.max(ratio))
    out["goal"] = {"real_time_factor": ">= 20", "loop_over_bare": "<= 1.5"}
    return out
