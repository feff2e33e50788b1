"""The physical-limit reference of a campaign: a CEM search per fixture × κ cell into the store
(see `snakeop.experiments.physical_limit`; the per-cell ceiling table is `snakeop.experiments.ceiling`).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from snakeop.analysis.store import ResultsStore
from snakeop.dynamics.scene import CLEARANCE_LEVELS, FIXTURES, SceneParams, build_scene
from snakeop.experiments.parallel import ProgressArg, make_backend
from snakeop.experiments.physical_limit import search_physical_limit
from snakeop.experiments.scenarios import _SEED_MAX, _chk_int, _chk_num, _tuple, elbow_length_m
from snakeop.core.provenance import write_json_atomic

__all__ = ["LimitConfig", "run_physical_limit"]


# --------------------------------------------------------------------------------------
# the physical-limit reference


@dataclass(frozen=True)
class LimitConfig:
    """Cells and CEM budget of a physical-limit search (see `snakeop.experiments.physical_limit`).

    Attributes:
        fixtures, clearances: the cells (every fixture × clearance).
        friction: liner friction of every cell.
        length_m: exit distance of the scenes (m); elbows as in campaigns.
        bend_radius_m: elbow radius (m).
        population, iterations, horizon_s: CEM budget (rollouts per iteration,
            iterations, rollout length in s).
        seed: CEM seed.
    """

    fixtures: tuple[str, ...] = FIXTURES
    clearances: tuple[float, ...] = CLEARANCE_LEVELS
    friction: float = 0.45
    length_m: float = 1.0
    bend_radius_m: float = 0.5
    population: int = 16
    iterations: int = 4
    horizon_s: float = 8.0
    seed: int = 0

    def __post_init__(self) -> None:
        fx = _tuple("fixtures", self.fixtures)
        for f in fx:
            if f not in FIXTURES:
                raise ValueError(f"fixtures: unknown fixture {f!r} (valid: {', '.join(FIXTURES)})")
        object.__setattr__(self, "fixtures", fx)
        object.__setattr__(self, "clearances", tuple(_chk_num("clearances", c, 1.0, 20.0, lo_open=True)
                                                     for c in _tuple("clearances", self.clearances)))
        _chk_num("friction", self.friction, 0.0, 2.0, lo_open=True)
        _chk_num("length_m", self.length_m, 0.1, 20.0)
        _chk_num("bend_radius_m", self.bend_radius_m, 0.15, 5.0)
        _chk_int("population", self.population, 2, 4096)
        _chk_int("iterations", self.iterations, 1, 1000)
        _chk_num("horizon_s", self.horizon_s, 2.5, 600.0)  # rollout_progress skips the first 2 s
        _chk_int("seed", self.seed, 0, _SEED_MAX)

    def cells(self) -> list[dict[str, Any]]:
        """One task per fixture × clearance (plain data)."""
        out = []
        for f in self.fixtures:
            for c in self.clearances:
                length = (elbow_length_m(self.length_m, self.bend_radius_m, 0.15) if f == "elbow"
                          else self.length_m)
                out.append({"task_id": f"{f}@{c}", "fixture": f, "clearance": c, "friction": self.friction,
                            "length_m": length, "bend_radius_m": self.bend_radius_m,
                            "population": self.population, "iterations": self.iterations,
                            "horizon_s": self.horizon_s, "seed": self.seed})
        return out


def _limit_task(task: Mapping[str, Any]) -> dict[str, Any]:
    """Worker: CEM physical-limit search of one cell; returns `LimitResult.to_dict()` plus ``ok``/``wall_s``."""
    t0 = time.perf_counter()
    base = {"task_id": task["task_id"], "fixture": task["fixture"], "clearance": task["clearance"],
            "friction": task["friction"]}
    try:
        scene = build_scene(SceneParams(fixture=task["fixture"], clearance=task["clearance"],
                                        friction=task["friction"], length_m=task["length_m"],
                                        bend_radius_m=task["bend_radius_m"]))
        res = search_physical_limit(scene, population=task["population"], iterations=task["iterations"],
                                    horizon_s=task["horizon_s"], seed=task["seed"])
        return {**base, **res.to_dict(), "ok": True, "wall_s": time.perf_counter() - t0}
    except Exception as exc:  # noqa: BLE001 - reported per cell
        return {**base, "ok": False, "error": f"{type(exc).__name__}: {exc}", "wall_s": time.perf_counter() - t0}


def run_physical_limit(config: LimitConfig, *, store_path: str | Path, out_dir: str | Path | None = None,
                       backend: str = "local", workers: int | None = 1, address: str | None = None,
                       progress: ProgressArg = None) -> list[dict[str, Any]]:
    """Search the physical limit of every cell in parallel and record it in the store.

    A cell whose best speed is > 0 is stored with `ResultsStore.set_physical_limit`; a
    cell where no gait of the family moves forward (best ≤ 0) cannot be a reference
    and is only reported (``stored: False``).

    Args:
        config: cells and budget.
        store_path: the results store.
        out_dir: if given, ``physical_limit.json`` with every cell's result goes there.
        backend, workers, address: see `snakeop.experiments.parallel.make_backend`.
        progress: progress argument.

    Returns:
        One dict per cell (`LimitResult` fields, ``ok``, ``stored``, ``wall_s``), sorted
        by fixture then clearance.
    """

    cells = config.cells()
    if backend == "local":
        workers = min(workers or os.cpu_count() or 1, len(cells))
    be = make_backend(backend, workers=workers, address=address)
    out = []
    try:
        with ResultsStore(store_path) as store:
            for res in be.map_unordered(_limit_task, cells, progress=progress):
                best = res.get("best_speed_m_s")
                res["stored"] = bool(res["ok"] and best is not None and math.isfinite(best) and best > 0)
                if res["stored"]:
                    store.set_physical_limit(res["fixture"], res["clearance"], float(best))
                out.append(res)
    finally:
        be.close()
    order = {f: i for i, f in enumerate(FIXTURES)}
    out.sort(key=lambda r: (order[r["fixture"]], r["clearance"]))
    if out_dir is not None:
        write_json_atomic(Path(out_dir) / "physical_limit.json", {"config": asdict(config), "cells": out})
    return out

