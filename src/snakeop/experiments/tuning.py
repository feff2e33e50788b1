"""Tuning on training scenes (never a campaign's): the nominal gait and the impedance baseline.

**The nominal gait** (`tune_nominal`, ``snakeop tune``): the constant serpenoid
(A, φ, f) and servo stiffness k every controller corrects. One stated procedure:

1. Scenes: the campaign's `ScenarioSpace` (elbows included: no symmetric wave passes
   them, which lowers every candidate's score alike), sampled by `sample_design` with
   the *training design seeds* `TRAINING_DESIGN_SEEDS` (7 000 001: search scenes,
   7 000 002: held-back verification scenes). No campaign, preset or test design uses
   a design seed ≥ 7 000 000.
2. Search: the cross-entropy method over (A, φ, f, log k) in `NominalTuningConfig`'s
   box; each candidate is scored by open-loop batched `mujoco.rollout` runs
   (`snakeop.experiments.physical_limit.rollout_progress`, no modulation) on every
   search scene: per scene the head's mean centreline speed after ``skip_s``, and a
   predicted success when that speed would reach the scene's exit within the time
   limit. Candidates rank by mean predicted success, then mean speed.
3. Verification: the ``n_verify`` best distinct candidates of the search (rounded to
   the precision the gait file ships), plus the spec's open-space default as a
   reference, run closed-loop through the fixed baseline's pipeline (supervisor and
   projection on) on the held-back scenes, with each scenario's trial seed and
   disturbances and the paper preset's loop (time limit, exit distance of the space).
   They rank by success rate, then mean final centreline progress; the first is the
   nominal gait.

The budget (rollouts, traversals, simulated and wall seconds) and every score are in
the result, with the scenes, the code version and the package versions; CEM iterations
and verification traversals are checkpointed to a JSON file, so an interrupted run
resumes where it stopped.

**The impedance baseline** (`tune_impedance_baseline`): a full grid over (g_k, g_a,
load_threshold) on a fixed set of validation scenes (seeds 10_000+, disjoint from every
campaign design) around a given nominal gait, each trial up to ``time_limit_s``;
configurations are ranked by success rate, then by mean centreline progress. The
budget is the grid size × the scene count traversals.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from snakeop.control.fixed import fixed_open_space, fixed_serpenoid
from snakeop.control.impedance_baseline import impedance_adaptive, ImpedanceGains
from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.core.config import known_kwargs
from snakeop.core.errors import SpecError, check_positive
from snakeop.core.provenance import code_version, package_versions
from snakeop.dynamics.disturbances import disturbance_from_dict
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.experiments.campaign import ScenarioSpace, sample_design, scene_params
from snakeop.experiments.parallel import make_backend
from snakeop.experiments.physical_limit import rollout_progress
from snakeop.serpenoid.gait import SerpenoidParams
from snakeop.serpenoid.gait_file import NominalGait, save_gait

__all__ = ["TRAINING_DESIGN_SEEDS", "NominalTuningConfig", "VALIDATION_SCENES", "tune_impedance_baseline",
           "tune_nominal", "write_nominal"]

#: Design seeds of the training scenes (`sample_design`): search and held-back verification.
#: No campaign, preset or test design uses a design seed >= 7_000_000.
TRAINING_DESIGN_SEEDS = {"search": 7_000_001, "verify": 7_000_002}

VALIDATION_SCENES = (
    SceneParams(fixture="straight", clearance=1.4, friction=0.45, length_m=0.6, seed=10_001),
    SceneParams(fixture="elbow", clearance=1.6, friction=0.32, length_m=1.0, bend_radius_m=0.5, seed=10_002),
    SceneParams(fixture="rubble", clearance=1.2, friction=0.56, length_m=0.6, seed=10_003),
    SceneParams(fixture="tray", clearance=1.8, friction=0.45, length_m=0.6, seed=10_004),
    SceneParams(fixture="straight", clearance=1.8, friction=0.24, length_m=0.6, seed=10_005),
    SceneParams(fixture="tray", clearance=1.2, friction=0.68, length_m=0.6, seed=10_006),
)


def _trial(args):
    gains, params, tl, nominal = args
    tr = run_traversal(Rig(build_scene(params), seed=params.seed), impedance_adaptive(gains=gains, nominal=nominal),
                       config=LoopConfig(time_limit_s=tl), seed=params.seed)
    return tr.meta["success"], float(tr.log["head_s"][-1])


def tune_impedance_baseline(*, g_k=(0.0, 1.0, 2.0), g_a=(0.4, 0.8), thresholds=(0.2, 0.4),
                            scenes=VALIDATION_SCENES, time_limit_s: float = 25.0, workers: int = 2,
                            nominal: SerpenoidParams | None = None) -> dict:
    """Grid search around ``nominal`` (None: the shipped tuned gait); every configuration's score and the best."""
    grid = [ImpedanceGains(g_k=a, g_a=b, load_threshold=c) for a, b, c in itertools.product(g_k, g_a, thresholds)]
    tasks = [(g, p, time_limit_s, nominal) for g in grid for p in scenes]
    be = make_backend("local", workers=workers)
    try:
        results = list(be.map_unordered(_trial_indexed, list(enumerate(tasks))))
    finally:
        be.close()
    res = dict(results)
    rows = []
    for gi, g in enumerate(grid):
        r = [res[gi * len(scenes) + k] for k in range(len(scenes))]
        rows.append({"gains": asdict(g), "success_rate": float(np.mean([s for s, _ in r])),
                     "mean_progress_m": float(np.mean([d for _, d in r]))})
    rows.sort(key=lambda d: (d["success_rate"], d["mean_progress_m"]), reverse=True)
    return {"budget_traversals": len(tasks), "time_limit_s": time_limit_s, "n_scenes": len(scenes),
            "nominal": None if nominal is None else nominal.to_dict(), "best": rows[0], "all": rows}


