"""Eq. 4 in closed loop: reward-weighted regression (RWR) from the imitation checkpoint.

    collect_rwr("data/rwr", FinetuneConfig(n_episodes=100), checkpoint="data/train/operator")
    finetune("data/train/operator", ["data/dagger/round0/data", ..., "data/rwr"], "data/ft")

Imitation fits the teacher; this step improves the student on the task's own return, in
the deployed pipeline (supervisor, Eq. 3, impedance map, projection), from states the
student itself visits. Each *probe* is a state of a student-driven episode: the rig and
the pipeline are snapshotted (`Rig.get_state`, `GaitPipeline.get_state`: the
continuation is bit-identical, sensor noise included), and the next ``segment_s`` is
run ``n_perturb + 1`` times from it: once as the student drives (the reference) and
``n_perturb`` times with a constant exploration offset ε_k ~ N(0, σ) on its
(ΔA, Δφ, Δk) output. Each branch's return is the Gym environment's reward summed over
the segment,

    R = Δs_head − w_e · E_electrical   (m; w_e = ``energy_weight``, the env's default),

so the advantage A_k = R_k − R_0 is paired (same state, same noise). The probe's
training pair is the window before the probe → the RWR target

    u* = Σ_k softmax(A / β)_k · clip(u_0 + ε_k),   ε_0 = 0,

a return-weighted mean of the tried fields around the student's own output u_0 (its
field on the body grid at the probe tick). The episode then goes on from the
reference branch's end, so the next probe is again a state of the student's own.

`finetune` continues training the imitation checkpoint (same architecture, its weights
as the start) on the imitation pairs plus these pairs, with a lower learning rate.
Rollouts run through the shared parallel backend (workers rebuild scenes from
parameters) into a resumable dataset of the target-field schema (``solver_status``
``"rwr"``; ``check_progress_label_m`` the best branch's return, the baselines the
reference's return twice).
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from snakeop.control.registry import make_controller
from snakeop.core.contract import Corrections, SceneInfo
from snakeop.core.errors import SpecError, check_positive
from snakeop.core.spec import SnakeSpec
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import build_scene
from snakeop.experiments.parallel import make_backend
from snakeop.experiments.targets import (
    S_GRID, TargetsConfig, episode_context, sample_episode_scene, scale_config, targets_schema,
)
from snakeop.operator.checkpoint import load_checkpoint
from snakeop.operator.dataset import DatasetWriter, observation_window, stack_samples
from snakeop.operator.workflow import train_from_datasets

__all__ = ["FinetuneConfig", "collect_rwr", "rwr_episode", "rwr_target", "finetune"]


@dataclass(frozen=True)
class FinetuneConfig:
    """Settings of an RWR collection (stored in the dataset manifest).

    Attributes:
        n_episodes: student-driven episodes (randomised scenes, = dataset chunks).
        seed: base seed (episode k: scenes as `sample_episode_scene` draws them with this seed).
        probes_per_episode: probes per episode (each after a full input window).
        segment_s: length of every branch (s).
        n_perturb: perturbed branches per probe (besides the reference).
        sigma: exploration std of the constant (ΔA rad, Δφ rad, Δk) offsets.
        energy_weight: w_e of the return (m per J of electrical energy).
        beta_m: RWR temperature (m of return).
        warmup_s: student driving before the first probe (range, s).
        scenes: the scene distribution (fixtures, κ range, frictions, bends, payloads) and
            the raw window kept, as in the labels-at-scale preset.
    """

    n_episodes: int = 60
    seed: int = 0
    probes_per_episode: int = 4
    segment_s: float = 2.0
    n_perturb: int = 3
    sigma: tuple[float, float, float] = (0.08, 0.25, 0.3)
    energy_weight: float = 1e-4
    beta_m: float = 0.005
    warmup_s: tuple[float, float] = (1.5, 3.0)
    scenes: TargetsConfig = field(default_factory=scale_config)

    def __post_init__(self) -> None:
        for name in ("n_episodes", "probes_per_episode", "n_perturb"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise SpecError(f"{name}={v!r} must be an integer >= 1")
        check_positive("segment_s", self.segment_s)
        check_positive("beta_m", self.beta_m)
        if len(self.sigma) != 3 or not all(math.isfinite(s) and s >= 0 for s in self.sigma):
            raise SpecError(f"sigma={self.sigma!r} must be three stds >= 0 (ΔA rad, Δφ rad, Δk)")
        if not (math.isfinite(self.energy_weight) and self.energy_weight >= 0):
            raise SpecError(f"energy_weight={self.energy_weight!r} must be >= 0")

    def manifest_config(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("n_episodes")
        return d


def rwr_target(u0: np.ndarray, eps: np.ndarray, returns: np.ndarray, beta_m: float,
               bounds: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """The RWR target field and the branch weights.

    Args:
        u0: the student's field (3, S) at the probe tick.
        eps: (K + 1, 3) constant offsets, row 0 zero (the reference).
        returns: (K + 1,) branch returns (m).
        beta_m: temperature.
        bounds: (3,) output bounds; every tried field is clipped to them.
    """
    eps = np.asarray(eps, float)
    r = np.asarray(returns, float)
    if eps.shape[0] != r.shape[0] or not np.all(eps[0] == 0):
        raise ValueError("eps and returns must match and eps[0] must be the reference (zero)")
    z = (r - r.max()) / beta_m
    w = np.exp(z)
    w /= w.sum()
    b = np.asarray(bounds, float)[:, None]
    fields = np.clip(np.asarray(u0, float)[None] + eps[:, :, None], -b, b)
    return np.einsum("k,kcs->cs", w, fields), w


class _Explore:
    """The student in the pipeline's policy slot, plus a constant offset on its output."""

    name = "student_explore"
    privileged = False

    def __init__(self, student) -> None:
        self.student = student
        self.bounds = student.bounds
        self.eps = np.zeros(3)

    def reset(self, info: SceneInfo, *, seed: int = 0) -> None:
        self.student.reset(info, seed=seed)

    def __call__(self, obs) -> Corrections:
        u = self.student(obs)
        if not self.eps.any():
            return u
        e = self.eps
        return Corrections(u.amp + e[0], u.phase + e[1], u.impedance + e[2], timing=u.timing)

    def get_state(self) -> dict:
        return {"student": self.student.get_state(), "eps": self.eps.copy()}

    def set_state(self, state: dict) -> None:
        self.student.set_state(state["student"])
        self.eps = state["eps"].copy()


