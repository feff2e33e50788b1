"""One campaign trial, run in a worker: plain data in (scenario, controller, loop), plain data out.

Workers rebuild the scene from its parameters, run the traversal, compute the metrics and
return the row; a watchdog ends an orphaned worker when the campaign's parent dies.
"""

from __future__ import annotations

import os
import time
import traceback
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from snakeop.analysis.metrics import summarise
from snakeop.analysis.store import SCENARIO_KEYS, code_version
from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.control.registry import controller_entry, make_controller
from snakeop.core.provenance import package_versions
from snakeop.dynamics.disturbances import disturbance_from_dict
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import build_scene, mjcf_hash
from snakeop.experiments.scenarios import scene_params
from snakeop.serpenoid.gait_file import gait_from_dict

__all__ = ["run_trial", "trace_filename"]

_TRACE_KEYS = ("amp_corr", "phase_corr", "stiff_corr")


def _controller_kw(kw: dict[str, Any], nominal: Mapping[str, Any] | None, controller: str) -> dict[str, Any]:
    if nominal is not None and not controller_entry(controller).own_gait:
        kw["nominal"] = gait_from_dict(dict(nominal))
    return kw


def trace_filename(trial_key: str) -> str:
    """File name of a trial's trace: the trial key with ``|`` as ``__`` plus ``.npz``."""
    return trial_key.replace("|", "__").replace("/", "_") + ".npz"


def _save_trace(path: str, log: Mapping[str, np.ndarray], hz: float, joint_s: Sequence[float], meta: dict) -> None:
    step = max(1, int(round(float(meta.get("control_hz", 80.0)) / hz)))
    arrays = {k: np.asarray(log[k][::step], dtype=np.float32) for k in _TRACE_KEYS if k in log}
    arrays["t"] = np.asarray(log["t"][::step], dtype=np.float64)
    arrays["head_s"] = np.asarray(log["head_s"][::step], dtype=np.float32)
    arrays["joint_s"] = np.asarray(joint_s, dtype=np.float64)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.stem}.{os.getpid()}.tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, p)  # atomic: a killed worker never leaves a half-written trace


def run_trial(task: Mapping[str, Any]) -> dict[str, Any]:
    """Worker: run one traversal from plain data and return its store row (plain data).

    Rebuilds the scene from the scenario's parameters, the disturbances from their
    dicts, the controller by name; runs `run_traversal` and `summarise`.

    Returns:
        ``{"ok": True, "trial_key", "campaign", "controller", "scenario_id", "seed",
        "scenario", "metrics", "code_version", "mjcf_hash", "config", "trace_path"}``,
        or ``{"ok": False, "trial_key", "error"}`` (with the traceback) if it raised.
        ``metrics`` adds ``sim_duration_s`` (simulated s) and ``trial_wall_s`` (wall s).
    """

    t_start = time.perf_counter()
    key = task["task_id"]
    try:
        sc = task["scenario"]
        scene = build_scene(scene_params(sc))
        dists = [disturbance_from_dict(d) for d in sc["disturbances"]]
        seed = int(task["seed"])
        rig = Rig(scene, seed=seed, disturbances=dists)
        ctrl = make_controller(task["controller"], scene.snake,
                               **_controller_kw(dict(task["controller_kwargs"]), task.get("nominal"),
                                                task["controller"]))
        tr = run_traversal(rig, ctrl, config=LoopConfig(**task["loop"]), seed=seed)
        metrics = dict(summarise(tr.log, tr.meta, spec=scene.snake))
        t = tr.log["t"]
        metrics["sim_duration_s"] = float(t[-1] - t[0] + scene.snake.control_period_s) if len(t) else 0.0
        trace = task.get("trace_path")
        if trace:
            _save_trace(trace, tr.log, float(task.get("trace_hz", 10.0)), scene.snake.joint_s, tr.meta)
        metrics["trial_wall_s"] = time.perf_counter() - t_start
        config = {
            "package_versions": package_versions(),
            "scenario": dict(sc),
            "loop": dict(task["loop"]),
            "controller_kwargs": dict(task["controller_kwargs"]),
            "nominal": task.get("nominal"),
            "order": task["order"],
            "design_seed": task["design_seed"],
            "outcome": tr.meta["outcome"],
            "events": [{k: (v if isinstance(v, (int, float, str, type(None))) else str(v)) for k, v in e.items()}
                       for e in tr.events][:50],
        }
        return {
            "ok": True, "trial_key": key, "campaign": task["campaign"], "controller": task["controller"],
            "scenario_id": sc["scenario_id"], "seed": seed,
            "scenario": {k: sc[k] for k in SCENARIO_KEYS if k in sc},
            "metrics": metrics, "code_version": task["code_version"], "mjcf_hash": mjcf_hash(scene.xml),
            "config": config, "trace_path": trace,
        }
    except Exception as exc:  # noqa: BLE001 - reported to the parent, which keeps the campaign going
        return {"ok": False, "trial_key": key, "error": f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"}

