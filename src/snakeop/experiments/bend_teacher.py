"""A teacher that optimises the curvature channel together with ΔA, Δφ and Δk (privileged).

The steering DAgger's labels for b(s) come from a rule, b_i = -g l c(sigma_i) with
g = 1 (`snakeop.experiments.steer_dagger`). This teacher asks MuJoCo instead: from a
captured plant state it scores, by batched `mujoco.rollout` through the controllers'
own gait (`FieldEvaluator`, Eq. 3 with the phase accumulator, the rate limits and the
travelling offsets' clip to the room beside the wave), every combination of

* a bend gain g from ``gains``: joint i's travelling offset is g times the centreline
  bend at its current arclength, -l c(sigma_i) (held over the horizon: the body moves
  a fraction of a link in it), and
* a constant (ΔA, Δφ, Δk) triple from the grid (fractions of the output bounds),

by the head's mean centreline speed over ``horizon_s`` after ``skip_s``. Among the
near-optimal candidates (within ``near_opt_tol_m_s`` of the best) the label is the one
with the smallest (ΔA, Δφ, Δk) (in bound fractions), then the gain nearest the rule's
(1.0): a label departs from the rule only where MuJoCo says it pays. Each label is then
checked on a continuation the search did not optimise (``check_factor`` × the horizon,
no skip) against the rule's bend on the nominal wave and against no bend; it is
*accepted* when it makes at least the progress of both there.

`label_traversal` drives a pipeline through a scene and solves at fixed intervals: the
privileged steering pipeline (the nominal wave with the rule's b_0), or a steering
student's checkpoint (on-policy: DAgger, the teacher labels the states the student
visits). With ``record`` it also keeps the student's field window at each solve (the
window *before* the label acts) and the label as output fields, U = (ΔA, Δφ, Δk
constant, b(s) = the label's bend on the body grid). `run_bend_teacher` does that for a
set of scenes (a local pool, resumable, one JSON and one .npz per scene) and summarises
where the optimiser and the rule agree; `bend_training_set` turns recorded scenes into
an `OperatorDataset`.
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
from snakeop.core.spec import SnakeSpec
from snakeop.dynamics.passage import PassageParams
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import Scene, SceneParams, build_scene
from snakeop.experiments.parallel import make_backend
from snakeop.experiments.steer_dagger import (CentrelineSteering, SteerExpertConfig, distilled_training_set,
                                              extend_scene_context, scene_kind)
from snakeop.mpc_baselines.field_basis import FieldBasis, FieldEvaluator, PlantState
from snakeop.operator.checkpoint import load_checkpoint
from snakeop.operator.fields import Calibration, FieldBuilder, body_grid, interpolation_matrix
from snakeop.operator.policies import FieldPolicy
from snakeop.operator.model import OperatorConfig
from snakeop.operator.recurrent import RecurrentConfig, joint_body_s
from snakeop.operator.train import OperatorDataset, TrainConfig, merge_training_sets, train_operator, train_recurrent

__all__ = ["BendTeacherConfig", "BendLabel", "BendTeacher", "Traversal", "label_traversal", "run_per_scene", "label_fields", "run_bend_teacher",
           "bend_training_set", "train_on_bend_labels"]


@dataclass(frozen=True)
class BendTeacherConfig(ConfigMixin):
    """The bend teacher's search (module docstring).

    Attributes:
        gains: candidate bend gains g (>= 0); the rule's g = 1 should be among them.
        grid_amp, grid_phase, grid_impedance: constant ΔA, Δφ and Δk as fractions of their
            output bounds (every combination with every gain is scored).
        horizon_s, skip_s: the scored horizon and its unscored start (s).
        check_factor: the check continuation is this many horizons long.
        near_opt_tol_m_s: candidates within this of the best speed are near-optimal (m/s).
    """

    gains: tuple[float, ...] = (0.0, 0.5, 1.0, 1.5, 2.0)
    grid_amp: tuple[float, ...] = (-0.5, 0.0, 0.5)
    grid_phase: tuple[float, ...] = (-0.5, 0.0, 0.5)
    grid_impedance: tuple[float, ...] = (-0.5, 0.0, 0.5)
    horizon_s: float = 3.0
    skip_s: float = 0.5
    check_factor: float = 2.0
    near_opt_tol_m_s: float = 0.001

    def __post_init__(self) -> None:
        for name in ("gains", "grid_amp", "grid_phase", "grid_impedance"):
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))
            if not getattr(self, name):
                raise SpecError(f"{name} must name at least one value")
        if not all(0.0 <= g <= 3.0 for g in self.gains):
            raise SpecError(f"gains must lie in [0, 3], got {self.gains}")
        if not all(-1.0 <= f <= 1.0 for f in (*self.grid_amp, *self.grid_phase, *self.grid_impedance)):
            raise SpecError("grid_amp, grid_phase and grid_impedance are fractions of the bounds, in [-1, 1]")
        check_range("horizon_s", self.horizon_s, 0.5, 20.0)
        if not 0.0 <= self.skip_s < self.horizon_s:
            raise SpecError(f"skip_s={self.skip_s} must be in [0, horizon_s)")
        check_range("check_factor", self.check_factor, 1.0, 10.0)
        check_range("near_opt_tol_m_s", self.near_opt_tol_m_s, 0.0, 0.1)

    @property
    def n_candidates(self) -> int:
        return len(self.gains) * len(self.grid_amp) * len(self.grid_phase) * len(self.grid_impedance)


@dataclass
class BendLabel:
    """One solve: the chosen (g, ΔA, Δφ, Δk), the rule's bend, and the check's evidence."""

    gain: float
    delta_amp_rad: float
    delta_phase_rad: float
    delta_impedance: float
    offsets_rad: np.ndarray  # (n_joints,) the label's travelling offsets, g · unit
    unit_offsets_rad: np.ndarray  # (n_joints,) -l c(sigma_i): the rule's bend (g = 1)
    speed_m_s: float  # the label's scored speed
    rule_speed_m_s: float  # the nominal wave with the rule's bend (g = 1), same horizon
    n_near_optimal: int
    check: dict[str, float]  # progress (m) on the check continuation: label, rule, no bend
    solve_time_s: float

    @property
    def accepted(self) -> bool:
        """The check continuation: the label makes at least the progress of the rule's bend
        and of no bend (both on the nominal wave)."""
        return bool(self.check["label_m"] >= max(self.check["rule_m"], self.check["no_bend_m"]))

    @property
    def bends(self) -> bool:
        """Whether the state has a bend to steer (any joint's rule offset above 1 mrad)."""
        return bool(np.max(np.abs(self.unit_offsets_rad)) > 1e-3)

    def to_dict(self) -> dict[str, Any]:
        return {"gain": self.gain, "delta_amp_rad": self.delta_amp_rad, "delta_phase_rad": self.delta_phase_rad,
                "delta_impedance": self.delta_impedance, "accepted": self.accepted,
                "offsets_rad": self.offsets_rad.tolist(), "unit_offsets_rad": self.unit_offsets_rad.tolist(),
                "speed_m_s": self.speed_m_s, "rule_speed_m_s": self.rule_speed_m_s,
                "n_near_optimal": self.n_near_optimal, "check": dict(self.check), "solve_time_s": self.solve_time_s,
                "bends": self.bends}


class BendTeacher:
    """Scores (g, ΔA, Δφ, Δk) candidates from a plant state (privileged: it simulates the scene).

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
        self._unit = np.asarray(self.bounds.magnitudes)  # a grid fraction of 1, per channel (ΔA, Δφ, Δk)
        grid = np.meshgrid(np.asarray(config.grid_amp), np.asarray(config.grid_phase),
                           np.asarray(config.grid_impedance), indexing="ij")
        self._grid = np.column_stack([g.ravel() for g in grid]) * self._unit  # (n_grid, 3): ΔA, Δφ (rad), Δk
        self.evaluator = FieldEvaluator(scene, basis=self.basis, max_batch=max(len(self._grid), 3), nthread=nthread)

    def _coefs(self, triples: np.ndarray) -> np.ndarray:
        C = np.zeros((len(triples), 3, 1))
        C[:, :, 0] = triples / np.asarray(self.basis.scale)
        return C

    def solve(self, state: PlantState, unit_offsets_rad: np.ndarray) -> BendLabel:
        """The label for ``state``; ``unit_offsets_rad`` is -l c(sigma_i) at the state (the rule's bend)."""
        cfg = self.config
        t0 = time.perf_counter()
        unit = np.asarray(unit_offsets_rad, dtype=float)
        C = self._coefs(self._grid)
        rows = []  # (gain, grid index, speed)
        # no bend at the state (`BendLabel.bends` False: every rule offset <= 1 mrad): the
        # gains' rollouts differ by at most a milliradian of held offset, so only the
        # rule's gain is scored (the tie-break's choice among equal speeds anyway)
        straight = not np.max(np.abs(unit)) > 1e-3
        for g in ((1.0,) if straight else cfg.gains):
            r = self.evaluator.evaluate(state, C, horizon_s=cfg.horizon_s, skip_s=cfg.skip_s,
                                        travel_offsets=np.tile(g * unit, (len(C), 1)))
            rows += [(g, j, float(v)) for j, v in enumerate(r["speed_m_s"])]
        gains = np.array([x[0] for x in rows])
        idx = np.array([x[1] for x in rows])
        v = np.array([x[2] for x in rows])
        near = np.flatnonzero(v >= v.max() - cfg.near_opt_tol_m_s)
        norm = np.linalg.norm(self._grid[idx[near]] / self._unit, axis=1)  # the correction in bound fractions
        order = np.lexsort((-v[near], np.abs(gains[near] - 1.0), np.round(norm, 12)))
        k = int(near[order[0]])
        g, triple = float(gains[k]), self._grid[idx[k]]
        rule = (gains == 1.0) & np.all(self._grid[idx] == 0.0, axis=1)  # the nominal wave with the rule's bend
        rule_v = float(v[rule][0]) if rule.any() else math.nan
        # the check: a continuation the search did not score (longer, from the state, no skip)
        H = cfg.check_factor * cfg.horizon_s
        Cc = self._coefs(np.array([triple, np.zeros(3), np.zeros(3)]))
        offs = np.stack([g * unit, unit, np.zeros_like(unit)])
        chk = self.evaluator.evaluate(state, Cc, horizon_s=H, travel_offsets=offs)["progress_m"]
        return BendLabel(gain=g, delta_amp_rad=float(triple[0]), delta_phase_rad=float(triple[1]),
                         delta_impedance=float(triple[2]), offsets_rad=g * unit,
                         unit_offsets_rad=unit, speed_m_s=float(v[k]), rule_speed_m_s=rule_v,
                         n_near_optimal=int(len(near)),
                         check={"label_m": float(chk[0]), "rule_m": float(chk[1]), "no_bend_m": float(chk[2]),
                                "horizon_s": H},
                         solve_time_s=time.perf_counter() - t0)


class Traversal:
    """A steering pipeline driving one scene, captured at fixed intervals for a teacher.

    Args:
        params: the scene.
        driver: None: the privileged steering pipeline (`steering_privileged`: the nominal
            wave with the rule's b_0); else a steering checkpoint (operator) that drives
            blind while the rule (g = 1) only reads the geometry for the labels.

    Attributes: ``scene``, ``rig``, ``pipe`` (the driving pipeline), ``rule`` (the
    `CentrelineSteering` whose `joint_offsets` are the unit bend -l c(sigma_i)).
    """

    def __init__(self, params: SceneParams | PassageParams, *, driver: str | Path | None = None) -> None:
        self.scene = scene = build_scene(params)
        self.rig = rig = Rig(scene, seed=params.seed)
        self.rule = rule = CentrelineSteering(SteerExpertConfig(gain=1.0))  # g = 1: its offsets are the unit bend
        if driver is None:
            self.pipe = GaitPipeline(rule, name="expert", slip_factor=rule.config.slip_factor)
            self.pipe.attach(rig)
        else:
            pol = FieldPolicy(driver, kind="operator", spec=scene.snake, backend="fast", name="student")
            if not pol.steers:
                raise SpecError(f"driver {driver} has no curvature channel (steer=False)")
            self.pipe = GaitPipeline(pol, name="student", slip_factor=rule.config.slip_factor)
            rule.attach(rig)
        self.driver_name = "steering_privileged" if driver is None else Path(driver).name
        self._obs = rig.reset(seed=params.seed)
        info = SceneInfo(spec=scene.snake, privileged=scene)
        self.pipe.reset(info if driver is None else SceneInfo(spec=scene.snake), seed=params.seed)
        if driver is not None:
            rule.reset(info, seed=params.seed)

    def captures(self, *, every_s: float, warmup_s: float, time_limit_s: float, on_tick=None):
        """Drive until the exit or ``time_limit_s``; every ``every_s`` after ``warmup_s`` yield
        (the `PlantState`, the rule's unit bend at it). ``on_tick(obs)`` sees every observation
        before the tick's command (a field window, say)."""
        rig, pipe = self.rig, self.pipe
        next_t = warmup_s
        exit_s = rig.exit_distance_m
        obs = self._obs
        while rig.t < time_limit_s and rig.truth()["head_s"] < exit_s:
            if on_tick is not None:
                on_tick(obs)
            if rig.t >= next_t:
                yield (PlantState.capture(rig, pipe.gait, nominal_stiffness_nm_per_rad=pipe.impedance.k0),
                       self.rule.joint_offsets())
                next_t += every_s
            rig.apply(pipe.step(obs))
            obs = rig.observe()
        self._obs = obs


def label_traversal(params: SceneParams | PassageParams, *, config: BendTeacherConfig = BendTeacherConfig(),
                    every_s: float = 4.0, warmup_s: float = 3.0, time_limit_s: float = 45.0,
                    driver: str | Path | None = None, record: str | Path | None = None) -> dict[str, Any]:
    """Drive a pipeline through one scene; every ``every_s`` after ``warmup_s`` capture the
    state and solve. Returns the scene, its labels and the head's progress.

    Args:
        driver: None: the privileged steering pipeline (`steering_privileged`: the nominal
            wave with the rule's b_0); else a steering checkpoint (operator) that drives.
        record: a checkpoint whose field layout and calibration the windows are recorded
            in (the driver's when it is one); None records nothing. The windows and the
            label fields come back under ``"arrays"`` (X (n, C, S, T), U (n, 4, S)).
    """
    check_positive("every_s", every_s)
    trav = Traversal(params, driver=driver)
    scene, rig, pipe, rule = trav.scene, trav.rig, trav.pipe, trav.rule
    fields = to_grid = None
    X: list[np.ndarray] = []
    U: list[np.ndarray] = []
    if record is not None:
        ck = load_checkpoint(record, spec=scene.snake)
        cal_path = Path(record) / "calibration.json"
        cal = Calibration.load(cal_path) if cal_path.exists() else Calibration.default(scene.snake)
        fields = FieldBuilder(scene.snake, cal, n_s=ck.config.n_s, window=ck.config.window)
        to_grid = interpolation_matrix(joint_body_s(scene.snake.n_joints), body_grid(ck.config.n_s))
    teacher = BendTeacher(scene, config=config, bounds=pipe.bounds)
    labels = []
    for state, unit in trav.captures(every_s=every_s, warmup_s=warmup_s, time_limit_s=time_limit_s,
                                     on_tick=None if fields is None else fields.update):
        lab = teacher.solve(state, unit)
        labels.append({"t_s": rig.t, "head_s": float(rig.truth()["head_s"]), **lab.to_dict()})
        if fields is not None and fields.n_updates >= fields.window:
            X.append(fields.window_view().copy())
            U.append(label_fields(lab, to_grid))
    out = {"scene": params.to_dict(), "fixture": scene_kind(params), "labels": labels,
           "final_head_s": float(rig.truth()["head_s"]), "t_s": rig.t, "driver": trav.driver_name}
    if record is not None:
        n_s = to_grid.shape[0]
        out["arrays"] = {"X": np.stack(X) if X else np.zeros((0, *fields.shape), np.float32),
                         "U": np.stack(U) if U else np.zeros((0, 4, n_s), np.float32)}
    return out


def label_fields(label: BendLabel, to_grid: np.ndarray) -> np.ndarray:
    """A label as the operator's four output fields on the body grid (4, S) float32.

    A rejected label (`BendLabel.accepted` False) becomes the rule's: its bend (g = 1) on
    the nominal wave (ΔA = Δφ = Δk = 0), the reference it did not beat on the check.
    """
    u = np.zeros((4, to_grid.shape[0]), np.float32)
    if label.accepted:
        u[0], u[1], u[2] = label.delta_amp_rad, label.delta_phase_rad, label.delta_impedance
        u[3] = to_grid @ label.offsets_rad
    else:
        u[3] = to_grid @ label.unit_offsets_rad
    return u


def _scene_task(task: dict[str, Any]) -> dict[str, Any]:
    out = Path(task["out"])
    res = label_traversal(task["scene"], config=BendTeacherConfig.from_dict(task["config"]),
                          every_s=task["every_s"], warmup_s=task.get("warmup_s", 3.0),
                          time_limit_s=task["time_limit_s"], driver=task.get("driver"),
                          record=task.get("record"))
    arrays = res.pop("arrays", None)
    if arrays is not None:  # the windows first: a scene counts as done once its JSON exists
        tmp = out.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, **arrays)
        tmp.replace(out.with_suffix(".npz"))
    write_json_atomic(out, res)
    return res


def run_per_scene(out: Path, scenes: Sequence[Any], fn: Any, common: dict[str, Any], *, workers: int,
                  progress: Any = None) -> list[dict[str, Any]]:
    """Run ``fn`` on ``{"out": <scene file>, "scene": params, **common}`` for every scene whose
    JSON (``scene_{i:05d}.json`` in ``out``) does not exist yet, on a local pool (``fn``
    writes it), then read every scene's JSON back in order: a killed run resumes."""
    out.mkdir(parents=True, exist_ok=True)
    files = [out / f"scene_{i:05d}.json" for i in range(len(scenes))]
    tasks = [{"out": str(f), "scene": p, **common} for f, p in zip(files, scenes) if not f.exists()]
    if tasks:
        with make_backend("local", workers=workers) as backend:
            for _ in backend.map_unordered(fn, tasks, progress=progress):
                pass
    return [json.loads(f.read_text()) for f in files]


def run_bend_teacher(out: str | Path, scenes: Sequence[SceneParams | PassageParams], *,
                     config: BendTeacherConfig = BendTeacherConfig(), every_s: float = 4.0, warmup_s: float = 3.0,
                     time_limit_s: float = 45.0, workers: int = 2, progress: Any = None,
                     driver: str | Path | None = None, record: str | Path | None = None) -> dict[str, Any]:
    """`label_traversal` over ``scenes`` (one JSON per scene in ``out``, and with ``record``
    one .npz of windows and label fields; resumable) and a summary: per fixture, how often
    the optimiser's gain equals the rule's, its mean gain in bends, the accepted share, and
    the check continuation's mean progress of the label, the rule and no bend (``summary.json``)."""
    out = Path(out)
    rec = None if record is None else str(record)
    results = run_per_scene(out, scenes, _scene_task,
                            {"config": config.to_dict(), "every_s": float(every_s), "warmup_s": float(warmup_s),
                             "time_limit_s": float(time_limit_s), "driver": None if driver is None else str(driver),
                             "record": rec}, workers=workers, progress=progress)
    summary = summarise(results)
    summary.update(config=config.to_dict(), every_s=every_s, warmup_s=warmup_s, time_limit_s=time_limit_s,
                   n_scenes=len(scenes),
                   driver="steering_privileged" if driver is None else Path(driver).name,
                   code_version=code_version(), package_versions=package_versions())
    write_json_atomic(out / "summary.json", summary)
    return summary


def bend_training_set(directories: Sequence[str | Path]) -> tuple[OperatorDataset, dict[str, Any]]:
    """The recorded scenes of `run_bend_teacher` (``record``) as an `OperatorDataset`.

    Returns the dataset (context: fixture, clearance, friction, scene id) and its counts:
    labels (one window each), accepted labels, scenes.
    """
    xs, us, ctx = [], [], {}
    n_acc = n_lab = n_scenes = 0
    for d in directories:
        for f in sorted(Path(d).glob("scene_*.npz")):
            if f.name.endswith(".tmp.npz") or not f.with_suffix(".json").exists():
                continue
            meta = json.loads(f.with_suffix(".json").read_text())
            with np.load(f, allow_pickle=False) as z:
                x, u = z["X"], z["U"]
            n_scenes += 1
            if not len(x):
                continue
            labs = meta["labels"][len(meta["labels"]) - len(x):]  # the recorded ones (a full window)
            n_lab += len(x)
            n_acc += sum(bool(lb["accepted"]) for lb in labs)
            xs.append(x)
            us.append(u)
            extend_scene_context(ctx, meta, f"{Path(d).name}/{f.stem}", len(x))
    if not xs:
        raise SpecError(f"no recorded bend labels in {', '.join(str(d) for d in directories)}")
    info = {"n_labels": n_lab, "n_windows": n_lab, "n_accepted": n_acc, "n_scenes": n_scenes,
            "label_source": "bend teacher (g, ΔA, Δφ, Δk scored in MuJoCo; rejected labels -> the rule's)"}
    return OperatorDataset(np.concatenate(xs), np.concatenate(us), {k: np.asarray(v) for k, v in ctx.items()}), info


def summarise(results: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Per fixture kind (and "all"), over labels in states with a bend and without."""
    groups: dict[str, list[dict]] = {}
    for r in results:
        for lab in r["labels"]:
            key = r["fixture"].removesuffix("_blocks")
            key = key if key in ("elbow", "arc", "s_bend") else "straight_like"
            for k in (key, "all"):
                groups.setdefault(k, []).append(lab)
    out: dict[str, Any] = {"groups": {}}
    for k, labs in sorted(groups.items()):
        bend = [x for x in labs if x["bends"]]
        row: dict[str, Any] = {"n_labels": len(labs), "n_bend_states": len(bend),
                               "mean_solve_s": float(np.mean([x["solve_time_s"] for x in labs]))}
        if all("accepted" in x for x in labs):  # labels of a run before Δk and acceptance have neither
            row["accepted_share"] = float(np.mean([x["accepted"] for x in labs]))
            row["mean_delta_impedance"] = float(np.mean([x["delta_impedance"] for x in labs]))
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


#: How the steering rounds' ΔA/Δφ/Δk channels enter `train_on_bend_labels`.
ROUND_CORRECTIONS = ("unlabelled", "zero", "straight_zero")
_ROUND_SOURCES = {"unlabelled": "privileged centreline expert (b; ΔA, Δφ, Δk unlabelled)",
                  "zero": "privileged centreline expert (b), zero (ΔA, Δφ, Δk)",
                  "straight_zero": "privileged centreline expert (b; ΔA, Δφ, Δk zero without a bend, else unlabelled)"}


def train_on_bend_labels(out: str | Path, *, steer_rounds: Sequence[str | Path], bend_dirs: Sequence[str | Path],
                         init_from: str | Path, base_operator: str | Path, epochs: int = 8, bend_share: float = 0.25,
                         round_corrections: str = "unlabelled", seed: int = 20261218) -> dict[str, Any]:
    """Refine a steering student (operator or GRU) on a steering DAgger's rounds plus bend-teacher labels.

    The rounds' windows keep their b(s) labels (the rule's); their ΔA/Δφ/Δk channels are
    ``round_corrections`` "unlabelled" (masked out of the loss: those rounds never asked
    what the corrections should be, so only the bend teacher, which scored them, labels
    them), "zero" (labelled 0, as the channel-alone student was trained) or
    "straight_zero" (labelled 0 in windows whose rule bend is nowhere above 1 mrad, where
    the bend teacher's own labels are the nominal wave, and unlabelled in bends). The bend
    labels (`bend_training_set`) are weighted so that they carry ``bend_share`` of the
    total sample weight. ``init_from`` is the steering checkpoint refined (its kind decides
    which model trains), ``base_operator`` the plain checkpoint the rounds were distilled
    from. Writes ``out/<kind>`` and returns the data counts stored in its metadata.
    """
    check_range("bend_share", bend_share, 0.0, 0.95, lo_open=True)
    check_positive("epochs", epochs)
    if round_corrections not in ROUND_CORRECTIONS:
        raise SpecError(f"round_corrections={round_corrections!r} must be one of {', '.join(ROUND_CORRECTIONS)}")
    spec = SnakeSpec()
    dart, dart_info = distilled_training_set(list(steer_rounds), base_operator, corrections="zero")
    bend, bend_info = bend_training_set(bend_dirs)
    n_d, n_b = len(dart.X), len(bend.X)
    w_b = bend_share / (1.0 - bend_share) * n_d / n_b  # total bend weight : total round weight
    dart.weights = np.ones(n_d, np.float32)
    bend.weights = np.full(n_b, w_b, np.float32)
    if round_corrections != "zero":
        mask = np.ones((n_d, 4), np.float32)
        bends = np.max(np.abs(dart.U[:, 3]), axis=1) > 1e-3  # the window's rule bend (BendLabel.bends)
        mask[bends if round_corrections == "straight_zero" else slice(None), :3] = 0.0
        dart.channel_mask = mask
    ds = merge_training_sets(dart, bend)
    del dart
    init = load_checkpoint(init_from, spec=spec)
    if not init.config.steers:
        raise SpecError(f"{init_from} has no curvature channel (steer=False): refine a steering checkpoint")
    info = {"n_windows": n_d + n_b, "n_labels": n_d + n_b, "n_scenes": dart_info["n_scenes"] + bend_info["n_scenes"],
            "n_bend_labels": n_b, "n_bend_accepted": bend_info["n_accepted"], "bend_weight": float(w_b),
            "bend_share": float(bend_share), "round_corrections": round_corrections,
            "label_source": _ROUND_SOURCES[round_corrections] + " + " + bend_info["label_source"],
            "rounds": dart_info["rounds"] + [Path(d).name for d in bend_dirs],
            "init_from": Path(init_from).name}
    out = Path(out)
    tc = TrainConfig(epochs=int(epochs))
    if init.kind == "operator":
        train_operator(ds, OperatorConfig.from_dict(init.config.to_dict()), seed=seed, out_dir=out, train=tc,
                       spec=spec, data_info=info, init_from=init_from)
    else:
        train_recurrent(ds, RecurrentConfig.from_dict(init.config.to_dict()), seed=seed, out_dir=out, train=tc,
                        spec=spec, data_info=info, init_from=init_from)
    cal = Path(init_from) / "calibration.json"
    if cal.exists():
        (out / init.kind / "calibration.json").write_text(cal.read_text())
    write_json_atomic(out / f"bend_train_{init.kind}.json", info | {"epochs": int(epochs), "seed": seed,
                                                        "code_version": code_version()})
    return info