def rwr_episode(task: dict) -> dict:
    """One student-driven episode with its probes (worker function: plain data in, arrays out)."""
    cfg: FinetuneConfig = task["config"]
    ep = int(task["episode"])
    spec = SnakeSpec.from_dict(task["spec"])
    sc = replace(cfg.scenes, seed=cfg.seed)
    params, phase0 = sample_episode_scene(sc, ep, spec)
    scene = build_scene(params, spec)
    rng = np.random.default_rng([cfg.seed, ep, 7])
    rig = Rig(scene, seed=cfg.seed + ep)
    pipe = make_controller("gano", spec, checkpoint=task["checkpoint"])
    student = pipe.policy
    pol = _Explore(student)
    pipe.policy = pol
    obs = rig.reset(seed=cfg.seed + ep)
    pipe.reset(SceneInfo(spec=spec), seed=ep)
    pipe.gait.reset(phase0_rad=phase0, start_amplitude_rad=0.0)
    W = sc.window_ticks
    hist: deque = deque(maxlen=W)
    n_seg = int(round(cfg.segment_s / spec.control_period_s))
    bounds = np.asarray(student.bounds.magnitudes, float)
    ctx = episode_context(params, scene, phase0)
    samples: list[dict] = []

    def tick():
        nonlocal obs
        hist.append(obs)
        rig.apply(pipe.step(obs))
        obs = rig.observe()

    warm = float(rng.uniform(*cfg.warmup_s))
    while rig.t < warm or len(hist) < W:
        tick()
    s_start, t_start = float(rig.truth()["head_s"]), rig.t
    for j in range(cfg.probes_per_episode):
        window = observation_window(list(hist))
        t_probe, s_probe = rig.t, float(rig.truth()["head_s"])
        snap = (rig.get_state(), pipe.get_state(), obs, list(hist))
        eps = np.zeros((cfg.n_perturb + 1, 3))
        eps[1:] = rng.normal(0.0, 1.0, (cfg.n_perturb, 3)) * np.asarray(cfg.sigma)
        returns = np.zeros(cfg.n_perturb + 1)
        u0 = None
        # perturbed branches first, the reference last: the episode continues from its end
        for k in [*range(1, cfg.n_perturb + 1), 0]:
            rig.set_state(snap[0])
            pipe.set_state(snap[1])
            obs = snap[2]
            hist.clear()
            hist.extend(snap[3])
            pol.eps = eps[k]
            s0, e0 = float(rig.truth()["head_s"]), rig.energy_j
            tick()
            if k == 0:
                u0 = np.array(student.last_field, dtype=float)  # the student's own field at the probe
            for _ in range(n_seg - 1):
                tick()
            returns[k] = float(rig.truth()["head_s"]) - s0 - cfg.energy_weight * (rig.energy_j - e0)
        target, w = rwr_target(u0, eps, returns, cfg.beta_m, bounds)
        rec = dict(ctx)
        rec.update(window)
        rec.update({
            "target_u": _to_grid(target).astype(np.float32), "solver_status": b"rwr", "solver_code": 0,
            "solver_iterations": cfg.n_perturb + 1, "solver_objective": float(returns @ w),
            "solver_time_s": 0.0, "accepted": True,
            "check_progress_label_m": float(returns.max()),
            "check_progress_baseline_m": np.array([returns[0], returns[0]]),
            "dagger_round": -1, "label_id": ep * 1000 + j, "ctx_time_s": t_probe,
            "ctx_head_progress_m": s_probe,
            "executing_label": False, "on_policy": True, "behaviour": 2,
        })
        samples.append(rec)
    progress = {"head_progress_m": float(rig.truth()["head_s"]) - s_start, "duration_s": rig.t - t_start}
    return {"episode": ep, "samples": samples, "scene": params.to_dict(), "progress": progress}