def _trial_indexed(item):
    i, task = item
    return i, _trial(task)




# --------------------------------------------------------------------------------------
# the nominal gait

_PARAM_KEYS = ("amplitude_rad", "phase_lag_rad", "frequency_hz", "log_stiffness")
#: Precision the shipped gait file carries (A, φ in rad, f in Hz, k in N m/rad).
_ROUND = {"amplitude_rad": 0.01, "phase_lag_rad": 0.01, "frequency_hz": 0.01, "stiffness_nm_per_rad": 0.1}


@dataclass(frozen=True)
class NominalTuningConfig:
    """The stated procedure and budget of `tune_nominal` (frozen, validated; see the module docstring).

    Attributes:
        n_search_scenes: training scenes every CEM candidate is rolled out on.
        n_verify_scenes: held-back training scenes of the closed-loop verification.
        population: CEM candidates per iteration.
        iterations: CEM iterations.
        elite_frac: share of a population that refits the CEM distribution.
        horizon_s: open-loop rollout horizon (s).
        skip_s: start-up excluded from a rollout's mean speed (s).
        n_verify: best distinct search candidates verified closed-loop.
        time_limit_s: traversal time limit (s); also the predicted-success horizon.
        length_m: centreline distance to the exit (m) of the scenario space (elbows more).
        search_seed, verify_seed: the training design seeds (`TRAINING_DESIGN_SEEDS`).
        cem_seed: seed of the CEM draws.
        amplitude_rad, phase_lag_rad, frequency_hz, stiffness_nm_per_rad: the searched box
            (the stiffness is searched in log space, inside the spec's servo range).
    """

    n_search_scenes: int = 8
    n_verify_scenes: int = 8
    population: int = 20
    iterations: int = 6
    elite_frac: float = 0.25
    horizon_s: float = 12.0
    skip_s: float = 3.0
    n_verify: int = 4
    time_limit_s: float = 60.0
    length_m: float = 1.0
    search_seed: int = TRAINING_DESIGN_SEEDS["search"]
    verify_seed: int = TRAINING_DESIGN_SEEDS["verify"]
    cem_seed: int = 0
    amplitude_rad: tuple[float, float] = (0.05, 0.9)
    phase_lag_rad: tuple[float, float] = (-2.6, -0.2)
    frequency_hz: tuple[float, float] = (0.2, 1.2)
    stiffness_nm_per_rad: tuple[float, float] = (2.0, 25.0)

    def __post_init__(self) -> None:
        for nm in ("n_search_scenes", "n_verify_scenes", "population", "iterations", "n_verify"):
            v = getattr(self, nm)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise SpecError(f"{nm}={v!r} must be an integer >= 1")
        if self.population < 4:
            raise SpecError(f"population={self.population} must be >= 4 (CEM needs an elite of 2)")
        for nm in ("horizon_s", "time_limit_s", "length_m"):
            check_positive(nm, getattr(self, nm))
        if not 0.0 < self.elite_frac <= 0.5:
            raise SpecError(f"elite_frac={self.elite_frac!r} must be in (0, 0.5]")
        if not 0.0 <= self.skip_s < self.horizon_s - 1.0:
            raise SpecError(f"skip_s={self.skip_s!r} must be in [0, horizon_s - 1)")
        for nm in ("search_seed", "verify_seed"):
            if getattr(self, nm) < 7_000_000:
                raise SpecError(f"{nm}={getattr(self, nm)} must be a training design seed (>= 7_000_000): "
                                "campaign designs use the seeds below")
        if self.search_seed == self.verify_seed:
            raise SpecError("search_seed and verify_seed must differ (the verification scenes are held back)")
        for nm in ("amplitude_rad", "phase_lag_rad", "frequency_hz", "stiffness_nm_per_rad"):
            lo, hi = (float(x) for x in getattr(self, nm))
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise SpecError(f"{nm}={getattr(self, nm)!r} must be a (low, high) box with low < high")
            object.__setattr__(self, nm, (lo, hi))
        if self.stiffness_nm_per_rad[0] <= 0.0 or self.frequency_hz[0] <= 0.0 or self.amplitude_rad[0] < 0.0:
            raise SpecError("stiffness and frequency boxes must be positive, the amplitude box non-negative")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "NominalTuningConfig":
        d = known_kwargs(cls, data)
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})

    def to_dict(self) -> dict[str, Any]:
        return {f.name: list(v) if isinstance(v := getattr(self, f.name), tuple) else v for f in fields(self)}

    def box(self) -> np.ndarray:
        """(4, 2) bounds of the search vector (A, φ, f, log k)."""
        k = self.stiffness_nm_per_rad
        return np.array([self.amplitude_rad, self.phase_lag_rad, self.frequency_hz, (math.log(k[0]), math.log(k[1]))])

    def space(self) -> ScenarioSpace:
        return ScenarioSpace(length_m=self.length_m)

    def budget(self) -> dict[str, float]:
        """The stated budget: rollouts and traversals, in count and simulated seconds (upper bound)."""
        n_roll = self.population * self.iterations * self.n_search_scenes
        n_trav = (self.n_verify + 1) * self.n_verify_scenes
        return {"rollouts": n_roll, "rollout_sim_s": n_roll * self.horizon_s, "traversals": n_trav,
                "traversal_sim_s_max": n_trav * self.time_limit_s}


