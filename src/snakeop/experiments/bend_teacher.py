"""A teacher that optimises the curvature channel together with ΔA and Δφ (privileged).

The steering DAgger's labels for b(s) come from a rule, b_i = -g l c(sigma_i) with
g = 1 (`snakeop.experiments.steer_dagger`). This teacher asks MuJoCo instead: from a
captured plant state it scores, by batched `mujoco.rollout` through the controllers'
own gait (`FieldEvaluator`, Eq. 3 with the phase accumulator, the rate limits and the
travelling offsets' clip to the room beside the wave), every combination of

* a bend gain g from ``gains``: joint i's travelling offset is g times the centreline
  bend at its current arclength, -l c(sigma_i) (held over the horizon: the body moves
  a fraction of a link in it), and
* a constant (ΔA, Δφ) pair from the grid (fractions of the output bounds),

by the head's mean centreline speed over ``horizon_s`` after ``skip_s``. Among the
near-optimal candidates (within ``near_opt_tol_m_s`` of the best) the label is the one
with the smallest (ΔA, Δφ), then the gain nearest the rule's (1.0): a label departs
from the rule only where MuJoCo says it pays. Each label is then checked on a
continuation the search did not optimise (``check_factor`` × the horizon, no skip)
against the rule's bend on the nominal wave and against no bend, and the margins are
stored.

`label_traversal` drives a privileged steering pipeline through a scene and solves at
fixed intervals; `run_bend_teacher` does that for a set of scenes (a local pool,
resumable, one JSON per scene) and summarises where the optimiser and the rule agree.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from snakeop.control.pipeline import GaitPipeline
from snakeop.core.bounds import CorrectionBounds
from snakeop.core.config import ConfigMixin
from snakeop.core.contract import SceneInfo
from snakeop.core.errors import SpecError, check_positive, check_range
from snakeop.core.provenance import code_version, package_versions, write_json_atomic
from snakeop.dynamics.passage import PassageParams
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import Scene, SceneParams, build_scene
from snakeop.experiments.parallel import make_backend
from snakeop.experiments.steer_dagger import CentrelineSteering, SteerExpertConfig, scene_kind
from snakeop.mpc_baselines.field_basis import FieldBasis, FieldEvaluator, PlantState

__all__ = ["BendTeacherConfig", "BendLabel", "BendTeacher", "label_traversal", "run_bend_teacher"]


@dataclass(frozen=True)
class BendTeacherConfig(ConfigMixin):
    """The bend teacher's search (module docstring).

    Attributes:
        gains: candidate bend gains g (>= 0); the rule's g = 1 should be among them.
        grid_amp, grid_phase: constant ΔA and Δφ as fractions of their output bounds.
        horizon_s, skip_s: the scored horizon and its unscored start (s).
        check_factor: the check continuation is this many horizons long.
        near_opt_tol_m_s: candidates within this of the best speed are near-optimal (m/s).
    """

    gains: tuple[float, ...] = (0.0, 0.5, 1.0, 1.5, 2.0)
    grid_amp: tuple[float, ...] = (-0.5, 0.0, 0.5)
    grid_phase: tuple[float, ...] = (-0.5, 0.0, 0.5)
    horizon_s: float = 3.0
    skip_s: float = 0.5
    check_factor: float = 2.0
    near_opt_tol_m_s: float = 0.001

    def __post_init__(self) -> None:
        for name in ("gains", "grid_amp", "grid_phase"):
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))
            if not getattr(self, name):
                raise SpecError(f"{name} must name at least one value")
        if not all(0.0 <= g <= 3.0 for g in self.gains):
            raise SpecError(f"gains must lie in [0, 3], got {self.gains}")
        if not all(-1.0 <= f <= 1.0 for f in (*self.grid_amp, *self.grid_phase)):
            raise SpecError("grid_amp and grid_phase are fractions of the bounds, in [-1, 1]")
        check_range("horizon_s", self.horizon_s, 0.5, 20.0)
        if not 0.0 <= self.skip_s < self.horizon_s:
            raise SpecError(f"skip_s={self.skip_s} must be in [0, horizon_s)")
        check_range("check_factor", self.check_factor, 1.0, 10.0)
        check_range("near_opt_tol_m_s", self.near_opt_tol_m_s, 0.0, 0.1)

    @property
    def n_candidates(self) -> int:
        return len(self.gains) * len(self.grid_amp) * len(self.grid_phase)


@dataclass
class BendLabel:
    """One solve: the chosen (g, ΔA, Δφ), the rule's bend, and the check's evidence."""

    gain: float
    delta_amp_rad: float
    delta_phase_rad: float
    offsets_rad: np.ndarray  # (n_joints,) the label's travelling offsets, g · unit
    unit_offsets_rad: np.ndarray  # (n_joints,) -l c(sigma_i): the rule's bend (g = 1)
    speed_m_s: float  # the label's scored speed
    rule_speed_m_s: float  # the nominal wave with the rule's bend (g = 1), same horizon
    n_near_optimal: int
    check: dict[str, float]  # progress (m) on the check continuation: label, rule, no bend
    solve_time_s: float

    @property
    def bends(self) -> bool:
        """Whether the state has a bend to steer (any joint's rule offset above 1 mrad)."""
        return bool(np.max(np.abs(self.unit_offsets_rad)) > 1e-3)

    def to_dict(self) -> dict[str, Any]:
        return {"gain": self.gain, "delta_amp_rad": self.delta_amp_rad, "delta_phase_rad": self.delta_phase_rad,
                "offsets_rad": self.offsets_rad.tolist(), "unit_offsets_rad": self.unit_offsets_rad.tolist(),
                "speed_m_s": self.speed_m_s, "rule_speed_m_s": self.rule_speed_m_s,
                "n_near_optimal": self.n_near_optimal, "check": dict(self.check), "solve_time_s": self.solve_time_s,
                "bends": self.bends}


class BendTeacher:
    """Scores (g, ΔA, Δφ) candidates from a plant state (privileged: it simulates the scene).

    Args:
        scene: the scene.
        config: the search.
        bounds: the output bounds the grid fractions refer to (the pipeline's).
        nthread: rollout threads.
    """

    name = "bend_teacher"

    def __init__(self, scene: Scene, *, config: BendTeacherConfig = BendTeacherConfig(),
                 bounds: CorrectionBounds | None = None, nthread: int = 1) -> None:
        self.scene = scene
        self.config = config
        self.bounds = bounds or CorrectionBounds()
        self.basis = FieldBasis(n_coef=1)
        n_grid = len(config.grid_amp) * len(config.grid_phase)
        self.evaluator = FieldEvaluator(scene, basis=self.basis, max_batch=max(n_grid, 3), nthread=nthread)
        ga, gp = np.meshgrid(np.asarray(config.grid_amp) * self.bounds.amp_rad,
                             np.asarray(config.grid_phase) * self.bounds.phase_rad, indexing="ij")
        self._grid = np.column_stack([ga.ravel(), gp.ravel()])  # (n_grid, 2) rad

    def _coefs(self, pairs: np.ndarray) -> np.ndarray:
        C = np.zeros((len(pairs), 3, 1))
        C[:, 0, 0] = pairs[:, 0] / self.basis.scale[0]
        C[:, 1, 0] = pairs[:, 1] / self.basis.scale[1]
        return C

    def solve(self, state: PlantState, unit_offsets_rad: np.ndarray) -> BendLabel:
        """The label for ``state``; ``unit_offsets_rad`` is -l c(sigma_i) at the state (the rule's bend)."""
        cfg = self.config
        t0 = time.perf_counter()
        unit = np.asarray(unit_offsets_rad, dtype=float)
        C = self._coefs(self._grid)
        rows = []  # (gain, grid index, speed)
        for g in cfg.gains:
            r = self.evaluator.evaluate(state, C, horizon_s=cfg.horizon_s, skip_s=cfg.skip_s,
                                        travel_offsets=np.tile(g * unit, (len(C), 1)))
            rows += [(g, j, float(v)) for j, v in enumerate(r["speed_m_s"])]
        gains = np.array([x[0] for x in rows])
        idx = np.array([x[1] for x in rows])
        v = np.array([x[2] for x in rows])
        near = np.flatnonzero(v >= v.max() - cfg.near_opt_tol_m_s)
        norm = np.hypot(self._grid[idx[near], 0] / self.bounds.amp_rad, self._grid[idx[near], 1] / self.bounds.phase_rad)
        order = np.lexsort((-v[near], np.abs(gains[near] - 1.0), np.round(norm, 12)))
        k = int(near[order[0]])
        g, pair = float(gains[k]), self._grid[idx[k]]
        rule = (gains == 1.0) & np.all(self._grid[idx] == 0.0, axis=1)  # the nominal wave with the rule's bend
        rule_v = float(v[rule][0]) if rule.any() else math.nan
        # the check: a continuation the search did not score (longer, from the state, no skip)
        H = cfg.check_factor * cfg.horizon_s
        Cc = self._coefs(np.array([pair, [0.0, 0.0], [0.0, 0.0]]))
        offs = np.stack([g * unit, unit, np.zeros_like(unit)])
        chk = self.evaluator.evaluate(state, Cc, horizon_s=H, travel_offsets=offs)["progress_m"]
        return BendLabel(gain=g, delta_amp_rad=float(pair[0]), delta_phase_rad=float(pair[1]), offsets_rad=g * unit,
                         unit_offsets_rad=unit, speed_m_s=float(v[k]), rule_speed_m_s=rule_v,
                         n_near_optimal=int(len(near)),
                         check={"label_m": float(chk[0]), "rule_m": float(chk[1]), "no_bend_m": float(chk[2]),
                                "horizon_s": H},
                         solve_time_s=time.perf_counter() - t0)


def label_traversal(params: SceneParams | PassageParams, *, config: BendTeacherConfig = BendTeacherConfig(),
                    every_s: float = 4.0, warmup_s: float = 3.0, time_limit_s: float = 45.0) -> dict[str, Any]:
    """Drive the privileged steering pipeline (`steering_privileged`: the nominal wave with
    the rule's b_0) through one scene; every ``every_s`` after ``warmup_s`` capture the
    state and solve. Returns the scene, its labels and the head's progress."""
    check_positive("every_s", every_s)
    scene = build_scene(params)
    rig = Rig(scene, seed=params.seed)
    expert = CentrelineSteering(SteerExpertConfig(gain=1.0))  # the rule's g = 1: its offsets are the unit bend
    pipe = GaitPipeline(expert, name="expert", slip_factor=expert.config.slip_factor)
    pipe.attach(rig)
    obs = rig.reset(seed=params.seed)
    pipe.reset(SceneInfo(spec=scene.snake, privileged=scene), seed=params.seed)
    teacher = BendTeacher(scene, config=config, bounds=pipe.bounds)
    labels = []
    next_t = warmup_s
    exit_s = rig.exit_distance_m
    while rig.t < time_limit_s and rig.truth()["head_s"] < exit_s:
        if rig.t >= next_t:
            state = PlantState.capture(rig, pipe.gait, nominal_stiffness_nm_per_rad=pipe.impedance.k0)
            lab = teacher.solve(state, expert.joint_offsets())
            labels.append({"t_s": rig.t, "head_s": float(rig.truth()["head_s"]), **lab.to_dict()})
            next_t += every_s
        rig.apply(pipe.step(obs))
        obs = rig.observe()
    return {"scene": params.to_dict(), "fixture": scene_kind(params), "labels": labels,
            "final_head_s": float(rig.truth()["head_s"]), "t_s": rig.t}


def _scene_task(task: dict[str, Any]) -> dict[str, Any]:
    out = Path(task["out"])
    res = label_traversal(task["scene"], config=BendTeacherConfig.from_dict(task["config"]),
                          every_s=task["every_s"], time_limit_s=task["time_limit_s"])
    write_json_atomic(out, res)
    return res


def run_bend_teacher(out: str | Path, scenes: Sequence[SceneParams | PassageParams], *,
                     config: BendTeacherConfig = BendTeacherConfig(), every_s: float = 4.0,
                     time_limit_s: float = 45.0, workers: int = 2, progress: Any = None) -> dict[str, Any]:
    """`label_traversal` over ``scenes`` (one JSON per scene in ``out``, resumable) and a summary:
    per fixture, how often the optimiser's gain equals the rule's, its mean gain in bends, and
    the check continuation's mean progress of the label, the rule and no bend (``summary.json``)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tasks = [{"out": str(out / f"scene_{i:05d}.json"), "scene": p, "config": config.to_dict(),
              "every_s": float(every_s), "time_limit_s": float(time_limit_s)}
             for i, p in enumerate(scenes) if not (out / f"scene_{i:05d}.json").exists()]
    if tasks:
        with make_backend("local", workers=workers) as backend:
            for _ in backend.map_unordered(_scene_task, tasks, progress=progress):
                pass
    results = [json.loads((out / f"scene_{i:05d}.json").read_text()) for i in range(len(scenes))]
    summary = summarise(results)
    summary.update(config=config.to_dict(), every_s=every_s, time_limit_s=time_limit_s, n_scenes=len(scenes),
                   code_version=code_version(), package_versions=package_versions())
    write_json_atomic(out / "summary.json", summary)
    return summary


def summarise(results: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Per fixture kind (and "all"), over labels in states with a bend and without."""
    groups: dict[str, list[dict]] = {}
    for r in results:
        for lab in r["labels"]:
            key = r["fixture"] if r["fixture"] in ("elbow", "arc", "s_bend") else "straight_like"
            for k in (key, "all"):
                groups.setdefault(k, []).append(lab)
    out: dict[str, Any] = {"groups": {}}
    for k, labs in sorted(groups.items()):
        bend = [x for x in labs if x["bends"]]
        row: dict[str, Any] = {"n_labels": len(labs), "n_bend_states": len(bend),
                               "mean_solve_s": float(np.mean([x["solve_time_s"] for x in labs]))}
        if bend:
            g = np.array([x["gain"] for x in bend])
            row.update(rule_gain_share=float(np.mean(g == 1.0)), mean_gain=float(g.mean()),
                       gain_hist={f"{v:g}": int(np.sum(g == v)) for v in sorted(set(g.tolist()))},
                       check_label_m=float(np.mean([x["check"]["label_m"] for x in bend])),
                       check_rule_m=float(np.mean([x["check"]["rule_m"] for x in bend])),
                       check_no_bend_m=float(np.mean([x["check"]["no_bend_m"] for x in bend])),
                       label_beats_rule_share=float(np.mean([x["check"]["label_m"] > x["check"]["rule_m"] + 1e-3
                                                             for x in bend])))
        straight = [x for x in labs if not x["bends"]]
        if straight:
            row["straight_zero_bend_share"] = float(np.mean([np.max(np.abs(x["offsets_rad"])) == 0.0 for x in straight]))
            row["mean_delta_amp_rad"] = float(np.mean([x["delta_amp_rad"] for x in straight]))
            row["mean_delta_phase_rad"] = float(np.mean([x["delta_phase_rad"] for x in straight]))
        out["groups"][k] = row
    return out
