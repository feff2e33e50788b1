"""Run one traversal and save it: the documented on-disk format of a run.

A run directory holds:

* ``log.npz`` — every per-tick array of the loop (keys as in `snakeop.control.loop`,
  documented in `snakeop.analysis.metrics`): commands, sensors the controller saw
  (``obs_*``), ground truth (pose, progress, slip, wall forces, energy), corrections;
* ``meta.json`` — outcome, scenario parameters, seed, loop config, controller, code
  version, the spec, the MJCF hash, the metrics summary;
* ``events.json`` — supervisor interventions and projection fallbacks (time, cause);
* ``scene.xml`` — the exact MJCF that was simulated (re-simulate from it);
* ``traversal.gif`` — a top-down animation of the body in the passage (optional).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from snakeop.analysis.metrics import summarise
from snakeop.core.provenance import code_version, package_versions
from snakeop.core.contract import Controller
from snakeop.control.loop import LoopConfig, Traversal, run_traversal
from snakeop.dynamics.render import save_traversal_gif
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import Scene, mjcf_hash

__all__ = ["run_and_save", "save_traversal", "load_traversal"]


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def save_traversal(tr: Traversal, scene: Scene, out: Path, *, gif: bool = True, summary: dict | None = None) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out / "log.npz", **tr.log)
    meta = dict(tr.meta)
    meta.update(code_version=code_version(), package_versions=package_versions(), mjcf_hash=mjcf_hash(scene.xml),
                spec=scene.snake.to_dict(), summary=summary or {})
    (out / "meta.json").write_text(json.dumps(_jsonable(meta), indent=2))
    (out / "events.json").write_text(json.dumps(_jsonable(tr.events), indent=2))
    (out / "scene.xml").write_text(scene.xml)
    if gif:
        save_traversal_gif(scene, tr.log["link_pose"], out / "traversal.gif", t=tr.log["t"])
    return out


def load_traversal(path: str | Path) -> Traversal:
    path = Path(path)
    with np.load(path / "log.npz") as z:
        log = {k: z[k] for k in z.files}
    meta = json.loads((path / "meta.json").read_text())
    events = json.loads((path / "events.json").read_text())
    return Traversal(log=log, meta=meta, events=events)


def run_and_save(scene: Scene, controller: Controller, out: Path, *, seed: int = 0, config: LoopConfig = LoopConfig(),
                 gif: bool = True, disturbances=()) -> dict:
    """Run ``controller`` through ``scene`` and write the run directory; returns a summary."""
    rig = Rig(scene, seed=seed, disturbances=disturbances)
    tr = run_traversal(rig, controller, config=config, seed=seed)
    summary = {"outcome": tr.meta["outcome"], "success": tr.meta["success"],
               "progress_m": float(tr.log["head_s"][-1]), "time_s": float(tr.log["t"][-1]),
               "energy_j": float(tr.meta["energy_j"])}
    try:
        summary.update(summarise(tr.log, tr.meta))
    except Exception as exc:  # metrics are a report, never a reason to lose the run
        summary["metrics_error"] = repr(exc)
    save_traversal(tr, scene, out, gif=gif, summary=summary)
    summary["out"] = str(out)
    return _jsonable(summary)
