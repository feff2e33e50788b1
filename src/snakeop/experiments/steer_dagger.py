"""DAgger for the curvature channel: a privileged centreline expert labels b(s), the student drives.

The learned controllers' fourth output channel (``steer=True`` checkpoints) is the
curvature offset field b(s) of Eq. 3's offsets; its value at joint 0 is the head offset
b_0 that the gait pipeline carries down the body as it advances
(`snakeop.serpenoid.steering.TravellingOffset`). Its labels come from an expert that
knows the passage (declared privileged, never deployed as a learned controller):

    b_i = -g l c(sigma_i + d)

with c the signed centreline curvature (counter-clockwise positive,
`snakeop.experiments.ceiling.centreline_curvature`) at joint i's true arclength sigma_i
along the centreline (projected from the rig's link poses), g the expert's gain, l the
link length and d a look-ahead. That is the steering term of the ceiling search
(`CeilingGait.offsets`), which makes the elbows of the ceiling table passable. As a policy
(`CentrelineSteering`) the expert sets only b_0 = b_0(sigma_0) and lets the pipeline carry
it, exactly as a learned controller must.

Rounds (`run_steer_dagger`):

* round 0: the expert's b_0 drives, the base student (the ΔA/Δφ/Δk checkpoint the
  steering student starts from) sets the other three channels;
* round r >= 1: the steering student of round r-1 drives all four channels (on-policy);

in every round each recorded window gets the expert's b(s) on the body grid as its label
(one label per window: the expert is a function of the true state, so labels are
counted as windows). The ΔA/Δφ/Δk channels of each window are labelled by the base
student's own output on that window (distillation): the steering student keeps the
corrections the base student learned from the teacher and learns b(s) beside them.

Driver noise (`DriverNoise`, off by default): the driver's b_0 gets an
Ornstein-Uhlenbeck offset added before the pipeline carries it, in every round, while
the labels stay the expert's b(s) at the state reached. The measured closed-loop bend
enters the curvature field the student reads, so without noise a student can learn to
copy its own executed bend (`self_read_gain` measures the slope of predicted against
imposed b_0 on a straight, where the label is 0); noise decorrelates the two (DART:
Laskey et al., 2017, "DART: noise injection for robust imitation learning").

Scenes (`steering_scenes`, their mix in `SceneMix`) are drawn from seeds no campaign
uses: elbows of the paper's fixture, centreline passages with one arc (45-120°, either
direction, radius 0.4-0.8 m; the held-out passages' 60° and 135° bends stay out),
optionally S-bends of two such arcs in opposite directions (never the held-out S-bend's
60° / 135° pair), and straight passages (label b = 0), κ 1.35-1.9 by default, friction
0.2-0.7. The arcs and S-bends have continuous walls unless ``SceneMix.blocks`` lines a
share of them with the rubble slot's blocks (a loose fraction of 0-30 %), so that the
curvature channel also learns bends whose walls have gaps and give way.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.control.pipeline import GaitPipeline
from snakeop.control.steering import STEERING_SLIP_FACTOR
from snakeop.core.config import ConfigMixin
from snakeop.core.contract import Corrections, Observation, Policy, SceneInfo
from snakeop.core.errors import SpecError, check_nonnegative, check_positive, check_range
from snakeop.core.provenance import code_version, write_json_atomic
from snakeop.core.spec import SnakeSpec
from snakeop.dynamics.passage import Arc, PassageParams, Straight
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.experiments.ceiling import centreline_curvature
from snakeop.experiments.parallel import make_backend
from snakeop.experiments.scenarios import elbow_length_m
from snakeop.operator.checkpoint import load_checkpoint
from snakeop.operator.fields import Calibration, FieldBuilder, body_grid, interpolation_matrix, mirror_window
from snakeop.operator.policies import FieldPolicy, resolve_checkpoint
from snakeop.operator.model import STEER_CHANNEL, OperatorConfig, output_channels
from snakeop.operator.recurrent import RecurrentConfig, grid_to_joints, joint_body_s
from snakeop.operator.train import OperatorDataset, TrainConfig, train_operator, train_recurrent

__all__ = ["SteerExpertConfig", "DriverNoise", "HeadOffsetNoise", "SceneMix", "scene_kind", "self_read_gain", "CentrelineSteering", "steering_privileged", "gano_steering_privileged", "steering_scenes",
           "collect_episode", "collect_round", "extend_scene_context", "load_round", "load_rounds", "distilled_training_set",
           "run_steer_dagger", "refine_steering",
           "steer_card"]


@dataclass(frozen=True)
class SteerExpertConfig(ConfigMixin):
    """The privileged expert's rule b_i = -gain · l · c(sigma_i + lookahead_m).

    Attributes:
        gain: g (dimensionless, >= 0): the offset per joint is g l times the curvature.
        lookahead_m: d, how far ahead of each joint the curvature is read (m, >= 0).
        slip_factor: the pipeline's speed-estimate slip factor the bend travels with
            (the steering baseline's, `STEERING_SLIP_FACTOR`).
    """

    # chosen on the steering baseline's training elbows (docs/design.md, "Turning"):
    # g 1.0 passes 3 of 3 within 37 s with the shipped nominal; 0.8 and 1.2 pass 2
    gain: float = 1.0
    lookahead_m: float = 0.0
    slip_factor: float = STEERING_SLIP_FACTOR

    def __post_init__(self) -> None:
        check_nonnegative("gain", self.gain)
        check_nonnegative("lookahead_m", self.lookahead_m)
        check_range("slip_factor", self.slip_factor, 0.0, 2.0)


@dataclass(frozen=True)
class DriverNoise(ConfigMixin):
    """An Ornstein-Uhlenbeck offset added to the driver's b_0 while data is collected.

    Attributes:
        std_rad: stationary standard deviation (rad, >= 0; 0: no noise).
        tau_s: correlation time (s, > 0): the offset's autocorrelation is exp(-|dt| / tau).
    """

    std_rad: float = 0.0
    tau_s: float = 2.0

    def __post_init__(self) -> None:
        check_range("std_rad", self.std_rad, 0.0, 0.4)
        check_positive("tau_s", self.tau_s)


class HeadOffsetNoise:
    """Wraps a policy and adds `DriverNoise` to its head offset b_0 (other channels untouched).

    The process is exact AR(1) sampling of the OU process at the control period
    (n_{k+1} = a n_k + sqrt(1 - a^2) std eps, a = exp(-dt / tau)), started from its
    stationary law and seeded by the episode seed.
    """

    def __init__(self, inner: Policy, noise: DriverNoise) -> None:
        self.inner = inner
        self.noise = noise
        self.name = getattr(inner, "name", type(inner).__name__)
        self.privileged = bool(getattr(inner, "privileged", False))
        self.value = 0.0

    def __getattr__(self, item: str):  # bounds, steers, ...: the wrapped policy's
        if item == "inner":
            raise AttributeError(item)
        return getattr(self.inner, item)

    def attach(self, rig: Rig) -> None:
        if hasattr(self.inner, "attach"):
            self.inner.attach(rig)

    def reset(self, info: SceneInfo, *, seed: int = 0) -> None:
        self.inner.reset(info, seed=seed)
        self._rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0x5EED])
        self._a = math.exp(-info.spec.control_period_s / self.noise.tau_s)
        self._w = math.sqrt(1.0 - self._a ** 2) * self.noise.std_rad
        self.value = float(self.noise.std_rad * self._rng.standard_normal())

    def __call__(self, obs: Observation) -> Corrections:
        c = self.inner(obs)
        self.value = self._a * self.value + self._w * float(self._rng.standard_normal())
        return dataclasses.replace(c, head_offset_rad=float(c.head_offset_rad) + self.value)

    def get_state(self) -> dict:
        return {"inner": self.inner.get_state() if hasattr(self.inner, "get_state") else None, "value": self.value,
                "rng": self._rng.bit_generator.state}

    def set_state(self, state: dict) -> None:
        if hasattr(self.inner, "set_state"):
            self.inner.set_state(state["inner"])
        self.value = float(state["value"])
        self._rng.bit_generator.state = state["rng"]


@dataclass(frozen=True)
class SceneMix(ConfigMixin):
    """What `steering_scenes` draws: the κ range and the share of each scene kind.

    Attributes:
        clearance: (low, high) of the uniform κ draw.
        elbow, arc, s_bend: shares of paper-fixture elbows, one-arc passages and S-bends;
            the rest are straight passages (continuous, blocks or tray walls, label b = 0).
        blocks: the share of the one-arc passages and S-bends whose walls are blocks
            (``wall="blocks"``, a loose fraction drawn uniform in 0-0.3) instead of
            continuous walls. At 0 (the default) nothing more is drawn, so the scenes are
            those drawn before this share existed.
    """

    clearance: tuple[float, float] = (1.35, 1.9)
    elbow: float = 0.45
    arc: float = 0.35
    s_bend: float = 0.0
    blocks: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "clearance", tuple(float(v) for v in self.clearance))
        if len(self.clearance) != 2 or not 1.0 < self.clearance[0] <= self.clearance[1] <= 3.0:
            raise SpecError(f"clearance must be a (low, high) range inside (1, 3], got {self.clearance}")
        for name in ("elbow", "arc", "s_bend", "blocks"):
            check_range(name, getattr(self, name), 0.0, 1.0)
        if self.elbow + self.arc + self.s_bend > 1.0 + 1e-9:
            raise SpecError(f"elbow + arc + s_bend shares must not exceed 1, got {self.elbow + self.arc + self.s_bend:g}")

    @property
    def straight(self) -> float:
        return max(0.0, 1.0 - self.elbow - self.arc - self.s_bend)


class CentrelineSteering:
    """The expert as a policy (privileged): b_0 from the centreline at the head joint.

    Args:
        config: the rule.
        inner: the policy setting ΔA/Δφ/Δk (None: zeros, the nominal wave); its own
            head offset, if any, is replaced by the expert's.
    """

    name = "steering_privileged"
    privileged = True

    def __init__(self, config: SteerExpertConfig = SteerExpertConfig(), inner: Policy | None = None) -> None:
        self.config = config
        self.inner = inner
        self._rig: Rig | None = None

    def attach(self, rig: Rig) -> None:
        self._rig = rig

    def reset(self, info: SceneInfo, *, seed: int = 0) -> None:
        if info.privileged is None or self._rig is None:
            raise SpecError("steering_privileged needs the scene and the rig (it is privileged)")
        sp = info.spec
        self._centre = info.privileged.centreline
        self._s_tab, self._c_tab = centreline_curvature(self._centre)
        self._scale = -self.config.gain * sp.link_length_m
        self._zeros = np.zeros(sp.n_joints)
        if self.inner is not None:
            self.inner.reset(SceneInfo(spec=sp, forward_speed_m_s=info.forward_speed_m_s, nominal=info.nominal),
                             seed=seed)

    def joint_offsets(self) -> np.ndarray:
        """b_i (rad) of every joint from its true position (joint i is link i+1's front joint)."""
        xy = self._rig.link_poses()[1:, :2]
        s, _, _ = self._centre.project(xy)
        return self._scale * np.interp(s + self.config.lookahead_m, self._s_tab, self._c_tab)

    def head_offset(self) -> float:
        """b_0 (rad): `joint_offsets` of joint 0 alone (one point projected, every control tick)."""
        x, y = self._rig.link_poses()[1, :2]
        s = self._centre.project_point(x, y)[0]
        return float(self._scale * np.interp(s + self.config.lookahead_m, self._s_tab, self._c_tab))

    def __call__(self, obs: Observation) -> Corrections:
        b0 = self.head_offset()
        if self.inner is None:
            return Corrections(self._zeros, self._zeros, self._zeros, head_offset_rad=b0)
        return dataclasses.replace(self.inner(obs), head_offset_rad=b0)

    def get_state(self) -> dict:
        return {"inner": None if self.inner is None else self.inner.get_state()}

    def set_state(self, state: dict) -> None:
        if self.inner is not None:
            self.inner.set_state(state["inner"])


def steering_privileged(spec: SnakeSpec | None = None, *, gain: float = SteerExpertConfig.gain,
                        lookahead_m: float = 0.0, base: str | Path | None = None, **kw) -> GaitPipeline:
    """The expert behind the shared pipeline: a privileged reference row.

    ``base``: an operator checkpoint (directory or shipped name) setting ΔA/Δφ/Δk under the
    expert's b_0 (the DAgger rounds' round-0 driver); None: the nominal wave.
    """
    cfg = SteerExpertConfig(gain=float(gain), lookahead_m=float(lookahead_m))
    kw.setdefault("name", "steering_privileged")
    kw.setdefault("slip_factor", cfg.slip_factor)
    inner = None
    if base is not None:
        inner = FieldPolicy(resolve_checkpoint(base), kind="operator", spec=spec or SnakeSpec(), name="base")
    return GaitPipeline(CentrelineSteering(cfg, inner), **kw)


def gano_steering_privileged(spec: SnakeSpec | None = None, **kw) -> GaitPipeline:
    """The round-0 driver as a reference row: the expert's b_0 over gano_boundary's corrections."""
    kw.setdefault("name", "gano_steering_privileged")
    return steering_privileged(spec, base="gano_w48_boundary", **kw)


# ---- scenes ------------------------------------------------------------------------
#: Scene seeds of the steering rounds (disjoint from campaigns, tuning and the teacher rounds).
SCENE_SEED_BASE = 31_000_000


def _bend_angle(rng: np.random.Generator) -> float:
    """45-55° or 65-120° (no bend within 5° of the held-out 60°, none near 135°), either direction (rad)."""
    deg = float(rng.uniform(45.0, 110.0))
    deg += 10.0 if deg > 55.0 else 0.0
    return math.radians(deg) * float(rng.choice([-1.0, 1.0]))


def _walls(rng: np.random.Generator, blocks: float) -> dict[str, Any]:
    """A bend passage's wall settings: blocks with probability ``blocks`` (nothing drawn at 0)."""
    if blocks > 0.0 and float(rng.uniform()) < blocks:
        return {"wall": "blocks", "loose_fraction": float(rng.uniform(0.0, 0.3))}
    return {"wall": "continuous"}


def steering_scenes(n: int, seed: int, mix: SceneMix = SceneMix()) -> list[SceneParams | PassageParams]:
    """``n`` scenes for the curvature channel (module docstring), drawn as ``mix`` says
    (default: 45 % elbows, 35 % one-arc passages, 20 % straight passages, κ 1.35-1.9,
    continuous walls on every bend passage)."""
    check_positive("n", n)
    rng = np.random.default_rng(seed)
    k_lo, k_hi = mix.clearance
    e, a, sb = mix.elbow, mix.elbow + mix.arc, mix.elbow + mix.arc + mix.s_bend
    out: list[SceneParams | PassageParams] = []
    for i in range(int(n)):
        sid = SCENE_SEED_BASE + (seed % 1000) * 10_000 + i
        kappa = float(rng.uniform(k_lo, k_hi))
        mu = float(rng.uniform(0.2, 0.7))
        u = rng.uniform()
        if u < e:
            r = float(rng.choice([0.4, 0.5, 0.6, 0.7, 0.8]))
            out.append(SceneParams(fixture="elbow", clearance=kappa, friction=mu, bend_radius_m=r,
                                   length_m=elbow_length_m(1.0, r, 0.15), seed=sid))
        elif u < a:
            ang = _bend_angle(rng)
            r = float(rng.uniform(0.4, 0.8))
            lead = float(rng.uniform(0.15, 0.4))
            out.append(PassageParams(pieces=(Straight(lead), Arc(ang, r), Straight(0.3)), clearance=kappa,
                                     friction=mu, name=f"steer_arc_{i}", seed=sid, **_walls(rng, mix.blocks)))
        elif u < sb:
            a1 = _bend_angle(rng)
            a2 = -math.copysign(abs(_bend_angle(rng)), a1)
            r1, r2 = (float(v) for v in rng.uniform(0.45, 0.8, size=2))
            lead = float(rng.uniform(0.15, 0.3))
            out.append(PassageParams(pieces=(Straight(lead), Arc(a1, r1), Arc(a2, r2), Straight(0.3)),
                                     clearance=kappa, friction=mu, name=f"steer_sbend_{i}", seed=sid,
                                     **_walls(rng, mix.blocks)))
        else:
            fx = str(rng.choice(["straight", "rubble", "tray"]))
            out.append(SceneParams(fixture=fx, clearance=kappa, friction=mu, length_m=1.0, seed=sid))
    return out


def scene_kind(p: SceneParams | PassageParams) -> str:
    """A steering scene's kind: its fixture, "arc" (one-arc passage) or "s_bend" (two arcs),
    with "_blocks" appended where a passage's walls are blocks."""
    if isinstance(p, SceneParams):
        return p.fixture
    kind = "s_bend" if sum(isinstance(x, Arc) for x in p.pieces) > 1 else "arc"
    return kind + ("_blocks" if p.wall == "blocks" else "")


# ---- collection -------------------------------------------------------------------
class _Recorder:
    """Wraps a driver pipeline (privileged only to read the labels): records field windows
    and the expert's b(s) on the body grid every ``every`` ticks once a window is full."""

    privileged = True

    def __init__(self, driver: GaitPipeline, calibration: Calibration, *, n_s: int, window: int, every: int,
                 expert: SteerExpertConfig) -> None:
        self.driver = driver
        self.name = driver.name
        self.fields: FieldBuilder | None = None
        self._cal, self._n_s, self._window, self._every = calibration, n_s, window, every
        self.labeller = CentrelineSteering(expert)
        self.X: list[np.ndarray] = []
        self.B: list[np.ndarray] = []
        self.T: list[float] = []

    def attach(self, rig: Rig) -> None:
        self.labeller.attach(rig)
        if self.driver.privileged:
            self.driver.attach(rig)

    def reset(self, info: SceneInfo, *, seed: int = 0) -> None:
        sp = info.spec
        self.labeller.reset(info, seed=seed)
        self.driver.reset(info if self.driver.privileged else SceneInfo(spec=sp, forward_speed_m_s=info.forward_speed_m_s),
                          seed=seed)
        self.fields = FieldBuilder(sp, self._cal, n_s=self._n_s, window=self._window)
        self._to_grid = interpolation_matrix(joint_body_s(sp.n_joints), body_grid(self._n_s))
        self._n = 0

    def step(self, obs: Observation):
        self.fields.update(obs)
        if self._n >= self._window and self._n % self._every == 0:
            self.X.append(self.fields.window_view().copy())
            self.B.append((self._to_grid @ self.labeller.joint_offsets()).astype(np.float32))
            self.T.append(float(obs.t))
        self._n += 1
        return self.driver.step(obs)

    def timing(self) -> dict[str, float]:
        return self.driver.timing()

    @property
    def supervisor(self):
        return getattr(self.driver, "supervisor", None)


def _driver(kind: str, checkpoint: str, spec: SnakeSpec, expert: SteerExpertConfig,
            noise: DriverNoise = DriverNoise()) -> GaitPipeline:
    """round 0 (``kind`` "expert"): the expert's b_0 over the base student's ΔA/Δφ/Δk
    ("expert_nominal": over the nominal wave); else the steering student's checkpoint of
    ``kind`` ("operator" or "recurrent") drives. ``noise`` is added to the driver's b_0."""
    if kind in ("expert", "expert_nominal"):
        inner = FieldPolicy(checkpoint, kind="operator", spec=spec, name="base") if kind == "expert" else None
        pol: Policy = CentrelineSteering(expert, inner)
        name = "expert"
    else:
        pol = FieldPolicy(checkpoint, kind=kind, spec=spec, backend="fast" if kind == "operator" else "torch",
                          name="student")
        if not pol.steers:
            raise SpecError(f"checkpoint {checkpoint} has no curvature channel (steer=False): it cannot drive a steering round")
        name = "student"
    if noise.std_rad > 0:
        pol = HeadOffsetNoise(pol, noise)
    return GaitPipeline(pol, name=name, slip_factor=expert.slip_factor)


def collect_episode(task: dict[str, Any]) -> dict[str, Any]:
    """One scene: the driver runs until exit, jam or the time limit; the windows and labels
    are written to ``task["out"]`` (an .npz, atomically) and a summary returned."""
    out = Path(task["out"])
    params = task["scene"]
    spec = SnakeSpec()
    expert = SteerExpertConfig.from_dict(task["expert"])
    ckpt = load_checkpoint(task["field_checkpoint"], spec=spec)
    cal_path = Path(task["field_checkpoint"]) / "calibration.json"
    cal = Calibration.load(cal_path) if cal_path.exists() else Calibration.default(spec)
    noise = DriverNoise.from_dict(task.get("noise", {}))
    rec = _Recorder(_driver(task["driver_kind"], task["driver_checkpoint"], spec, expert, noise), cal,
                    n_s=ckpt.config.n_s, window=ckpt.config.window, every=int(task["every"]), expert=expert)
    t0 = time.perf_counter()
    tr = run_traversal(Rig(build_scene(params), seed=params.seed), rec,
                       config=LoopConfig(time_limit_s=float(task["time_limit_s"]), log_sensors=False), seed=params.seed)
    head = tr.log["head_s"]
    summary = {"scene": params.to_dict(), "fixture": scene_kind(params), "outcome": tr.meta["outcome"],
               "progress_m": float(head[-1]), "t_s": float(tr.log["t"][-1]), "n_windows": len(rec.X),
               "wall_s": time.perf_counter() - t0}
    n = len(rec.X)
    arrays = {"X": np.stack(rec.X) if n else np.zeros((0, *rec.fields.shape), np.float32),
              "B": np.stack(rec.B) if n else np.zeros((0, ckpt.config.n_s), np.float32),
              "t": np.asarray(rec.T), "summary": np.array(json.dumps(summary))}
    tmp = out.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(out)
    return summary


def collect_round(out_dir: str | Path, scenes: Sequence[SceneParams | PassageParams], *, driver_kind: str,
                  driver_checkpoint: str | Path, field_checkpoint: str | Path, expert: SteerExpertConfig,
                  every: int = 16, time_limit_s: float = 45.0, workers: int = 2, progress: Any = None,
                  noise: DriverNoise = DriverNoise()) -> list[dict]:
    """Run every scene not yet on disk (resumable: one .npz per scene); returns all summaries.
    ``noise``: `DriverNoise` on the driver's b_0 (the labels stay the expert's)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tasks = []
    for i, p in enumerate(scenes):
        f = out / f"scene_{i:05d}.npz"
        if not f.exists():
            tasks.append({"out": str(f), "scene": p, "driver_kind": driver_kind, "driver_checkpoint": str(driver_checkpoint),
                          "field_checkpoint": str(field_checkpoint), "expert": expert.to_dict(), "every": int(every),
                          "time_limit_s": float(time_limit_s), "noise": noise.to_dict()})
    if tasks:
        with make_backend("local", workers=workers) as backend:
            for _ in backend.map_unordered(collect_episode, tasks, progress=progress):
                pass
    return [load_round_summary(f) for f in sorted(out.glob("scene_*.npz")) if not f.name.endswith(".tmp.npz")]


def load_round_summary(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        return json.loads(str(z["summary"]))


def extend_scene_context(ctx: dict[str, list], summary: dict[str, Any], scene_id: str, n: int) -> None:
    """Append one scene's training context (fixture, clearance, friction, scene id) for its n windows.

    ``summary`` is a scene file's summary: its ``fixture`` and ``scene`` parameters.
    """
    for k, v in (("fixture_id", summary["fixture"]), ("clearance", summary["scene"]["clearance"]),
                 ("friction", summary["scene"]["friction"]), ("scene_id", scene_id)):
        ctx.setdefault(k, []).extend([v] * n)


def load_round(directory: str | Path) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray], list[dict]]:
    """(X (N, C, S, T), B (N, S), context, summaries) of one round's scene files."""
    xs, bs, ctx, sums = [], [], {}, []
    for f in sorted(Path(directory).glob("scene_*.npz")):
        if f.name.endswith(".tmp.npz"):
            continue
        with np.load(f, allow_pickle=False) as z:
            s = json.loads(str(z["summary"]))
            x, b = z["X"], z["B"]
        sums.append(s)
        if not len(x):
            continue
        xs.append(x)
        bs.append(b)
        extend_scene_context(ctx, s, f"{Path(directory).name}/{f.stem}", len(x))
    if not xs:
        raise SpecError(f"no windows in {directory}")
    return (np.concatenate(xs), np.concatenate(bs),
            {k: np.asarray(v) for k, v in ctx.items()}, sums)


#: How the steering windows' ΔA/Δφ/Δk channels are labelled (`distilled_training_set`).
CORRECTION_LABELS = ("distil", "zero")


def _check_corrections(corrections: str) -> None:
    if corrections not in CORRECTION_LABELS:
        raise SpecError(f"corrections={corrections!r} must be one of {', '.join(CORRECTION_LABELS)}")


@dataclass
class _Windows:
    """Every round's windows, concatenated (`load_rounds`)."""

    X: np.ndarray
    B: np.ndarray
    context: dict[str, np.ndarray]
    n_scenes: int
    rounds: list[str]


def load_rounds(round_dirs: Sequence[str | Path]) -> _Windows:
    """`load_round` of every directory, concatenated."""
    X, B, ctx, n_scenes = [], [], {}, 0
    for d in round_dirs:
        x, b, c, s = load_round(d)
        X.append(x)
        B.append(b)
        n_scenes += len(s)
        for k, v in c.items():
            ctx.setdefault(k, []).append(v)
    return _Windows(np.concatenate(X), np.concatenate(B), {k: np.concatenate(v) for k, v in ctx.items()}, n_scenes,
                    [Path(d).name for d in round_dirs])


def distilled_training_set(round_dirs: Sequence[str | Path] | _Windows, base_checkpoint: str | Path, *,
                           batch: int = 512, corrections: str = "distil",
                           mirror: bool = False) -> tuple[OperatorDataset, dict]:
    """All rounds' windows with U = (base student's ΔA, Δφ, Δk on the window, expert b(s)).

    ``round_dirs``: the rounds' directories, or their windows already loaded (`load_rounds`).
    ``corrections`` "zero": ΔA = Δφ = Δk = 0 instead (a student of the curvature channel
    alone, on the nominal wave).
    ``mirror``: add every window's mirror image (`snakeop.operator.fields.mirror_window`)
    with the expert's b(s) negated and the base's ΔA, Δφ, Δk on the mirrored window, so that
    a set whose elbows all turn one way teaches both turns. The mirror windows keep their
    scene's context (the validation split holds a scene out with its mirror); ``n_labels``
    counts the recorded states, ``n_windows`` both.

    ``base_checkpoint`` is an operator or recurrent checkpoint without the curvature
    channel; the recurrent one's joint outputs are mapped to the grid by least squares
    through the joint-sampling matrix (its outputs are only ever used at the joints).
    """
    _check_corrections(corrections)
    base = load_checkpoint(base_checkpoint)
    if base.config.steers:
        raise SpecError(f"{base_checkpoint} already has the curvature channel: distil from a plain checkpoint")
    w = round_dirs if isinstance(round_dirs, _Windows) else load_rounds(round_dirs)
    X, B, context = w.X, w.B, w.context
    n_states = len(X)
    if mirror:
        X = np.concatenate([X, mirror_window(X)])
        B = np.concatenate([B, -B])
        context = {k: np.concatenate([v, v]) for k, v in context.items()}
    model = base.model.eval().float()
    outs = []
    with torch.inference_mode():
        for i in range(0, len(X) if corrections == "distil" else 0, batch):
            outs.append(model(torch.from_numpy(X[i:i + batch])).numpy())
    u3 = np.concatenate(outs).astype(np.float64) if outs else np.zeros((len(X), 3, X.shape[2]))
    if base.kind == "recurrent" and corrections == "distil":
        jm = grid_to_joints(X.shape[2], u3.shape[2])
        u3 = u3 @ np.linalg.pinv(jm).T
    U = np.concatenate([u3.astype(np.float32), B[:, None, :]], axis=1)
    info = {"n_windows": int(len(X)), "n_labels": int(n_states), "n_scenes": w.n_scenes, "mirror": bool(mirror),
            "label_source": "privileged centreline expert (b), "
                            + ("base student distillation (ΔA, Δφ, Δk)" if corrections == "distil" else "zero (ΔA, Δφ, Δk)"),
            "base_checkpoint": Path(base_checkpoint).name, "rounds": list(w.rounds)}
    return OperatorDataset(X, U, context), info


def run_steer_dagger(out: str | Path, *, base_operator: str | Path, base_recurrent: str | Path | None = None,
                     rounds: int = 2, scenes_per_round: Sequence[int] = (80, 60), seed: int = 20261216,
                     expert: SteerExpertConfig = SteerExpertConfig(), every: int = 16, time_limit_s: float = 45.0,
                     epochs: int = 20, refine_epochs: int | None = None, workers: int = 2,
                     corrections: str = "distil", noise: DriverNoise = DriverNoise(), noise_rounds: int = 1,
                     mix: SceneMix = SceneMix(), self_read: bool = True, mirror: bool = False,
                     progress: Any = None) -> dict:
    """The whole loop (module docstring), resumable: finished scene files and trained rounds are kept.

    Writes ``out/round<r>/`` (scene files), ``out/train<r>/operator`` (and ``recurrent``),
    ``out/steer_dagger.json`` (config, per-round outcome counts, and each round's own mix and
    time limit) and the data card (`steer_card`: ``DATA_CARD.md`` and ``.json``).

    ``corrections`` "zero": the curvature channel alone (round 0's expert drives the nominal
    wave, ΔA/Δφ/Δk labelled 0; `distilled_training_set`). Round 0 trains ``epochs`` from the base checkpoints; each later round refines the
    previous round's students on all rounds' data for ``refine_epochs`` (None: epochs // 2).
    ``noise``: `DriverNoise` on the driver of the first ``noise_rounds`` rounds (default: the
    expert's round 0 only, so that every later round's outcomes measure the previous
    student as it is deployed); ``mix`` and ``time_limit_s``: the `SceneMix` and the seconds
    per scene of the rounds this call starts (a round collected before keeps its own, and a
    round started with others is refused before any work; `_round_drawn`);
    ``self_read``: record each trained operator's `self_read_gain` in the report;
    ``mirror``: train on every window and its mirror image (`distilled_training_set`).
    """
    _check_corrections(corrections)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if len(scenes_per_round) < rounds:
        raise SpecError(f"scenes_per_round needs {rounds} entries, got {len(scenes_per_round)}")
    spec = SnakeSpec()
    base_cfg = load_checkpoint(base_operator, spec=spec).config
    op_cfg = OperatorConfig.from_dict(base_cfg.to_dict() | {"steer": True})
    refine = max(1, epochs // 2) if refine_epochs is None else int(refine_epochs)
    check_positive("epochs", epochs)
    check_positive("refine_epochs", refine)
    report: dict[str, Any] = {"config": {"rounds": rounds, "scenes_per_round": list(scenes_per_round), "seed": seed,
                                         "expert": expert.to_dict(), "every": every, "time_limit_s": time_limit_s,
                                         "epochs": epochs, "refine_epochs": refine, "corrections": corrections,
                                         "noise": noise.to_dict(), "noise_rounds": int(noise_rounds),
                                         "mix": mix.to_dict(), "mirror": bool(mirror),
                                         "base_operator": Path(base_operator).name,
                                         "base_recurrent": None if base_recurrent is None else Path(base_recurrent).name},
                              "code_version": code_version(), "rounds": []}
    driver_kind, driver_ckpt = ("expert" if corrections == "distil" else "expert_nominal"), str(base_operator)
    # a resumed run keeps the self-read gains it measured and each round's drawn settings
    earlier_cfg, earlier = _previous_report(out)
    # every round's settings, checked before any work (a refused resume rewrites nothing)
    current = {"mix": _mix_json(mix), "time_limit_s": float(time_limit_s)}
    settings = [_round_drawn(out / f"round{r}", r, int(scenes_per_round[r]), current, earlier, earlier_cfg)
                for r in range(rounds)]
    dirs = []
    for r in range(rounds):
        d = out / f"round{r}"
        drawn = settings[r]
        scenes = steering_scenes(int(scenes_per_round[r]), seed + r, SceneMix.from_dict(drawn["mix"]))
        sums = collect_round(d, scenes, driver_kind=driver_kind, driver_checkpoint=driver_ckpt,
                             field_checkpoint=base_operator, expert=expert, every=every,
                             time_limit_s=drawn["time_limit_s"], workers=workers, progress=progress,
                             noise=noise if r < noise_rounds else DriverNoise())
        dirs.append(d)
        t_dir = out / f"train{r}"
        prev = out / f"train{r - 1}"
        # validation: a seeded fifth of the scenes, held out whole
        tc = TrainConfig(epochs=epochs if r == 0 else refine)
        todo = [k for k in ("operator",) + (("recurrent",) if base_recurrent is not None else ())
                if not (t_dir / k / "config.json").exists()]
        windows = load_rounds(dirs) if todo else None  # read once for both students
        if "operator" in todo:
            ds, info = distilled_training_set(windows, base_operator, corrections=corrections, mirror=mirror)
            train_operator(ds, op_cfg, seed=seed + r, out_dir=t_dir, train=tc, spec=spec, data_info=info,
                           init_from=base_operator if r == 0 else prev / "operator")
        else:  # trained before (a resumed run): what it was trained on is in its metadata
            info = load_checkpoint(t_dir / "operator", spec=spec).meta["extra"]["data"]
        _copy_calibration(base_operator, t_dir / "operator")
        row = {"round": r, "driver": driver_kind + (" + noise" if r < noise_rounds and noise.std_rad > 0 else ""),
               **drawn, "outcomes": _outcome_counts(sums), "n_windows": info["n_windows"],
               "n_scenes_round": len(sums), "operator": str((t_dir / "operator").relative_to(out))}
        if self_read:
            # a gain measured before is this checkpoint's only if this call did not (re)train it
            prev_row = None if "operator" in todo else next(
                (x for x in earlier if x.get("round") == r and "self_read" in x), None)
            row["self_read"] = prev_row["self_read"] if prev_row else self_read_gain(t_dir / "operator")
        if base_recurrent is not None:
            if "recurrent" in todo:
                ds_r, info_r = distilled_training_set(windows, base_recurrent, corrections=corrections, mirror=mirror)
                rc = RecurrentConfig.from_dict(load_checkpoint(base_recurrent, spec=spec).config.to_dict() | {"steer": True})
                train_recurrent(ds_r, rc, seed=seed + r, out_dir=t_dir, train=tc, spec=spec, data_info=info_r,
                                init_from=base_recurrent if r == 0 else prev / "recurrent")
            _copy_calibration(base_operator, t_dir / "recurrent")
            row["recurrent"] = str((t_dir / "recurrent").relative_to(out))
        del windows  # free the rounds' windows before the next round collects and loads them
        report["rounds"].append(row)
        write_json_atomic(out / "steer_dagger.json", report)
        card, md = steer_card(out)
        write_json_atomic(out / "DATA_CARD.json", card)
        (out / "DATA_CARD.md").write_text(md)
        driver_kind, driver_ckpt = "operator", str(t_dir / "operator")
    return report


def refine_steering(round_dirs: Sequence[str | Path], out_dir: str | Path, *, base_operator: str | Path,
                    init_operator: str | Path, epochs: int = 8, seed: int = 20261219,
                    clearance_head: bool = False, mirror: bool = False) -> dict[str, Any]:
    """One more training pass over a steering run's rounds: a steering student's ΔA/Δφ/Δk
    distilled from another base checkpoint (`distilled_training_set`), its curvature
    channel continued from ``init_operator``, optionally with the clearance head added
    (trained on every window's scene clearance; `snakeop.operator.model`).

    ``init_operator`` is a steering checkpoint of the run (its fields were recorded with
    its calibration, which the new student keeps); the new student starts from it exactly
    (a clearance head added starts with Q's weight on κ̂ at zero). ``epochs`` is the extra
    training budget, reported in the checkpoint's metadata with the rounds and the base.

    Returns:
        {"checkpoint", "best_epoch", "best_val", "data", "val_baselines"}; the same is written
        to ``out_dir/refine_summary.json``.
    """
    check_positive("epochs", epochs)
    out = Path(out_dir)
    spec = SnakeSpec()
    init = load_checkpoint(init_operator, spec=spec, expect_kind="operator")
    if not init.config.steers:
        raise SpecError(f"{init_operator} has no curvature channel: give a steering checkpoint to continue from")
    cfg = dataclasses.replace(init.config, clearance_head=True) if clearance_head else init.config
    ds, info = distilled_training_set(round_dirs, base_operator, mirror=mirror)
    info |= {"init_operator": Path(init_operator).name, "refine_epochs": int(epochs),
             "clearance_head": bool(cfg.clearance_head)}
    res = train_operator(ds, cfg, seed=seed, out_dir=out, train=TrainConfig(epochs=int(epochs)), spec=spec,
                         data_info=info, init_from=init_operator)
    _copy_calibration(init_operator, res.checkpoint_dir)
    best = res.history[res.best_epoch - 1]
    summary = {"checkpoint": str(res.checkpoint_dir), "best_epoch": res.best_epoch, "best_val": res.best_val,
               "val_fit": best["val_fit"], "data": info, "val_baselines": res.val_baselines,
               "code_version": code_version()}
    if cfg.clearance_head:
        summary |= {"val_clearance_mae": best["val_clearance_mae"],
                    "val_clearance_pinball": best["val_clearance_pinball"]}
    write_json_atomic(out / "refine_summary.json", summary)
    return summary


def _mix_json(m: SceneMix) -> dict:
    """``m`` as the report stores it (clearance a list), so that rows compare equal after a reload."""
    return m.to_dict() | {"clearance": list(m.clearance)}


def _round_drawn(d: Path, r: int, n_scenes: int, current: dict[str, Any], earlier: list[dict],
                 earlier_cfg: dict) -> dict[str, Any]:
    """What round ``r``'s scenes were drawn and run with: its `SceneMix` (as a dict) and time limit.

    A round collected completely before this call keeps the settings recorded for it (its
    row's, else the earlier run's config); a round this call collects or finishes uses
    ``current``, and one started with other settings is refused, so that no round mixes two.
    So a resumed run may change ``--mix``, ``--clearance-range`` and ``--time-limit`` for the
    rounds it has not started.
    """
    row = next((x for x in earlier if x.get("round") == r), {})
    before = {k: row.get(k, earlier_cfg.get(k)) for k in current}
    if any(v is None for v in before.values()):
        before = None  # nothing recorded (no earlier report): this call's settings
    else:
        before["mix"] = _mix_json(SceneMix.from_dict(before["mix"]))
        before["time_limit_s"] = float(before["time_limit_s"])
    n_done = sum(1 for f in d.glob("scene_*.npz") if not f.name.endswith(".tmp.npz")) if d.is_dir() else 0
    if n_done >= n_scenes and before is not None:
        return before
    if 0 < n_done and before is not None and before != current:
        changed = ", ".join(f"{k} {before[k]}" for k in current if before[k] != current[k])
        raise SpecError(f"round {r} was started with {changed} ({n_done} of {n_scenes} scenes); "
                        "resume it with the same --mix, --clearance-range and --time-limit")
    return dict(current)


def _previous_report(out: Path) -> tuple[dict, list[dict]]:
    """The config and the rounds of an earlier (resumed) run's report, if any ({}, [] if not)."""
    f = out / "steer_dagger.json"
    try:
        rep = json.loads(f.read_text()) if f.exists() else {}
        return dict(rep.get("config", {})), list(rep.get("rounds", []))
    except (OSError, ValueError, AttributeError, TypeError):
        return {}, []


#: The imposed head offsets (rad) and the straight passage of `self_read_gain`.
SELF_READ_OFFSETS = (-0.1, 0.0, 0.1, 0.2)
SELF_READ_SCENE = SceneParams(fixture="straight", clearance=1.7, friction=0.4, length_m=1.0, seed=960)


class _ConstantHeadOffset:
    """A policy of the nominal wave with a constant head offset b_0 (a diagnostic)."""

    name = "constant_head_offset"
    privileged = False

    def __init__(self, b0: float) -> None:
        self.b0 = float(b0)

    def reset(self, info: SceneInfo, *, seed: int = 0) -> None:  # noqa: ARG002 - deterministic
        self._z = np.zeros(info.spec.n_joints)

    def __call__(self, obs: Observation) -> Corrections:  # noqa: ARG002 - open loop
        return Corrections(self._z, self._z, self._z, head_offset_rad=self.b0)


def self_read_gain(checkpoint: str | Path, *, offsets: Sequence[float] = SELF_READ_OFFSETS,
                   scene: SceneParams = SELF_READ_SCENE, duration_s: float = 15.0,
                   slip_factor: float = STEERING_SLIP_FACTOR) -> dict[str, Any]:
    """How much a steering checkpoint reads its own executed bend as a bend.

    The nominal wave runs in a straight passage (where the expert's label is b = 0) with
    a constant head offset b_0 imposed and carried down the body by the pipeline, for
    each of ``offsets``; the checkpoint predicts b at joint 0 on the windows recorded
    (every 0.5 s once a window is full, its own calibration). ``gain`` is the
    least-squares slope of the mean prediction against the imposed offset: 0 for a
    student that reads the walls, 1 for one that copies the measured curvature (in
    closed loop, an integrator: any bias drifts).
    """
    ck = Path(resolve_checkpoint(checkpoint))
    spec = SnakeSpec()
    loaded = load_checkpoint(ck, spec=spec)
    if not loaded.config.steers:
        raise SpecError(f"{checkpoint} has no curvature channel (steer=False)")
    cal_path = ck / "calibration.json"
    cal = Calibration.load(cal_path) if cal_path.exists() else Calibration.default(spec)
    window_s = (loaded.config.window + 40) * spec.control_period_s
    if not duration_s >= window_s:
        raise SpecError(f"duration_s={duration_s} must be at least {window_s:g} s (one field window and one record)")
    model = loaded.model.eval().float()
    jm0 = grid_to_joints(loaded.config.n_s, spec.n_joints)[0]
    k_b = output_channels(loaded.config).index(STEER_CHANNEL)
    pred = []
    for b0 in offsets:
        rec = _Recorder(GaitPipeline(_ConstantHeadOffset(b0), name="diagnostic", slip_factor=slip_factor), cal,
                        n_s=loaded.config.n_s, window=loaded.config.window, every=40, expert=SteerExpertConfig())
        run_traversal(Rig(build_scene(scene), seed=scene.seed), rec,
                      config=LoopConfig(time_limit_s=float(duration_s), log_sensors=False), seed=scene.seed)
        with torch.inference_mode():
            u = model(torch.from_numpy(np.stack(rec.X))).numpy()
        pred.append(float(np.mean(u[:, k_b] @ jm0)))
    x, y = np.asarray(offsets, float), np.asarray(pred)
    gain = float(np.polyfit(x, y, 1)[0])
    return {"gain": gain, "offsets_rad": x.tolist(), "predicted_rad": y.tolist(), "scene": scene.to_dict(),
            "duration_s": float(duration_s)}


def _outcome_counts(summaries: Sequence[dict]) -> dict[str, dict[str, int]]:
    """{fixture: {outcome: scenes}} of episode summaries."""
    out: dict[str, dict[str, int]] = {}
    for s in summaries:
        fx = out.setdefault(s["fixture"], {})
        fx[s["outcome"]] = fx.get(s["outcome"], 0) + 1
    return out


def _copy_calibration(base: str | Path, checkpoint: Path) -> None:
    """The student reads its fields with the calibration its windows were recorded with
    (the base checkpoint's; without one a checkpoint falls back to the spec's default)."""
    src = Path(base) / "calibration.json"
    if src.exists():
        shutil.copyfile(src, checkpoint / "calibration.json")
    else:
        (checkpoint / "calibration.json").unlink(missing_ok=True)


def steer_card(out: str | Path) -> tuple[dict, str]:
    """The data card of a `run_steer_dagger` directory: (numbers, Markdown).

    Per round: the driver, scenes and outcomes per fixture, windows (= labels: one expert
    label per window), windows per fixture × κ band × friction band, the share of windows
    whose label bends (|b at joint 0| > 0.01 rad) and of those that turn left (b < −0.01 rad)
    and right (b > 0.01 rad), the scenes whose labels turn both ways (an S-bend's reversal
    reached), and simulated and wall time.
    """
    out = Path(out)
    rep = json.loads((out / "steer_dagger.json").read_text())
    mixes = [row.get("mix") or rep["config"].get("mix") for row in rep["rounds"]]  # None: not recorded
    k_lo = min((float(m["clearance"][0]) for m in mixes if m), default=SceneMix().clearance[0])
    k_hi = max((float(m["clearance"][1]) for m in mixes if m), default=SceneMix().clearance[1])
    kb = (min(k_lo, 1.35), 1.5, 1.7, max(k_hi, 1.9) + 0.01)
    mb = (0.2, 0.4, 0.55, 0.71)
    n_joints = SnakeSpec().n_joints
    rounds = []
    for row, mix in zip(rep["rounds"], mixes):
        d = out / f"round{row['round']}"
        cells: dict[str, int] = {}
        sums = []
        n_win = n_left = n_right = n_reversing = 0
        sim_s = wall_s = 0.0
        for f in sorted(d.glob("scene_*.npz")):
            if f.name.endswith(".tmp.npz"):
                continue
            with np.load(f, allow_pickle=False) as z:
                s = json.loads(str(z["summary"]))
                b = z["B"]
            sums.append(s)
            fx, k, mu = s["fixture"], s["scene"]["clearance"], s["scene"]["friction"]
            ki = int(np.searchsorted(kb, k, side="right")) - 1
            mi = int(np.searchsorted(mb, mu, side="right")) - 1
            key = f"{fx} · κ {kb[ki]:.2f}-{kb[ki + 1]:.2f} · μ {mb[mi]:.2f}-{mb[mi + 1]:.2f}"
            cells[key] = cells.get(key, 0) + len(b)
            n_win += len(b)
            b_head = b @ grid_to_joints(b.shape[1], n_joints)[0] if len(b) else np.zeros(0)
            n_left += int(np.sum(b_head < -0.01))
            n_right += int(np.sum(b_head > 0.01))
            n_reversing += bool(np.any(b_head < -0.01) and np.any(b_head > 0.01))
            sim_s += s["t_s"]
            wall_s += s["wall_s"]
        rounds.append({"round": row["round"], "driver": row["driver"], "mix": mix,
                       "time_limit_s": row.get("time_limit_s", rep["config"].get("time_limit_s")), "n_scenes": len(sums),
                       "self_read_gain": row.get("self_read", {}).get("gain"),
                       "outcomes": _outcome_counts(sums), "n_windows": n_win, "n_labels": n_win, "bending_share": (n_left + n_right) / max(n_win, 1),
                       "left_share": n_left / max(n_win, 1), "right_share": n_right / max(n_win, 1),
                       "n_reversing_scenes": n_reversing,
                       "sim_s": sim_s, "wall_s": wall_s, "cells": dict(sorted(cells.items()))})
    card = {"config": rep["config"], "code_version": rep["code_version"], "rounds": rounds,
            "total": {"n_scenes": sum(r["n_scenes"] for r in rounds), "n_labels": sum(r["n_labels"] for r in rounds)}}
    has_sr = any(r["self_read_gain"] is not None for r in rounds)  # a run that measured it (round 6 on)
    corr = ("are labelled 0 (the curvature channel alone, over the nominal wave; the student starts from "
            f"{rep['config']['base_operator']})" if rep["config"].get("corrections") == "zero"
            else f"are the base student's own output ({rep['config']['base_operator']})")
    noise = rep["config"].get("noise", {})
    noise_txt = (f" The driver's b_0 carried an Ornstein-Uhlenbeck offset (std {noise['std_rad']:g} rad, "
                 f"τ {noise['tau_s']:g} s) in the first {rep['config'].get('noise_rounds', 1)} round(s); "
                 "the labels are the expert's." if noise.get("std_rad", 0) > 0 else "")
    if rep["config"].get("mirror"):
        noise_txt += (" Training added every window's left-right mirror image (b negated; `--mirror`), "
                      "which the counts below leave out.")
    lines = ["# Steering DAgger data card", "",
             "One label per recorded window: the privileged centreline expert's offset field b(s) "
             f"(`snakeop.experiments.steer_dagger`); the ΔA/Δφ/Δk channels of each window {corr}.{noise_txt}", "",
             f"Total: {card['total']['n_scenes']} scenes, {card['total']['n_labels']} labels.", "",
             "| round | driver | scenes drawn (κ; elbow / arc / S-bend shares; time limit) | scenes | labels | bending labels "
             "| left / right | scenes turning both ways "
             "| outcomes (success / jam / timeout) | sim h | wall h |" + (" self-read gain of its student |" if has_sr else ""),
             "|---|---|---|---|---|---|---|---|---|---|---|" + ("---|" if has_sr else "")]
    for r in rounds:
        oc = "; ".join(f"{fx} {v.get('success', 0)}/{v.get('jam', 0)}/{v.get('timeout', 0) + v.get('abort', 0)}"
                       for fx, v in sorted(r["outcomes"].items()))
        m = r["mix"]
        drawn = (f"{m['clearance'][0]:g}-{m['clearance'][1]:g}; {m['elbow']:g} / {m['arc']:g} / {m['s_bend']:g}"
                 + (f", {m['blocks']:g} of the bends walled with blocks" if m.get("blocks") else "")
                 if m else "–") + ("" if r["time_limit_s"] is None else f"; {r['time_limit_s']:g} s")
        lines.append(f"| {r['round']} | {r['driver']} | {drawn} | {r['n_scenes']} | {r['n_labels']} | "
                     f"{100 * r['bending_share']:.0f} % | {100 * r['left_share']:.0f} % / "
                     f"{100 * r['right_share']:.0f} % | {r['n_reversing_scenes']} | {oc} | {r['sim_s'] / 3600:.2f} | {r['wall_s'] / 3600:.2f} |"
                     + ((" – |" if r["self_read_gain"] is None else f" {r['self_read_gain']:.2f} |") if has_sr else ""))
    lines += ["", "Labels per fixture × κ band × friction band (all rounds):", "", "| cell | labels |", "|---|---|"]
    tot: dict[str, int] = {}
    for r in rounds:
        for k, v in r["cells"].items():
            tot[k] = tot.get(k, 0) + v
    lines += [f"| {k} | {v} |" for k, v in sorted(tot.items())]
    return card, "\n".join(lines) + "\n"
