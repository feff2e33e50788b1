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
from snakeop.experiments.parallel import make_backend
from snakeop.analysis.store import SCENARIO_KEYS, code_version
from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.control.registry import controller_entry, make_controller
from snakeop.core.provenance import package_versions
from snakeop.dynamics.disturbances import disturbance_from_dict
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import build_scene, mjcf_hash
from snakeop.experiments.scenarios import scene_params
from snakeop.serpenoid.gait_file import gait_from_dict

__all__ = ["run_trial", "run_trials", "trace_filename", "trial_task"]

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


def trial_task(task_id: str, campaign: str, controller: str, scenario: Mapping[str, Any], *,
               loop: Mapping[str, float], controller_kwargs: Mapping[str, Any] | None = None,
               nominal: Mapping[str, Any] | None = None, order: int = 0, code_version: str = "",
               trace_path: str | None = None, trace_hz: float = 10.0, design_seed: int = 0) -> dict[str, Any]:
    """One `run_trial` task (plain data): the controller on the scenario with its own trial seed."""
    return {"task_id": task_id, "campaign": campaign, "controller": controller,
            "controller_kwargs": dict(controller_kwargs or {}), "nominal": None if nominal is None else dict(nominal),
            "scenario": scenario, "seed": scenario["seed"], "order": order, "loop": dict(loop),
            "code_version": code_version, "trace_path": trace_path, "trace_hz": trace_hz, "design_seed": design_seed}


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



def run_trials(tasks: list[dict[str, Any]], *, workers: int = 1):
    """`run_trial` over ``tasks`` on the local pool, results in completion order.

    Raises:
        RuntimeError: a trial failed (its key and the first line of its error).
    """
    backend = make_backend("local", workers=workers)
    try:
        for r in backend.map_unordered(run_trial, tasks):
            if not r["ok"]:
                raise RuntimeError(f"trial {r['trial_key']} failed: {r['error'].splitlines()[0]}")
            yield r
    finally:
        backend.close()
