"""Target-field datasets: MuJoCo rollouts over randomised scenes, labelled by a teacher.

One *episode* is one randomised scene (fixture, clearance, liner friction, bend radius,
payload offset, initial body phase) and one rollout of a behaviour policy — the nominal
gait with random smooth perturbations, or (DAgger) the trained operator. At sampled
ticks the generator captures the plant state, asks the teacher for the correction
field, checks it in MuJoCo, and then, with probability ``follow_prob``, executes the
label for its horizon (the windows along that horizon share the label: one solve labels
the windows of the horizon it was solved for), otherwise continues the behaviour.
So every chunk mixes easy and hard, successful and partial-progress segments.

Each sample keeps the raw proprioceptive window (so fields can be recomputed), the
privileged context, the teacher's field on the s-grid, the solver status and the
MuJoCo check. Episodes are chunks of a resumable `DatasetWriter`; they run through the
shared parallel backend (workers rebuild scenes from parameters, exchange arrays).
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from typing import Any, Callable

import numpy as np

from snakeop.control.pipeline import GaitPipeline
from snakeop.core.contract import Corrections, SceneInfo
from snakeop.core.provenance import sha256_text
from snakeop.core.spec import SnakeSpec, SpecError
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import FRICTION_LEVELS, SceneParams, build_scene
from snakeop.experiments.parallel import make_backend
from snakeop.mpc_baselines.field_basis import FieldBasis, PlantState
from snakeop.mpc_baselines.ocp import OCPTeacher
from snakeop.mpc_baselines.teacher import ShootingTeacher, TeacherConfig
from snakeop.operator.dataset import DatasetWriter, observation_window, stack_samples, target_field_schema
from snakeop.operator.policies import student_policy

__all__ = ["TargetsConfig", "sample_episode_scene", "generate_episode", "generate_targets", "S_GRID"]

S_GRID = tuple(float(x) for x in np.linspace(0.0, 1.0, 32))


@dataclass(frozen=True)
class TargetsConfig:
    """Settings of a target-generation run (stored in the dataset manifest).

    Attributes:
        n_episodes: randomised scenes (= dataset chunks).
        seed: base seed; episode k uses seed + k.
        fixtures: fixture families sampled uniformly.
        clearance_range: κ sampled uniformly in this range.
        frictions: liner frictions sampled uniformly.
        bend_radii_m: elbow bend radii sampled (infeasible ones are resampled).
        payload_prob: probability of a 0.1–0.4 kg payload at a random link.
        solves_per_episode: teacher solves per episode.
        warmup_s: behaviour time before the first solve (range).
        follow_prob: probability of executing a label over its horizon.
        window_stride_ticks: spacing of labelled windows along a followed horizon.
        window_ticks: W, raw observation ticks kept per sample (0.25 s at 80 Hz).
        teacher: "shooting" or "ocp".
        teacher_config: the teacher's settings.
        behaviour_sigma: std of the behaviour policy's random basis coefficients.
        dagger_round: DAgger round index stored with the samples.
        policy_checkpoint: operator checkpoint driving the behaviour (DAgger), or None.
    """

    n_episodes: int = 8
    seed: int = 0
    fixtures: tuple[str, ...] = ("straight", "elbow", "rubble", "tray")
    clearance_range: tuple[float, float] = (1.1, 1.8)
    frictions: tuple[float, ...] = FRICTION_LEVELS
    bend_radii_m: tuple[float, ...] = (0.4, 0.5, 0.7)
    payload_prob: float = 0.3
    solves_per_episode: int = 2
    warmup_s: tuple[float, float] = (1.5, 4.0)
    follow_prob: float = 0.75
    window_stride_ticks: int = 2
    window_ticks: int = 20
    teacher: str = "shooting"
    teacher_config: TeacherConfig = field(default_factory=lambda: TeacherConfig(horizon_s=3.0, population=10,
                                                                                  iterations=3))
    behaviour_sigma: float = 0.3
    dagger_round: int = 0
    policy_checkpoint: str | None = None

    def __post_init__(self) -> None:
        if self.n_episodes < 1 or self.solves_per_episode < 1:
            raise SpecError("n_episodes and solves_per_episode must be >= 1")
        lo, hi = self.clearance_range
        if not 1.0 < lo <= hi:
            raise SpecError(f"clearance_range={self.clearance_range} must satisfy 1 < lo <= hi")
        if self.teacher not in ("shooting", "ocp"):
            raise SpecError(f"teacher={self.teacher!r} must be 'shooting' or 'ocp'")
        if not 0.0 <= self.follow_prob <= 1.0:
            raise SpecError(f"follow_prob={self.follow_prob} is outside its valid range [0, 1]")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def manifest_config(self) -> dict[str, Any]:
        """What must match to resume or extend a dataset (everything but its size)."""
        d = self.to_dict()
        d.pop("n_episodes")
        return d


def sample_episode_scene(cfg: TargetsConfig, episode: int, spec: SnakeSpec) -> tuple[SceneParams, float]:
    """The randomised scene and initial phase of one episode (seeded by episode index)."""
    rng = np.random.default_rng([cfg.seed, episode])
    for _ in range(50):
        fixture = str(rng.choice(cfg.fixtures))
        kappa = float(rng.uniform(*cfg.clearance_range))
        params = SceneParams(
            fixture=fixture, clearance=round(kappa, 4), friction=float(rng.choice(cfg.frictions)),
            bend_radius_m=float(rng.choice(cfg.bend_radii_m)), length_m=3.0,
            payload_kg=float(rng.uniform(0.1, 0.4)) if rng.random() < cfg.payload_prob else 0.0,
            payload_link=int(rng.integers(0, spec.n_links)), payload_offset_m=float(rng.uniform(-0.02, 0.02)),
            seed=int(rng.integers(0, 2**31 - 1)))
        try:
            build_scene(params, spec)
        except SpecError:
            continue  # e.g. a bend too tight for this clearance: resample
        return params, float(rng.uniform(0, 2 * math.pi))
    raise SpecError("could not sample a feasible scene in 50 tries")


class _Behaviour:
    """Behaviour policy of data collection: held random corrections, a teacher label being
    followed, or the student (DAgger), inside the shared `GaitPipeline`."""

    name = "behaviour"
    privileged = False

    def __init__(self, basis: FieldBasis) -> None:
        self.basis = basis
        self.corr = None
        self.student = None
        self.following = False  # executing a teacher label (else: random or the student)

    def reset(self, info: SceneInfo, *, seed: int = 0) -> None:
        self.spec = info.spec
        self.corr = np.zeros((3, info.spec.n_joints))
        if self.student is not None:
            self.student.reset(info, seed=seed)

    def set_coefs(self, coefs: np.ndarray) -> None:
        B = self.basis.matrix(np.asarray(self.spec.joint_s))
        self.corr = np.einsum("ck,jk->cj", coefs, B) * np.asarray(self.basis.scale)[:, None]

    def __call__(self, obs) -> Corrections:
        if self.student is not None:
            u = self.student(obs)  # keeps the student's field window streaming either way
            if not self.following:
                return u
        return Corrections(self.corr[0], self.corr[1], self.corr[2])


def _scene_hash(xml: str) -> bytes:
    return sha256_text(xml).encode()


def generate_episode(task: dict) -> dict:
    """One episode (worker function: plain data in, arrays out)."""

    cfg: TargetsConfig = task["config"]
    ep = int(task["episode"])
    spec = SnakeSpec.from_dict(task["spec"])
    params, phase0 = sample_episode_scene(cfg, ep, spec)
    scene = build_scene(params, spec)
    rng = np.random.default_rng([cfg.seed, ep, 1])
    basis = FieldBasis(n_coef=cfg.teacher_config.n_coef)
    rig = Rig(scene, seed=cfg.seed + ep)
    beh = _Behaviour(basis)
    if cfg.policy_checkpoint:
        beh.student = student_policy(cfg.policy_checkpoint, spec)
    pipe = GaitPipeline(beh, supervisor=False)
    obs = rig.reset(seed=cfg.seed + ep)
    pipe.reset(SceneInfo(spec=spec), seed=ep)
    pipe.gait.reset(phase0_rad=phase0, start_amplitude_rad=0.0)
    if cfg.teacher == "ocp":
        teacher = OCPTeacher(scene, config=cfg.teacher_config, basis=basis,
                             nominal_stiffness_nm_per_rad=pipe.impedance.k0)
    else:
        teacher = ShootingTeacher(scene, config=cfg.teacher_config, basis=basis)
    W = cfg.window_ticks
    hist: deque = deque(maxlen=W)
    dt = spec.control_period_s
    s_grid = np.asarray(S_GRID)
    samples: list[dict] = []

    def tick():
        nonlocal obs
        hist.append(obs)
        rig.apply(pipe.step(obs))
        obs = rig.observe()

    def behaviour_coefs():
        beh.set_coefs(np.clip(rng.normal(0.0, cfg.behaviour_sigma, (3, basis.n_coef)), -1.5, 1.5))
        beh.following = False

    behaviour_coefs()
    warm = float(rng.uniform(*cfg.warmup_s))
    while rig.t < warm:
        tick()
    sxml = _scene_hash(scene.xml)
    for _ in range(cfg.solves_per_episode):
        while len(hist) < W:
            tick()
        state = PlantState.capture(rig, pipe.gait, nominal_stiffness_nm_per_rad=pipe.impedance.k0)
        res = teacher.solve(state)
        u = basis.field(res.coefs, s_grid).astype(np.float32)
        chk = res.check
        base = {
            "ctx_fixture": params.fixture.encode(), "ctx_clearance": params.clearance,
            "ctx_width_m": scene.width_m, "ctx_friction": params.friction,
            "ctx_bend_radius_m": params.bend_radius_m if params.fixture == "elbow" else float("nan"),
            "ctx_payload_kg": params.payload_kg, "ctx_payload_link": params.payload_link if params.payload_kg else -1,
            "ctx_payload_offset_m": params.payload_offset_m, "ctx_scene_seed": params.seed,
            "ctx_initial_phase_rad": phase0, "ctx_scene_hash": sxml,
            "target_u": u, "solver_status": res.status.encode()[:32], "solver_code": 0 if res.converged else 1,
            "solver_iterations": res.iterations, "solver_objective": res.objective,
            "solver_time_s": res.solve_time_s, "accepted": bool(chk.accepted) if chk else False,
            "check_progress_label_m": chk.progress_label if chk else float("nan"),
            "check_progress_baseline_m": np.array([chk.progress_nominal, chk.progress_best_const]) if chk
            else np.full(2, np.nan),
            "dagger_round": cfg.dagger_round,
        }

        def sample_now():
            rec = dict(base)
            rec.update(observation_window(list(hist)))
            rec["ctx_time_s"] = rig.t
            rec["ctx_head_progress_m"] = float(rig.truth()["head_s"])
            samples.append(rec)

        sample_now()
        n_h = int(round(cfg.teacher_config.horizon_s / dt))
        follow = rng.random() < cfg.follow_prob and (chk is None or chk.accepted)
        if follow:
            beh.set_coefs(res.coefs)
            beh.following = True
        else:
            behaviour_coefs()
        for k in range(1, n_h + 1):
            tick()
            if follow and k % cfg.window_stride_ticks == 0:
                sample_now()
        behaviour_coefs()
    return {"episode": ep, "samples": samples, "scene": params.to_dict()}


def generate_targets(out: str, cfg: TargetsConfig, *, spec: SnakeSpec | None = None, backend: str = "local",
                     workers: int = 1, address: str | None = None, progress=None) -> dict:
    """Run (or resume) a target-generation campaign into the dataset directory ``out``."""

    spec = spec or SnakeSpec()
    schema = target_field_schema(spec, window_ticks=cfg.window_ticks, s_grid=S_GRID,
                                 baseline_names=("nominal", "best_const_amp"))
    writer = DatasetWriter(out, schema=schema, spec=spec.to_dict(), config=cfg.manifest_config())
    done = set(writer.done_chunk_ids())
    tasks = [{"config": cfg, "episode": k, "spec": spec.to_dict()} for k in range(cfg.n_episodes) if k not in done]
    t0 = time.perf_counter()
    n_new = 0
    be = make_backend(backend, workers=workers, address=address)
    try:
        for res in be.map_unordered(generate_episode, tasks, progress=progress):
            if not res["samples"]:
                continue
            arrays = stack_samples(res["samples"], schema)
            writer.write_chunk(res["episode"], arrays, meta={"scene": res["scene"]})
            n_new += len(res["samples"])
    finally:
        be.close()
    wall = time.perf_counter() - t0
    return {"dataset": str(out), "episodes_done_before": len(done), "episodes_run": len(tasks),
            "new_samples": n_new, "wall_s": wall}
