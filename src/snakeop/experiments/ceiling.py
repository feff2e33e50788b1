"""The reachable ceiling per scene cell: the best progress any gait of a rich family reaches.

For every cell of a campaign design (fixture × clearance κ × friction μ; elbows also
× bend radius; shipped centreline passages, ``passage:<name>``, as fixtures too) a
privileged search looks for the best gait of the family

    q_i(t) = A (1 + m (s_i - 1/2)) sin(2 pi f t + i phi) + b_i(t),   stiffness k,
    b_i(t) = -g l c(sigma_i(t))     (bends only: elbows and curved passages; g = 0 elsewhere),

i.e. the serpenoid with a travelling amplitude modulation m and the impedance k
(`snakeop.experiments.physical_limit.GaitFamily`), plus a privileged steering term
for bends: joint i gets the offset that bends the body along the centreline, with
c the centreline curvature at the arclength sigma_i where joint i currently is
(closed loop on the true link positions: "follow the leader") and g a gain of the
search. The sign: joint angle q_i turns link i+1 counter-clockwise relative to link
i, and a body lying on an arc of curvature c (counter-clockwise positive) has
heading_{i+1} = heading_i - l c.

Per cell, two stages:

1. **screen** (cheap): CEM on the mean head progress rate over a short horizon. The
   open-loop family (g = 0) runs as batched `mujoco.rollout` calls; elbows (the
   steering closes a loop) run a Python loop on a `Rig`.
2. **verify**: the best ``verify_top`` screened gaits run the full traversal through
   `snakeop.control.loop.run_traversal` (the campaign's referee: exit at
   ``length_m`` along the centreline within ``time_limit_s``, jam = under 2 cm of
   progress in 10 s). The cell is *passable* iff a verification run succeeds.

One row per cell is appended to a CSV (schema `snakeop.analysis.ceiling.COLUMNS`) as
each cell finishes; a rerun skips the cells already in it. A JSON beside it records
each run's budget, code version and package versions.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from snakeop.analysis.ceiling import (COLUMNS, PARAM_KEYS, CeilingRow, CeilingTable, cell_id, read_rows,
                                      table_supervised)
from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.control.nominal import shipped_nominal
from snakeop.control.supervisor import ProgressProxy, SafetySupervisor, SupervisorConfig
from snakeop.core.contract import Command, Controller, Observation, SceneInfo
from snakeop.core.errors import SpecError
from snakeop.core.provenance import code_version, package_versions
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import CLEARANCE_LEVELS, FIXTURES, FRICTION_LEVELS, Centreline, Scene, SceneParams
from snakeop.dynamics.scene import build_scene
from snakeop.experiments.parallel import ProgressArg, make_backend
from snakeop.experiments.physical_limit import GaitFamily, rollout_progress
from snakeop.experiments.scenarios import PASSAGE_PREFIX, fixture_passage, passage_fixtures

__all__ = ["CeilingConfig", "CeilingGait", "CeilingRun", "cell_scene", "centreline_curvature", "run_ceiling",
           "search_cell", "append_rows", "verify_gait"]

_RAMP_S = 1.0  # amplitude ramp of every gait (as `physical_limit`)
_SKIP_S = 2.0  # the screen's progress rate ignores the first seconds (start-up transient)


# --------------------------------------------------------------------------------------
# the privileged gait


def centreline_curvature(centreline: Centreline) -> tuple[np.ndarray, np.ndarray]:
    """Signed curvature (1/m, counter-clockwise positive) at the polyline's vertices.

    Interior vertex k: the turn between its two segments over the mean of their
    lengths; the end vertices have none. Returns (arclength, curvature), for `np.interp`.
    """
    d = np.diff(centreline.points, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    L = np.linalg.norm(d, axis=1)
    c = np.zeros(len(centreline.points))
    turn = np.angle(np.exp(1j * np.diff(h)))  # wrapped to (-pi, pi]
    c[1:-1] = turn / (0.5 * (L[:-1] + L[1:]))
    return centreline.s.copy(), c


class CeilingGait(Controller):
    """The searched family as a privileged controller (it reads the rig's true link positions).

    Args:
        params: `PARAM_KEYS` values (``steer_gain`` 0 needs no rig).
        supervisor: run the deployed safety supervisor on the gait (None: open loop, as the
            search's screen). Every tick it reads what `GaitPipeline` gives it (the
            observation through `SafetySupervisor.step_observation`, the `ProgressProxy` of
            the measured joints) and acts as it acts there: its amplitude scale multiplies
            each joint's wave (not the steering offset), its stiffness scale each joint's
            stiffness, the damping following the stiffness by the gait's own law. The
            pipeline's command projection is not run (the family's commands are clipped to
            the joint limits). Each command's ``info`` carries ``supervisor_active``.
        supervisor_acts: False: the supervisor only watches (the command is the open-loop
            gait's, ``supervisor_active`` says when it would have stepped in).
    """

    name = "ceiling_gait"
    privileged = True

    def __init__(self, params: Mapping[str, float], *, supervisor: SupervisorConfig | None = None,
                 supervisor_acts: bool = True) -> None:
        missing = [k for k in PARAM_KEYS if k not in params]
        if missing:
            raise SpecError(f"gait parameters missing: {', '.join(missing)}")
        if supervisor is not None and not isinstance(supervisor, SupervisorConfig):
            raise SpecError(f"supervisor must be a SupervisorConfig or None, got {type(supervisor).__name__}")
        self.params = {k: float(params[k]) for k in PARAM_KEYS}
        self.supervisor_config = supervisor
        self.supervisor_acts = bool(supervisor_acts)
        self.supervisor: SafetySupervisor | None = None
        self._rig: Rig | None = None

    def attach(self, rig: Rig) -> None:
        self._rig = rig

    def reset(self, info: SceneInfo, *, seed: int = 0) -> None:  # noqa: ARG002 - deterministic
        sp = info.spec
        p = self.params
        self._dt = sp.control_period_s
        self._lim = sp.joint_limit_rad
        self._shape = p["amplitude_rad"] * (1 + p["modulation"] * (np.asarray(sp.joint_s) - 0.5))
        self._phase = np.arange(sp.n_joints) * p["phase_lag_rad"]
        self._w = 2 * math.pi * p["frequency_hz"]
        k = math.exp(p["log_stiffness"])
        act = sp.actuator
        self._k_range = act.stiffness_range_nm_per_rad
        self._c_law = (act.damping_nms_per_rad, act.stiffness_nm_per_rad, act.damping_range_nms_per_rad)
        self._k = np.full(sp.n_joints, k)
        self._c = self._damping(self._k)
        self._steer = p["steer_gain"] * sp.link_length_m
        self._n = 0
        if self._steer != 0.0:
            scene = info.privileged
            if scene is None or self._rig is None:
                raise SpecError("a steering gait (steer_gain != 0) needs the scene and the rig (privileged)")
            self._centre = scene.centreline
            self._s_tab, self._c_tab = centreline_curvature(scene.centreline)
        if self.supervisor_config is not None:
            self.supervisor = SafetySupervisor(sp, self.supervisor_config)
            self._progress = ProgressProxy(sp.control_period_s, p["frequency_hz"])
            self._q_prev = np.zeros(sp.n_joints)

    def _damping(self, k: np.ndarray) -> np.ndarray:
        """The servo damping that goes with stiffness ``k``: the spec's ratio kept (∝ √k), clipped."""
        c0, k0, c_range = self._c_law
        return np.clip(c0 * np.sqrt(k / k0), *c_range)

    def offsets(self) -> np.ndarray:
        """b_i = -g l c(sigma_i): the steering offset of every joint from the true joint positions."""
        xy = self._rig.link_poses()[1:, :2]  # joint i is link i+1's front joint
        s, _, _ = self._centre.project(xy)
        return -self._steer * np.interp(s, self._s_tab, self._c_tab)

    def step(self, obs: Observation) -> Command:
        t = self._n * self._dt
        self._n += 1
        wave = min(1.0, t / _RAMP_S) * self._shape
        k, c, info = self._k, self._c, {}
        if self.supervisor is not None:
            a = self.supervisor.step_observation(obs, progress=self._progress(obs.q, self._q_prev))
            if self.supervisor_acts:
                wave = wave * a.amp_scale
                k = np.clip(k * a.stiffness_scale, *self._k_range)
                c = self._damping(k)
            info = {"supervisor_active": bool(a.active), "current_limit": bool(self.supervisor.current_limit_active)}
        q = wave * np.sin(self._w * t + self._phase)
        if self._steer != 0.0:
            q = q + self.offsets()
        q = np.clip(q, -self._lim, self._lim)
        if self.supervisor is not None:
            self._q_prev = q
        return Command(q, k.copy(), c.copy(), info=info)


def _x_to_params(x: np.ndarray) -> dict[str, float]:
    return {k: float(v) for k, v in zip(PARAM_KEYS, x)}


def rig_progress(scene: Scene, xs: np.ndarray, *, horizon_s: float, skip_s: float = _SKIP_S) -> np.ndarray:
    """Mean head speed along the centreline (m/s) after ``skip_s`` of each gait (rows of ``xs``, 6 columns),
    closed loop on one `Rig` (ideal sensors; the gait reads only ground truth)."""
    rig = Rig(scene, sensor_noise=False)
    sp = scene.snake
    n_ticks = int(round(horizon_s / sp.control_period_s))
    i0 = int(round(skip_s / sp.control_period_s))
    info = SceneInfo(spec=sp, forward_speed_m_s=0.0, privileged=scene)
    c = scene.centreline
    out = np.empty(len(xs))
    for b, x in enumerate(np.atleast_2d(xs)):
        obs = rig.reset()
        g = CeilingGait(_x_to_params(x))
        g.attach(rig)
        g.reset(info)
        s0 = math.nan
        for n in range(n_ticks):
            rig.apply(g.step(obs))
            if n + 1 == i0:
                s0 = c.project_point(*rig.data.site_xpos[rig.head_site, :2])[0]
        s1 = c.project_point(*rig.data.site_xpos[rig.head_site, :2])[0]
        out[b] = (s1 - s0) / ((n_ticks - i0) * sp.control_period_s)
    return out


def verify_gait(scene: Scene, params: Mapping[str, float], *, time_limit_s: float,
                supervisor: SupervisorConfig | None = None, supervisor_acts: bool = True) -> dict[str, Any]:
    """A full traversal of one gait under the campaign's referee (with ``supervisor``: under the
    safety supervisor, or watched by it with ``supervisor_acts=False``; `CeilingGait`); returns
    the evidence, with the share of ticks the supervisor was (or would have been) engaged
    (0 without one) and the share on which a skin strip carried more than the max safe skin
    load (the true load)."""
    rig = Rig(scene, sensor_noise=False)
    tr = run_traversal(rig, CeilingGait(params, supervisor=supervisor, supervisor_acts=supervisor_acts),
                       config=LoopConfig(time_limit_s=time_limit_s, log_sensors=False))
    hs = tr.log["head_s"]
    outcome = tr.meta["outcome"]
    return {"outcome": outcome, "success": outcome == "success",
            "time_to_exit_s": float(tr.log["t"][-1]) if outcome == "success" else math.nan,
            "progress_m": float(np.max(hs)), "jam_head_s": float(np.max(hs)) if outcome == "jam" else math.nan,
            "sim_s": float(tr.log["t"][-1]), "supervisor_share": float(np.mean(tr.log["supervisor_active"])),
            "over_safe_load_share": float(np.mean(np.max(tr.log["pressure"], axis=1)
                                                  > scene.snake.sensors.max_safe_skin_load_n))}


# --------------------------------------------------------------------------------------
# the search of one cell


@dataclass(frozen=True)
class CeilingConfig:
    """Cells and budget of a ceiling search.

    Attributes:
        fixtures, clearances, frictions: the cells (every combination); a fixture is one
            of `FIXTURES` or a shipped passage ``passage:<name>`` (its own exit distance;
            searched with the steering term when its centreline bends).
        bend_radii_m: elbow radii (every elbow cell is searched at each; one that does
            not fit its κ is recorded ``unbuildable``).
        length_m: exit distance (m); elbows get at least the bend plus ``elbow_exit_margin_m``
            (as campaigns, `snakeop.experiments.campaign.elbow_length_m`).
        time_limit_s: the verification run's time limit (s).
        population, iterations, horizon_s: the screen's CEM budget per cell.
        verify_top: full-length runs of the best screened gaits per cell (best first;
            later ones only while none passed).
        verify_seeds: when none of those passed, also run the search's seed gaits in
            full (the nominal wave and a low, long wave, steered in bends): a short
            screen can rank a fast starter above a gait that passes, and the ceiling
            must not fall below a gait the search was handed.
        steer_gain: search range of the steering gain g (elbows).
        seed: CEM seed.
        supervised: verify under the deployed safety supervisor (`SupervisorConfig()`, as every
            controller's pipeline runs it; `CeilingGait`): a cell is then passable only by a
            gait that passes while the supervisor holds the robot inside its current and skin
            load limits. The screen stays open loop. A table is verified one way: a run that
            would extend a table verified the other way is refused.
        seed_table: another ceiling table (CSV path); where it passed a cell, its gait for the
            cell is the cell's first warm start (screened in the first population and, with
            ``verify_seeds``, verified when no top screened gait passes). A supervised search
            seeded with the open-loop table thus re-verifies, under the supervisor, the
            gait that passed the cell open loop, so it cannot lose that gait to search noise.
    """

    fixtures: tuple[str, ...] = FIXTURES
    clearances: tuple[float, ...] = CLEARANCE_LEVELS
    frictions: tuple[float, ...] = FRICTION_LEVELS
    bend_radii_m: tuple[float, ...] = (0.4, 0.5, 0.7)
    length_m: float = 1.0
    elbow_exit_margin_m: float = 0.15
    time_limit_s: float = 60.0
    population: int = 8
    iterations: int = 2
    horizon_s: float = 6.0
    verify_top: int = 2
    verify_seeds: bool = True
    steer_gain: tuple[float, float] = (0.0, 2.0)
    seed: int = 0
    supervised: bool = False
    seed_table: str | None = None

    def __post_init__(self) -> None:
        put = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 - frozen dataclass normalisation
        put("fixtures", tuple(self.fixtures))
        for f in self.fixtures:
            if f not in FIXTURES and f not in passage_fixtures():
                raise SpecError(f"fixtures: unknown fixture {f!r} "
                                f"(valid: {', '.join(FIXTURES + passage_fixtures())})")
        for name in ("clearances", "frictions", "bend_radii_m", "steer_gain"):
            put(name, tuple(float(v) for v in getattr(self, name)))
        if not (self.fixtures and self.clearances and self.frictions and self.bend_radii_m):
            raise SpecError("fixtures, clearances, frictions and bend_radii_m must each name at least one level")
        if len(self.steer_gain) != 2 or self.steer_gain[0] > self.steer_gain[1]:
            raise SpecError(f"steer_gain must be a (low, high) range, got {self.steer_gain}")
        for name, lo in (("population", 2), ("iterations", 1), ("verify_top", 1)):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < lo:
                raise SpecError(f"{name} must be an integer >= {lo}, got {v!r}")
        if not self.horizon_s > _SKIP_S + 0.5:
            raise SpecError(f"horizon_s must exceed {_SKIP_S + 0.5} s (the screen skips the first {_SKIP_S} s)")
        if not self.time_limit_s > 0:
            raise SpecError(f"time_limit_s must be positive, got {self.time_limit_s}")
        if not isinstance(self.supervised, bool):
            raise SpecError(f"supervised must be a bool, got {self.supervised!r}")
        if self.seed_table is not None:
            put("seed_table", str(self.seed_table))
            if not Path(self.seed_table).is_file():
                raise SpecError(f"seed_table {self.seed_table}: no such file")

    def cells(self) -> list[dict[str, Any]]:
        """One task per cell (plain data), in fixture, κ, μ, radius order."""
        out = []
        budget = dict(population=self.population, iterations=self.iterations, horizon_s=self.horizon_s,
                      verify_top=self.verify_top, verify_seeds=self.verify_seeds, steer_gain=list(self.steer_gain),
                      seed=self.seed, time_limit_s=self.time_limit_s, supervised=self.supervised)
        for f in self.fixtures:
            # a shipped passage exits at its own distance (its file read once per fixture)
            passage_exit = round(fixture_passage(f).exit_distance_m, 3) if f.startswith(PASSAGE_PREFIX) else None
            for k in self.clearances:
                for mu in self.frictions:
                    for r in (self.bend_radii_m if f == "elbow" else (None,)):
                        if passage_exit is not None:
                            length = passage_exit
                        elif r is None:
                            length = self.length_m
                        else:
                            length = round(max(self.length_m, 0.5 * math.pi * r + self.elbow_exit_margin_m), 3)
                        out.append({"cell_id": cell_id(f, k, mu, r), "fixture": f, "clearance": k, "friction": mu,
                                    "bend_radius_m": r, "length_m": length, **budget})
        return out

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


def _cem(score: Callable[[np.ndarray], np.ndarray], lo: np.ndarray, hi: np.ndarray, seeds: np.ndarray, *,
         population: int, iterations: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Cross-entropy maximisation; the first population starts with ``seeds``. Returns every (x, score)."""
    mu, sigma = 0.5 * (lo + hi), 0.35 * (hi - lo)
    n_elite = max(2, population // 4)
    X, V = [], []
    for it in range(iterations):
        xs = np.clip(mu + sigma * rng.standard_normal((population, len(mu))), lo, hi)
        if it == 0:
            k = min(len(seeds), population)
            xs[:k] = np.clip(seeds[:k], lo, hi)
        v = np.nan_to_num(score(xs), nan=-np.inf)
        X.append(xs)
        V.append(v)
        elite = xs[np.argsort(-v)[:n_elite]]
        mu = 0.3 * mu + 0.7 * elite.mean(axis=0)
        sigma = np.maximum(0.3 * sigma + 0.7 * elite.std(axis=0), 0.03 * (hi - lo))
    return np.concatenate(X), np.concatenate(V)


def _seeds(scene: Scene, steer: bool, warm: Sequence[Mapping[str, float]]) -> np.ndarray:
    """The CEM's first candidates: the spec's open-space wave, a low long wave that takes
    elbows, the shipped tuned nominal (every controller's nominal in the campaigns), then
    the warm starts; steered with g = 1 in bends."""
    sp = scene.snake
    g = 1.0 if steer else 0.0
    logk = math.log(sp.actuator.stiffness_nm_per_rad)
    tuned = shipped_nominal()
    rows = [[sp.gait.amplitude_rad, sp.gait.phase_lag_rad, sp.gait.frequency_hz, 0.0, logk, g],
            [0.25, -1.5, sp.gait.frequency_hz, 0.0, logk, g],  # a low, long-wave gait that takes elbows
            [tuned.amplitude_rad, tuned.phase_lag_rad, tuned.omega_rad_s / (2 * math.pi), 0.0,
             math.log(tuned.stiffness_nm_per_rad), g]]
    rows += [[float(w[k]) for k in PARAM_KEYS] for w in warm]
    out = np.array(rows, dtype=float)
    if not steer:
        out[:, 5] = 0.0
    return out


def cell_scene(fixture: str, clearance: float, friction: float, length_m: float,
               bend_radius_m: float | None = None) -> tuple[Scene, bool]:
    """The scene of one cell (payload 0, scene seed 0) and whether its gaits steer (an elbow,
    or a shipped passage whose centreline bends; a passage exits at its own distance).

    Raises:
        SpecError: the cell cannot be built (e.g. an elbow too tight for its κ).
    """
    if fixture.startswith(PASSAGE_PREFIX):
        scene = build_scene(fixture_passage(fixture, clearance).with_(friction=friction))
        return scene, bool(np.max(np.abs(centreline_curvature(scene.centreline)[1])) > 1e-6)
    kw = dict(fixture=fixture, clearance=clearance, friction=friction, length_m=length_m)
    if bend_radius_m is not None:
        kw["bend_radius_m"] = bend_radius_m
    return build_scene(SceneParams(**kw)), bend_radius_m is not None


def search_cell(task: Mapping[str, Any], *, family: GaitFamily = GaitFamily()) -> dict[str, Any]:
    """Screen and verify one cell; returns its CSV record values (`COLUMNS`)."""
    t0 = time.perf_counter()
    fixture = task["fixture"]
    r = task.get("bend_radius_m")
    row: dict[str, Any] = {c: math.nan for c in COLUMNS}
    row.update(cell_id=task["cell_id"], fixture=fixture, clearance=float(task["clearance"]),
               friction=float(task["friction"]), bend_radius_m=math.nan if r is None else float(r),
               length_m=float(task["length_m"]), time_limit_s=float(task["time_limit_s"]), passable=False,
               outcome="", population=int(task["population"]), iterations=int(task["iterations"]),
               horizon_s=float(task["horizon_s"]), n_screen=0, screen_sim_s=0.0, n_verify=0, verify_sim_s=0.0,
               seed=int(task["seed"]), code_version=code_version(), note="")
    try:
        scene, steer = cell_scene(fixture, float(task["clearance"]), float(task["friction"]), float(task["length_m"]),
                                  None if r is None else float(r))
    except SpecError as exc:
        row.update(status="unbuildable", note=str(exc).split("\n")[0], wall_s=time.perf_counter() - t0)
        return row
    b = family.bounds()
    g_lo, g_hi = task["steer_gain"] if steer else (0.0, 0.0)
    lo = np.concatenate([b[:, 0], [g_lo]])
    hi = np.concatenate([b[:, 1], [g_hi]])
    H = float(task["horizon_s"])
    if steer:
        score = lambda xs: rig_progress(scene, xs, horizon_s=H)  # noqa: E731
    else:
        score = lambda xs: rollout_progress(scene, xs[:, :5], horizon_s=H, skip_s=_SKIP_S)  # noqa: E731
    rng = np.random.default_rng(int(task["seed"]))
    seeds = _seeds(scene, steer, task.get("warm", ()))
    X, V = _cem(score, lo, hi, seeds, population=int(task["population"]), iterations=int(task["iterations"]), rng=rng)
    row.update(n_screen=len(V), screen_sim_s=len(V) * H)
    order = list(np.argsort(-V)[: int(task["verify_top"])])
    if task.get("verify_seeds", False):  # then the seed gaits (the CEM's first rows), best screened first
        n_seed = min(len(seeds), int(task["population"]))
        order += sorted((j for j in range(n_seed) if j not in order), key=lambda j: -V[j])
    best: tuple[dict, dict, float] | None = None
    for j in order:
        p = _x_to_params(X[j])
        ev = verify_gait(scene, p, time_limit_s=float(task["time_limit_s"]),
                         supervisor=SupervisorConfig() if task.get("supervised", False) else None)
        row["n_verify"] += 1
        row["verify_sim_s"] += ev["sim_s"]
        better = (best is None or (ev["success"], -ev["time_to_exit_s"] if ev["success"] else ev["progress_m"])
                  > (best[1]["success"], -best[1]["time_to_exit_s"] if best[1]["success"] else best[1]["progress_m"]))
        if better:
            best = (p, ev, float(V[j]))
        if ev["success"]:
            break
    p, ev, v = best
    row.update(p)
    row.update(status="ok", passable=bool(ev["success"]), outcome=ev["outcome"], time_to_exit_s=ev["time_to_exit_s"],
               progress_m=ev["progress_m"], jam_head_s=ev["jam_head_s"], screen_speed_m_s=v,
               wall_s=time.perf_counter() - t0)
    return row


def _cell_task(task: Mapping[str, Any]) -> dict[str, Any]:
    """Worker: one cell; an unexpected failure becomes an ``error`` row (the run goes on)."""
    try:
        return search_cell(task)
    except Exception as exc:  # noqa: BLE001 - recorded per cell
        row = {c: math.nan for c in COLUMNS}
        row.update({k: task[k] for k in ("cell_id", "fixture", "clearance", "friction", "length_m", "time_limit_s",
                                         "population", "iterations", "horizon_s", "seed")})
        row.update(bend_radius_m=math.nan if task.get("bend_radius_m") is None else task["bend_radius_m"],
                   status="error", passable=False, outcome="", n_screen=0, n_verify=0, code_version=code_version(),
                   note=f"{type(exc).__name__}: {exc}".split("\n")[0])
        return row


# --------------------------------------------------------------------------------------
# the table writer and the resumable run


def append_rows(path: str | Path, rows: Sequence[Mapping[str, Any]]) -> None:
    """Append rows to a ceiling CSV (header first if the file is new), flushed to disk."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    new = not path.exists() or path.stat().st_size == 0
    with path.open("a", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=list(COLUMNS))
        if new:
            w.writeheader()
        for r in rows:
            w.writerow(CeilingRow.from_record(r).to_record())
        fh.flush()
        os.fsync(fh.fileno())


@dataclass(frozen=True)
class CeilingRun:
    """What one `run_ceiling` call did."""

    csv_path: str
    n_cells: int
    n_skipped: int
    rows: tuple[CeilingRow, ...] = field(default=())  # the rows this call added
    wall_s: float = 0.0

    @property
    def n_new(self) -> int:
        return len(self.rows)


def _seed_gait(table: CeilingTable, task: Mapping[str, Any]) -> list[dict[str, float]]:
    """The seed table's gait for the task's cell, where that table passed it (`CeilingConfig.seed_table`)."""
    row = table.rows.get(task["cell_id"])
    return [row.params] if row is not None and row.status == "ok" and row.passable else []


def _warm_starts(done: Sequence[CeilingRow], task: Mapping[str, Any], k: int = 2) -> list[dict[str, float]]:
    """The best gaits of finished passable cells of the same fixture (and radius), nearest in (κ, μ) first."""
    same = [r for r in done if r.status == "ok" and r.passable and r.fixture == task["fixture"]
            and (task["bend_radius_m"] is None or r.bend_radius_m == task["bend_radius_m"])]
    same.sort(key=lambda r: abs(r.clearance - task["clearance"]) / 0.1 + abs(r.friction - task["friction"]) / 0.1)
    return [r.params for r in same[:k]]


def run_ceiling(config: CeilingConfig, *, csv_path: str | Path, backend: str = "local", workers: int | None = 1,
                address: str | None = None, progress: ProgressArg = None, command: str = "") -> CeilingRun:
    """Search every cell of ``config`` not yet in ``csv_path``; one row is appended per finished cell.

    ``ceiling.json`` beside the CSV gets one entry per call: the budget, the cells it
    ran, the code version, the package versions and (if given) the command line.
    """
    t0 = time.perf_counter()
    csv_path = Path(csv_path)
    done = read_rows(csv_path)
    was = table_supervised(csv_path)
    if done and was is not None and was != config.supervised:
        how = lambda b: "under the safety supervisor" if b else "without the supervisor"  # noqa: E731
        raise SpecError(f"{csv_path.name} was verified {how(was)}: a run {how(config.supervised)} "
                        f"needs a table of its own ({'drop' if was else 'add'} --supervised, or another --out)")
    have = {r.cell_id for r in done}
    cells = config.cells()
    seeded = CeilingTable(read_rows(config.seed_table)) if config.seed_table else CeilingTable(())
    todo = [dict(c, warm=_seed_gait(seeded, c) + _warm_starts(done, c)) for c in cells if c["cell_id"] not in have]
    added: list[CeilingRow] = []
    if todo:
        if backend == "local":
            workers = min(workers or os.cpu_count() or 1, len(todo))
        be = make_backend(backend, workers=workers, address=address)
        complete = False
        try:
            for rec in be.map_unordered(_cell_task, todo, progress=progress):
                append_rows(csv_path, [rec])
                added.append(CeilingRow.from_record(rec))
            complete = True
        finally:
            be.close()
            if added:  # an interrupted run still records the budget of the rows it wrote
                _record_run(csv_path.with_suffix(".json"), config, todo, added, time.perf_counter() - t0, command,
                            complete)
    return CeilingRun(csv_path=str(csv_path), n_cells=len(cells), n_skipped=len(cells) - len(todo),
                      rows=tuple(added), wall_s=time.perf_counter() - t0)


def _record_run(path: Path, config: CeilingConfig, todo: list, added: list[CeilingRow], wall_s: float,
                command: str, complete: bool) -> None:
    meta = json.loads(path.read_text(encoding="utf-8")) if path.exists() else {"table": path.with_suffix(".csv").name,
                                                                               "columns": list(COLUMNS), "runs": []}
    meta["runs"].append({
        "config": config.to_dict(), "command": command, "cells": [r.cell_id for r in added],
        "n_new": len(added), "complete": complete, "wall_s": round(wall_s, 1),
        "screen_sim_s": sum(r.screen_sim_s for r in added), "verify_sim_s": sum(r.verify_sim_s for r in added),
        "code_version": code_version(), "package_versions": package_versions(),
    })
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(meta, indent=1) + "\n", encoding="utf-8")
    tmp.replace(path)