def _gait_of(x: np.ndarray) -> NominalGait:
    """The `NominalGait` of a search vector (A, φ, f, log k), rounded to the shipped precision."""
    r = _ROUND
    q = lambda v, step: round(round(float(v) / step) * step, 6)  # noqa: E731 - grid rounding
    return NominalGait(amplitude_rad=q(x[0], r["amplitude_rad"]),
                       omega_rad_s=2.0 * math.pi * q(x[2], r["frequency_hz"]),
                       phase_lag_rad=q(x[1], r["phase_lag_rad"]),
                       stiffness_nm_per_rad=q(math.exp(x[3]), r["stiffness_nm_per_rad"]))


def _gait_row(g: NominalGait) -> dict[str, float]:
    return {"amplitude_rad": g.amplitude_rad, "phase_lag_rad": g.phase_lag_rad,
            "frequency_hz": round(g.frequency_hz, 6), "stiffness_nm_per_rad": g.stiffness_nm_per_rad}


def _search_scores(scenes, exits_m, xs: np.ndarray, cfg: NominalTuningConfig) -> np.ndarray:
    """(B, n_scenes) mean head speeds (m/s) of the candidates xs (B, 4), open loop."""
    x5 = np.column_stack([xs[:, :3], np.zeros(len(xs)), xs[:, 3]])  # no amplitude modulation
    return np.stack([rollout_progress(sc, x5, horizon_s=cfg.horizon_s, skip_s=cfg.skip_s) for sc in scenes], axis=1)


def _rank_key(success: float, progress: float) -> tuple[float, float]:
    return (round(float(success), 9), float(progress))


def _verify_trial(gait: NominalGait, scenario: dict, cfg: NominalTuningConfig, reference: bool) -> dict:
    scene = build_scene(scene_params(scenario))
    seed = int(scenario["seed"])
    rig = Rig(scene, seed=seed, disturbances=[disturbance_from_dict(d) for d in scenario["disturbances"]])
    ctrl = fixed_open_space(scene.snake) if reference else fixed_serpenoid(scene.snake, nominal=gait)
    tr = run_traversal(rig, ctrl, config=LoopConfig(time_limit_s=cfg.time_limit_s), seed=seed)
    return {"scenario_id": scenario["scenario_id"], "success": bool(tr.meta["success"]),
            "outcome": tr.meta["outcome"], "progress_m": float(tr.log["head_s"][-1]),
            "sim_s": float(tr.log["t"][-1])}


