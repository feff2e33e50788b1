"""Target-field datasets: MuJoCo rollouts over randomised scenes, labelled by a teacher.

One *episode* is one randomised scene (fixture, clearance, liner friction, bend radius,
payload offset, initial body phase, sensor condition) and one rollout of a behaviour policy inside the
deployed pipeline (supervisor and projection on):

* round 0 (no student): the nominal gait with held random smooth corrections; after a
  solve, with probability ``follow_prob``, the (accepted) label is executed for its horizon;
* DAgger rounds (``policy_checkpoint``): the student drives, built exactly as
  ``make_controller("gano", checkpoint=...)`` builds it; after a solve, with probability
  ``dagger_beta`` (default 0: pure DAgger) the teacher's label drives for its horizon.

At solve ticks the generator captures the plant state the behaviour visited, asks the
teacher for the field, checks it in MuJoCo and stores the training pair: the window
*before* the label is applied → the label (``executing_label`` False). Windows recorded
while a label executes (every ``window_stride_ticks``) carry ``executing_label`` True and
the ``label_id`` of their solve; the training-set loader never uses them as fresh states.
``on_policy`` marks windows whose every tick the student drove. A solve waits until the
window holds no label-executing tick.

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
from snakeop.control.registry import make_controller
from snakeop.core.contract import Corrections, SceneInfo
from snakeop.core.provenance import sha256_text
from snakeop.core.spec import SnakeSpec, SpecError
from snakeop.dynamics.disturbances import disturbance_from_dict
from snakeop.dynamics.passage import Arc, PassageParams, Straight
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import FIXTURES, FRICTION_LEVELS, SceneParams, build_scene
from snakeop.experiments.parallel import make_backend
from snakeop.experiments.scenarios import ScenarioSpace
from snakeop.mpc_baselines.field_basis import FieldBasis, PlantState
from snakeop.mpc_baselines.ocp import OCPConfig, OCPTeacher
from snakeop.mpc_baselines.proposed import PROPOSER_OCP, ProposedGridTeacher
from snakeop.mpc_baselines.teacher import ShootingTeacher, TeacherConfig, bound_coefs
from snakeop.operator.dataset import (
    DatasetSchema, DatasetWriter, FieldSpec, observation_window, stack_samples, target_field_schema,
)

__all__ = ["TargetsConfig", "TEACHERS", "make_teacher", "GRID_TEACHER", "CENTRELINE", "scale_config", "sample_episode_scene", "centreline_passage",
           "sensor_condition", "sensor_disturbances", "episode_context", "generate_episode", "generate_targets", "targets_schema", "S_GRID",
           "BEHAVIOUR_RANDOM", "BEHAVIOUR_LABEL", "BEHAVIOUR_STUDENT"]

#: who drove a tick (dataset field ``behaviour``: the last tick of the window)
BEHAVIOUR_RANDOM, BEHAVIOUR_LABEL, BEHAVIOUR_STUDENT = 0, 1, 2

S_GRID = tuple(float(x) for x in np.linspace(0.0, 1.0, 32))

#: The labelling teachers of `TargetsConfig.teacher` (`make_teacher`).
TEACHERS = ("shooting", "ocp", "grid+ocp")

#: The fixture kind of a randomised centreline passage (`centreline_passage`), beside `FIXTURES`.
CENTRELINE = "centreline"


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
        window_stride_ticks: spacing of the (marked, never trained-on) windows recorded along
            an executing label's horizon.
        window_ticks: W, raw observation ticks kept per sample (0.25 s at 80 Hz).
        teacher: "shooting" (MuJoCo: the CEM, or the grid of `GRID_TEACHER`), "ocp" (the CasADi
            OCP alone, checked in MuJoCo) or "grid+ocp" (`ProposedGridTeacher`: the OCP proposes,
            the MuJoCo stage chooses among its proposal and its own candidates, and checks).
        teacher_config: the teacher's settings (of the MuJoCo stage with "grid+ocp").
        ocp: the OCP's settings for "ocp" and "grid+ocp" (None: `OCPConfig()` for "ocp",
            `PROPOSER_OCP` for "grid+ocp").
        behaviour_sigma: std of the behaviour policy's random basis coefficients.
        dagger_round: DAgger round index stored with the samples.
        policy_checkpoint: operator checkpoint driving the behaviour (DAgger), or None.
        dagger_beta: with a student, probability that the teacher's label drives after a solve.
        noisy_prob: share of episodes run under the campaigns' noisy sensor condition (sensor
            noise ×3, 10 % pressure dropout; `sensor_condition`), drawn per episode.

    ``fixtures`` may name `CENTRELINE` beside the paper fixtures: a randomised passage
    (`centreline_passage`) whose width changes under the body.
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
    window_stride_ticks: int = 40
    window_ticks: int = 20
    teacher: str = "shooting"
    teacher_config: TeacherConfig = field(default_factory=lambda: TeacherConfig(
        horizon_s=3.0, population=10, iterations=3, n_restarts=2, near_opt_tol_m_s=2e-3,
        shrink_fractions=(0.0, 0.25, 0.5, 0.75), grid_amp=(-1.0, -0.5, 0.0, 0.5, 1.0),
        grid_phase=(-1.0, -0.5, 0.0, 1 / 3, 2 / 3, 1.0), restart_sigma=0.25, polish_passes=3))
    behaviour_sigma: float = 0.3
    dagger_round: int = 0
    policy_checkpoint: str | None = None
    dagger_beta: float = 0.0
    noisy_prob: float = 0.0
    ocp: OCPConfig | None = None

    def __post_init__(self) -> None:
        if self.n_episodes < 1 or self.solves_per_episode < 1:
            raise SpecError("n_episodes and solves_per_episode must be >= 1")
        bad = [f for f in self.fixtures if f not in FIXTURES and f != CENTRELINE]
        if bad or not self.fixtures:
            raise SpecError(f"fixtures={tuple(self.fixtures)!r}: valid kinds are {', '.join(FIXTURES + (CENTRELINE,))}")
        if not 0.0 <= self.noisy_prob <= 1.0:
            raise SpecError(f"noisy_prob={self.noisy_prob} is outside its valid range [0, 1]")
        lo, hi = self.clearance_range
        if not 1.0 < lo <= hi:
            raise SpecError(f"clearance_range={self.clearance_range} must satisfy 1 < lo <= hi")
        if self.teacher not in TEACHERS:
            raise SpecError(f"teacher={self.teacher!r} must be one of {', '.join(TEACHERS)}")
        if self.ocp is not None and self.teacher == "shooting":
            raise SpecError("an ocp config needs teacher='ocp' or 'grid+ocp'")
        if not 0.0 <= self.follow_prob <= 1.0:
            raise SpecError(f"follow_prob={self.follow_prob} is outside its valid range [0, 1]")
        if not 0.0 <= self.dagger_beta <= 1.0:
            raise SpecError(f"dagger_beta={self.dagger_beta} is outside its valid range [0, 1]")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def manifest_config(self) -> dict[str, Any]:
        """What must match to resume or extend a dataset (everything but its size)."""
        d = self.to_dict()
        d.pop("n_episodes")
        for key, unset in (("noisy_prob", 0.0), ("ocp", None)):  # added later: datasets written
            if d[key] == unset:                                     # before them resume unchanged
                d.pop(key)
        return d


#: The teacher of the labels-at-scale preset (`scale_config`): every label is the
#: smallest-norm near-optimal member of a fixed grid of constant (ΔA, Δφ) corrections
#: (ΔA ∈ {−0.225, −0.11, 0, +0.11} rad × Δφ ∈ {−0.6, −0.3, 0, +0.3, +0.6} rad) scored over
#: 2 s (the first 0.5 s not scored; near-optimal: within 4 mm/s of the best), then that
#: label at 0 and 0.5 of its size; no random draw, so the label is a function of the scene
#: and the state alone. The check runs the label, the nominal and the grid's constant
#: amplitudes over a 4 s continuation (twice the scored horizon) and accepts a correction
#: that beats the nominal by more than 1 cm with no constant amplitude doing better, or a
#: zero label when no constant amplitude beats the nominal by 1 cm. 22 scored 2 s rollouts
#: and 5 check rollouts of 4 s: 64 simulated seconds per label.
GRID_TEACHER = TeacherConfig(
    horizon_s=2.0, skip_s=0.5, n_restarts=0, grid_amp=(-0.5, -0.25, 0.0, 0.25),
    grid_phase=(-0.5, -0.25, 0.0, 0.25, 0.5), near_opt_tol_m_s=4e-3, shrink_fractions=(0.0, 0.5),
    const_amp_grid=(-0.75, -0.375, 0.375), accept_margin_m=0.01, check_factor=2.0)


def scale_config(**overrides: Any) -> TargetsConfig:
    """The labels-at-scale preset: `GRID_TEACHER`, 5 solves per scene, a 96-tick (1.2 s, more
    than one 1.03 s cycle of the tuned nominal) raw window, κ over the campaign's range, the
    four paper fixtures and randomised centreline passages (`CENTRELINE`) in equal shares, a
    quarter of the episodes under the noisy sensor condition."""
    base: dict[str, Any] = dict(teacher_config=GRID_TEACHER, window_ticks=96, solves_per_episode=5, follow_prob=0.5,
                                warmup_s=(1.5, 3.0), clearance_range=(1.05, 1.8),
                                fixtures=FIXTURES + (CENTRELINE,), noisy_prob=0.25)
    base.update(overrides)
    return TargetsConfig(**base)


def centreline_passage(rng: np.random.Generator, clearance_range: tuple[float, float], **kw: Any) -> PassageParams:
    """A randomised centreline passage (`CENTRELINE`), the labels' fifth scene kind.

    Walls continuous, blocks or tray (equal shares); the width changes under the body: κ at
    head progress 0.2, 0.6 and 1.0 m drawn uniformly in ``clearance_range``, linear between;
    the centreline a 0.2–0.5 m straight, then on half the passages one gentle arc (10–30°,
    either way, radius 0.8–1.5 m), then straight to 1.4 m of pieces. Kept away from the
    held-out passages (`snakeop.experiments.campaign.HELDOUT_FIXTURES`): no arc turns more
    than 30° (they turn 60°, 135° and an S-bend of 60°/135°), and a continuous-walled profile
    that only narrows by 0.3 or more (the held-out narrowing's family) is drawn again.
    ``kw``: the remaining `PassageParams` fields (friction, seed, payload)."""
    lo, hi = clearance_range
    while True:
        wall = str(rng.choice(["continuous", "blocks", "tray"]))
        kap = [round(float(rng.uniform(lo, hi)), 4) for _ in range(3)]
        narrowing = kap[0] >= kap[1] >= kap[2] and kap[0] - kap[2] >= 0.3
        if not (wall == "continuous" and narrowing):
            break
    lead = float(rng.uniform(0.2, 0.5))
    pieces: list = [Straight(round(lead, 4))]
    if rng.random() < 0.5:
        arc = Arc(math.radians(float(rng.uniform(10.0, 30.0))) * float(rng.choice([-1.0, 1.0])),
                  round(float(rng.uniform(0.8, 1.5)), 4))
        pieces.append(arc)
        lead += arc.length_m
    pieces.append(Straight(round(max(1.4 - lead, 0.3), 4)))
    return PassageParams(pieces=tuple(pieces), clearance=((0.2, kap[0]), (0.6, kap[1]), (1.0, kap[2])), wall=wall,
                         name=CENTRELINE, **kw)


def sensor_condition(cfg: TargetsConfig, episode: int) -> str:
    """The sensor condition of one episode, "nominal" or "noisy" (its own seeded draw, so
    adding the condition leaves every other draw of an episode unchanged)."""
    if cfg.noisy_prob <= 0.0:
        return "nominal"
    return "noisy" if np.random.default_rng([cfg.seed, episode, 2]).random() < cfg.noisy_prob else "nominal"


def sensor_disturbances(condition: str) -> tuple:
    """The rig's disturbances of a sensor condition, exactly as the campaigns define it
    (`ScenarioSpace`'s defaults: "noisy" is sensor noise ×3 and 10 % pressure dropout)."""
    return tuple(disturbance_from_dict(d) for d in ScenarioSpace().disturbance_dicts(condition, "none"))


def sample_episode_scene(cfg: TargetsConfig, episode: int, spec: SnakeSpec) -> tuple[SceneParams | PassageParams, float]:
    """The randomised scene and initial phase of one episode (seeded by episode index)."""
    rng = np.random.default_rng([cfg.seed, episode])
    for _ in range(50):
        fixture = str(rng.choice(cfg.fixtures))
        # drawn for every kind, in the order they always were: the paper fixtures' scenes of
        # a seed stay what they were before centreline passages existed
        kappa = float(rng.uniform(*cfg.clearance_range))
        common = dict(friction=float(rng.choice(cfg.frictions)))
        bend_r = float(rng.choice(cfg.bend_radii_m))
        common.update(payload_kg=float(rng.uniform(0.1, 0.4)) if rng.random() < cfg.payload_prob else 0.0,
                      payload_link=int(rng.integers(0, spec.n_links)), payload_offset_m=float(rng.uniform(-0.02, 0.02)),
                      seed=int(rng.integers(0, 2**31 - 1)))
        if fixture == CENTRELINE:
            params: SceneParams | PassageParams = centreline_passage(rng, cfg.clearance_range, **common)
        else:
            params = SceneParams(fixture=fixture, clearance=round(kappa, 4), bend_radius_m=bend_r, length_m=3.0,
                                 **common)
        try:
            build_scene(params, spec)
        except SpecError:
            continue  # e.g. a bend too tight for this clearance: resample
        return params, float(rng.uniform(0, 2 * math.pi))
    raise SpecError("could not sample a feasible scene in 50 tries")


class _Behaviour:
    """The policy slot of the collection pipeline: held random corrections, a teacher label
    being executed, or the student (DAgger). The student sees every observation either
    way, so its streaming field window stays current while a label executes."""

    name = "behaviour"
    privileged = False

    def __init__(self, basis: FieldBasis, student=None) -> None:
        self.basis = basis
        self.corr = None
        self.student = student
        self.mode = BEHAVIOUR_STUDENT if student is not None else BEHAVIOUR_RANDOM
        self.bounds = getattr(student, "bounds", None)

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
            u = self.student(obs)
            if self.mode == BEHAVIOUR_STUDENT:
                return u
        return Corrections(self.corr[0], self.corr[1], self.corr[2])


def targets_schema(spec: SnakeSpec, cfg: "TargetsConfig") -> DatasetSchema:
    """The target-field schema plus the DAgger bookkeeping fields."""
    base = target_field_schema(spec, window_ticks=cfg.window_ticks, s_grid=S_GRID,
                               baseline_names=("nominal", "best_const_amp"))
    extra = (
        FieldSpec("executing_label", "bool", (), "window recorded while its label was executing (not a fresh state)"),
        FieldSpec("label_id", "int64", (), "episode * 1000 + solve index of the label"),
        FieldSpec("on_policy", "bool", (), "the student drove every tick of the window"),
        FieldSpec("behaviour", "int32", (), "who drove the window's last tick: 0 random, 1 label, 2 student"),
    )
    return DatasetSchema(tuple(base.fields) + extra, base.constants)


def _scene_hash(xml: str) -> bytes:
    return sha256_text(xml).encode()


def episode_context(params: SceneParams | PassageParams, scene, phase0: float, *,
                    scene_hash: bytes | None = None) -> dict[str, Any]:
    """The privileged context fields (``ctx_*``) of every sample of one episode. A centreline
    passage's clearance is its narrowest κ, its bend radius its tightest arc's (NaN without)."""
    if isinstance(params, PassageParams):
        kappa, bend_r = params.clearance_min, params.bend_radius_m
    else:
        kappa, bend_r = params.clearance, params.bend_radius_m if params.fixture == "elbow" else float("nan")
    return {
        "ctx_fixture": params.fixture.encode(), "ctx_clearance": kappa,
        "ctx_width_m": scene.width_m, "ctx_friction": params.friction,
        "ctx_bend_radius_m": bend_r,
        "ctx_payload_kg": params.payload_kg, "ctx_payload_link": params.payload_link if params.payload_kg else -1,
        "ctx_payload_offset_m": params.payload_offset_m, "ctx_scene_seed": params.seed,
        "ctx_initial_phase_rad": phase0, "ctx_scene_hash": scene_hash or _scene_hash(scene.xml),
    }


def generate_episode(task: dict) -> dict:
    """One episode (worker function: plain data in, arrays out).

    ``task["teacher_factory"]`` (optional, in-process callers only): called as
    ``factory(cfg, scene, basis, pipe)`` instead of `make_teacher` to build the labelling
    teacher (`snakeop.experiments.ocp_stage` labels the same states by several teachers)."""

    cfg: TargetsConfig = task["config"]
    ep = int(task["episode"])
    spec = SnakeSpec.from_dict(task["spec"])
    params, phase0 = sample_episode_scene(cfg, ep, spec)
    scene = build_scene(params, spec)
    rng = np.random.default_rng([cfg.seed, ep, 1])
    basis = FieldBasis(n_coef=cfg.teacher_config.n_coef)
    condition = sensor_condition(cfg, ep)
    rig = Rig(scene, seed=cfg.seed + ep, disturbances=sensor_disturbances(condition))
    if cfg.policy_checkpoint:
        # the deployed controller, exactly as the registry builds it; its policy slot is
        # shared with the teacher's labels (the student keeps streaming underneath)
        pipe = make_controller("gano", spec, checkpoint=cfg.policy_checkpoint)
        beh = _Behaviour(basis, student=pipe.policy)
        pipe.policy = beh
        follow_p = cfg.dagger_beta
    else:
        beh = _Behaviour(basis)
        pipe = GaitPipeline(beh)  # supervisor and projection on, as deployed
        follow_p = cfg.follow_prob
    base_mode = beh.mode
    obs = rig.reset(seed=cfg.seed + ep)
    pipe.reset(SceneInfo(spec=spec), seed=ep)
    pipe.gait.reset(phase0_rad=phase0, start_amplitude_rad=0.0)
    teacher = task.get("teacher_factory", make_teacher)(cfg, scene, basis, pipe)
    W = cfg.window_ticks
    hist: deque = deque(maxlen=W)
    modes: deque = deque(maxlen=W)
    dt = spec.control_period_s
    s_grid = np.asarray(S_GRID)
    samples: list[dict] = []
    ticks = {BEHAVIOUR_RANDOM: 0, BEHAVIOUR_LABEL: 0, BEHAVIOUR_STUDENT: 0}

    def tick():
        nonlocal obs
        hist.append(obs)
        modes.append(beh.mode)
        ticks[beh.mode] += 1
        rig.apply(pipe.step(obs))
        obs = rig.observe()

    def behaviour_coefs():
        if base_mode == BEHAVIOUR_RANDOM:
            c = np.clip(rng.normal(0.0, cfg.behaviour_sigma, (3, basis.n_coef)), -1.5, 1.5)
            beh.set_coefs(bound_coefs(c, basis, pipe.bounds))
        beh.mode = base_mode

    behaviour_coefs()
    warm = float(rng.uniform(*cfg.warmup_s))
    while rig.t < warm:
        tick()
    sxml = _scene_hash(scene.xml)
    s_start = float(rig.truth()["head_s"])
    t_start = rig.t
    for j in range(cfg.solves_per_episode):
        # the pre-label window: full, and no tick of it under an executing label
        while len(hist) < W or BEHAVIOUR_LABEL in modes:
            tick()
        state = PlantState.capture(rig, pipe.gait, nominal_stiffness_nm_per_rad=pipe.impedance.k0)
        res = teacher.solve(state)
        u = basis.field(res.coefs, s_grid).astype(np.float32)
        chk = res.check
        label_id = ep * 1000 + j
        base = episode_context(params, scene, phase0, scene_hash=sxml)
        base.update({
            "target_u": u, "solver_status": res.status.encode()[:32], "solver_code": 0 if res.converged else 1,
            "solver_iterations": res.iterations, "solver_objective": res.objective,
            "solver_time_s": res.solve_time_s, "accepted": bool(chk.accepted) if chk else False,
            "check_progress_label_m": chk.progress_label if chk else float("nan"),
            "check_progress_baseline_m": np.array([chk.progress_nominal, chk.progress_best_const]) if chk
            else np.full(2, np.nan),
            "dagger_round": cfg.dagger_round, "label_id": label_id,
        })

        def sample_now(executing: bool):
            rec = dict(base)
            rec.update(observation_window(list(hist)))
            rec["ctx_time_s"] = rig.t
            rec["ctx_head_progress_m"] = float(rig.truth()["head_s"])
            rec["executing_label"] = executing
            rec["on_policy"] = all(m == BEHAVIOUR_STUDENT for m in modes)
            rec["behaviour"] = modes[-1]
            samples.append(rec)

        sample_now(False)  # the state the behaviour visited, before the label acts
        n_h = int(round(cfg.teacher_config.horizon_s / dt))
        follow = rng.random() < follow_p and (chk is None or chk.accepted)
        if follow:
            beh.set_coefs(res.coefs)
            beh.mode = BEHAVIOUR_LABEL
        else:
            behaviour_coefs()
        for k in range(1, n_h + 1):
            tick()
            if follow and k % cfg.window_stride_ticks == 0:
                sample_now(True)
        behaviour_coefs()
    progress = {"head_progress_m": float(rig.truth()["head_s"]) - s_start, "duration_s": rig.t - t_start,
                "ticks_by_behaviour": {str(k): v for k, v in ticks.items()}}
    return {"episode": ep, "samples": samples, "scene": params.to_dict(), "progress": progress,
            "sensor_condition": condition}


def make_teacher(cfg: TargetsConfig, scene, basis: FieldBasis, pipe: GaitPipeline):
    """The labelling teacher of ``cfg.teacher`` for one episode's scene, around its pipeline's
    bounds, gait and nominal stiffness."""
    if cfg.teacher == "ocp":
        return OCPTeacher(scene, config=cfg.teacher_config, basis=basis, ocp=cfg.ocp or OCPConfig(),
                          gait_template=pipe.gait, nominal_stiffness_nm_per_rad=pipe.impedance.k0)
    if cfg.teacher == "grid+ocp":
        return ProposedGridTeacher(scene, config=cfg.teacher_config, basis=basis, bounds=pipe.bounds,
                                   ocp=cfg.ocp or PROPOSER_OCP, gait_template=pipe.gait,
                                   nominal_stiffness_nm_per_rad=pipe.impedance.k0)
    return ShootingTeacher(scene, config=cfg.teacher_config, basis=basis, bounds=pipe.bounds)


def generate_targets(out: str, cfg: TargetsConfig, *, spec: SnakeSpec | None = None, backend: str = "local",
                     workers: int = 1, address: str | None = None, progress=None) -> dict:
    """Run (or resume) a target-generation campaign into the dataset directory ``out``."""

    spec = spec or SnakeSpec()
    schema = targets_schema(spec, cfg)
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
            writer.write_chunk(res["episode"], arrays, meta={"scene": res["scene"], "progress": res["progress"],
                                                             "sensor_condition": res["sensor_condition"]})
            n_new += len(res["samples"])
    finally:
        be.close()
    wall = time.perf_counter() - t0
    return {"dataset": str(out), "episodes_done_before": len(done), "episodes_run": len(tasks),
            "new_samples": n_new, "wall_s": wall}