def _to_grid(u: np.ndarray) -> np.ndarray:
    """The student's field (3, n_s) on the dataset's `S_GRID` (linear interpolation)."""
    s_model = np.linspace(0.0, 1.0, u.shape[-1])
    return np.stack([np.interp(np.asarray(S_GRID), s_model, row) for row in u])


def collect_rwr(out: str | Path, cfg: FinetuneConfig, *, checkpoint: str | Path, spec: SnakeSpec | None = None,
                backend: str = "local", workers: int = 1, address: str | None = None, progress=None) -> dict:
    """Run (or resume) an RWR collection with the student at ``checkpoint`` into ``out``."""
    spec = spec or SnakeSpec()
    if not (Path(checkpoint) / "config.json").exists():
        raise SpecError(f"no operator checkpoint at {checkpoint}")
    schema = targets_schema(spec, cfg.scenes)
    conf = cfg.manifest_config() | {"checkpoint": Path(checkpoint).name}
    writer = DatasetWriter(str(out), schema=schema, spec=spec.to_dict(), config=conf)
    done = set(writer.done_chunk_ids())
    tasks = [{"config": cfg, "episode": k, "spec": spec.to_dict(), "checkpoint": str(checkpoint)}
             for k in range(cfg.n_episodes) if k not in done]
    t0 = time.perf_counter()
    n_new = 0
    gains: list[float] = []
    be = make_backend(backend, workers=workers, address=address)
    try:
        for res in be.map_unordered(rwr_episode, tasks, progress=progress):
            arrays = stack_samples(res["samples"], schema)
            writer.write_chunk(res["episode"], arrays, meta={"scene": res["scene"], "progress": res["progress"]})
            n_new += len(res["samples"])
            gains += [s["check_progress_label_m"] - s["check_progress_baseline_m"][0] for s in res["samples"]]
    finally:
        be.close()
    return {"dataset": str(out), "episodes_run": len(tasks), "new_probes": n_new,
            "mean_best_gain_m": float(np.mean(gains)) if gains else float("nan"), "wall_s": time.perf_counter() - t0}


def finetune(checkpoint: str | Path, data: Sequence[str | Path], out: str | Path, *, epochs: int = 20,
             lr: float = 5e-4, seed: int | None = None, progress=None) -> dict:
    """Continue training the operator at ``checkpoint`` on ``data`` (imitation rounds + RWR pairs).

    ``seed`` defaults to the checkpoint's training seed, so the held-out geometry groups
    are the imitation run's (the two validation losses compare on the same groups).
    """
    if seed is None:
        meta = load_checkpoint(checkpoint).meta
        seed = int((meta.get("extra") or {}).get("seed", 0))
    return train_from_datasets([str(d) for d in data], out, epochs=epochs, seed=seed, progress=progress,
                               init_checkpoint=checkpoint, lr=lr)