def _save_checkpoint(path: Path | None, state: dict) -> None:
    if path is None:
        return
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(state))
    os.replace(tmp, path)


def tune_nominal(config: NominalTuningConfig = NominalTuningConfig(), *, checkpoint: str | Path | None = None,
                 progress=None) -> dict[str, Any]:
    """Tune the nominal gait by the procedure of the module docstring.

    Args:
        config: the procedure's settings and budget.
        checkpoint: JSON file the CEM iterations and verification traversals are saved to
            after each step (keep it outside the repository); an existing one of the same
            config is resumed, one of another config is an error.
        progress: optional ``f(message: str)`` called after each step.

    Returns:
        Plain data: ``procedure``, ``config``, ``budget`` (stated and spent), the scenes
        (``search_scenes``, ``verify_scenes``), ``cem`` (per iteration), ``search_top``,
        ``verification`` (every verified candidate, ranked), ``best`` (its gait row and
        ``gait``, `NominalGait.to_dict` data), ``code_version`` and ``package_versions``.
    """
    if not isinstance(config, NominalTuningConfig):
        raise SpecError(f"config must be a NominalTuningConfig, got {type(config).__name__}")
    cfg = config
    say = progress or (lambda msg: None)
    t_wall = time.perf_counter()
    space = cfg.space()
    search_sc = list(sample_design(space, cfg.n_search_scenes, cfg.search_seed).scenarios)
    verify_sc = list(sample_design(space, cfg.n_verify_scenes, cfg.verify_seed).scenarios)
    scenes = [build_scene(scene_params(s)) for s in search_sc]
    exits = np.array([float(s["length_m"]) for s in search_sc])
    need_speed = exits / cfg.time_limit_s  # predicted success: the exit within the time limit

    ck = Path(checkpoint) if checkpoint is not None else None
    state: dict[str, Any] = {"config": cfg.to_dict(), "cem": [], "evaluated": [], "verify": {}, "wall_s": 0.0}
    if ck is not None and ck.exists():
        old = json.loads(ck.read_text())
        if old.get("config") != state["config"]:
            raise SpecError(f"checkpoint {ck} belongs to another tuning config: remove it or pass another path")
        state = old
        say(f"resuming from {ck}: {len(state['cem'])} CEM iteration(s), {len(state['verify'])} traversal(s) done")
    wall0 = float(state.get("wall_s", 0.0))

    box = cfg.box()
    lo, hi = box[:, 0], box[:, 1]
    rng = np.random.default_rng(cfg.cem_seed)
    mu, sigma = 0.5 * (lo + hi), 0.35 * (hi - lo)
    if state["cem"]:
        last = state["cem"][-1]
        mu, sigma = np.array(last["mu"]), np.array(last["sigma"])
        rng.bit_generator.state = last["rng_state"]
    n_elite = max(2, int(round(cfg.elite_frac * cfg.population)))
    for it in range(len(state["cem"]), cfg.iterations):
        xs = np.clip(mu + sigma * rng.standard_normal((cfg.population, 4)), lo, hi)
        v = _search_scores(scenes, exits, xs, cfg)
        succ = (v >= need_speed[None, :]).mean(axis=1)
        mean_v = v.mean(axis=1)
        order = sorted(range(len(xs)), key=lambda j: _rank_key(succ[j], mean_v[j]), reverse=True)
        elite = xs[order[:n_elite]]
        mu = 0.3 * mu + 0.7 * elite.mean(axis=0)
        sigma = np.maximum(0.3 * sigma + 0.7 * elite.std(axis=0), 0.03 * (hi - lo))
        state["evaluated"] += [{"x": xs[j].tolist(), "predicted_success": float(succ[j]),
                                "mean_speed_m_s": float(mean_v[j]), "speeds_m_s": v[j].tolist()}
                               for j in range(len(xs))]
        state["cem"].append({"iteration": it, "mu": mu.tolist(), "sigma": sigma.tolist(),
                             "rng_state": rng.bit_generator.state,
                             "best_predicted_success": float(succ[order[0]]),
                             "best_mean_speed_m_s": float(mean_v[order[0]]),
                             "population_mean_speed_m_s": float(mean_v.mean())})
        state["wall_s"] = wall0 + time.perf_counter() - t_wall
        _save_checkpoint(ck, state)
        say(f"CEM {it + 1}/{cfg.iterations}: best predicted success {succ[order[0]]:.2f}, "
            f"mean speed {100 * mean_v[order[0]]:+.2f} cm/s")

    # the n_verify best distinct (after rounding) candidates of the whole search
    ranked = sorted(state["evaluated"], key=lambda r: _rank_key(r["predicted_success"], r["mean_speed_m_s"]),
                    reverse=True)
    cands: list[tuple[str, NominalGait, dict]] = []
    seen = set()
    for r in ranked:
        g = _gait_of(np.array(r["x"]))
        key = json.dumps(_gait_row(g), sort_keys=True)
        if key in seen:
            continue
        seen.add(key)
        cands.append((f"search_{len(cands)}", g, r))
        if len(cands) == cfg.n_verify:
            break
    ref = NominalGait.from_spec(scenes[0].snake)
    cands.append(("open_space_default", ref, {}))
    rows = []
    for name, g, r in cands:
        per = []
        for s in verify_sc:
            k = f"{name}|{s['scenario_id']}"
            if k not in state["verify"]:
                state["verify"][k] = _verify_trial(g, s, cfg, reference=name == "open_space_default")
                state["wall_s"] = wall0 + time.perf_counter() - t_wall
                _save_checkpoint(ck, state)
                say(f"verify {name} on {s['fixture']} κ={s['clearance']}: "
                    f"{'pass' if state['verify'][k]['success'] else 'fail'} {state['verify'][k]['progress_m']:+.3f} m")
            per.append(state["verify"][k])
        rows.append({"candidate": name, "gait": _gait_row(g),
                     "search": {k: r[k] for k in ("predicted_success", "mean_speed_m_s", "speeds_m_s")} if r else None,
                     "success_rate": float(np.mean([p["success"] for p in per])),
                     "mean_progress_m": float(np.mean([p["progress_m"] for p in per])), "per_scene": per})
    rows.sort(key=lambda d: _rank_key(d["success_rate"], d["mean_progress_m"]), reverse=True)
    best_name = rows[0]["candidate"]
    best_gait = next(g for n, g, _ in cands if n == best_name)
    spent_roll = len(state["evaluated"]) * len(scenes)
    wall = wall0 + time.perf_counter() - t_wall
    return {
        "procedure": "CEM over (A, phi, f, log k) scored by open-loop mujoco.rollout speed on training search "
                     "scenes (rank: predicted success, then mean speed); the best distinct candidates and the "
                     "open-space default verified closed-loop through the fixed baseline's pipeline (supervisor "
                     "and projection on) on held-back training scenes (rank: success rate, then mean progress). "
                     "See snakeop.experiments.tuning.",
        "config": cfg.to_dict(),
        "budget": {"stated": cfg.budget(), "spent": {
            "rollouts": spent_roll, "rollout_sim_s": spent_roll * cfg.horizon_s, "traversals": len(state["verify"]),
            "traversal_sim_s": float(sum(v["sim_s"] for v in state["verify"].values())), "wall_s": wall,
            "processes": 1}},
        "training_design_seeds": {"search": cfg.search_seed, "verify": cfg.verify_seed},
        "search_scenes": search_sc, "verify_scenes": verify_sc,
        "cem": [{k: v for k, v in c.items() if k != "rng_state"} for c in state["cem"]],
        "search_top": [{"gait": _gait_row(g), **{k: r[k] for k in ("predicted_success", "mean_speed_m_s")}}
                       for _, g, r in cands if r],
        "verification": rows,
        "best": {"candidate": best_name, "success_rate": rows[0]["success_rate"],
                 "mean_progress_m": rows[0]["mean_progress_m"], "gait": best_gait.to_dict()},
        "code_version": code_version(), "package_versions": package_versions(),
    }


def write_nominal(result: dict[str, Any], out_dir: str | Path, *, stem: str = "nominal_gait") -> tuple[Path, Path]:
    """Write `tune_nominal`'s best gait as ``<stem>.toml`` and the whole result as ``<stem>.json``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    gait = NominalGait.from_dict(dict(result["best"]["gait"]))
    toml = save_gait(gait, out / f"{stem}.toml")
    side = out / f"{stem}.json"
    tmp = side.with_name(f".{side.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(result, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, side)
    return toml, side


if __name__ == "__main__":  # python -m snakeop.experiments.tuning
    print(json.dumps(tune_impedance_baseline()))
