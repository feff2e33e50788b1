"""Evaluation campaigns: a seeded, paired scenario design run for every controller.

A campaign is (controllers) × (scenarios). The scenarios come from a `ScenarioSpace`
(fixture × clearance × friction × payload × sensor condition × disturbance, elbow bend
radius) through `sample_design`, a stratified (Latin-hypercube-like) draw: each factor's
levels are allotted in proportion to their weights (equal unless told) and shuffled
independently, so with ``n_scenarios`` ≥ the number of levels every level of every
factor appears, and counts of a factor's levels differ by at most one (before
weighting). The design is a pure function of (space, n, seed).

The comparison is **paired**: every controller runs exactly the same scenario list,
with the same trial seeds (sensor noise, rubble layout) and the same disturbances; the
order of the controllers is shuffled per scenario (seeded), as in the paper's protocol.

`run_campaign` lists the trials, asks the `ResultsStore` which are still pending, runs
those through a `snakeop.experiments.parallel` backend with the module-level worker `run_trial`
(plain data in, plain data out: workers rebuild the scene from its parameters) and
inserts each row as it arrives. Killing the parent at any instant (``kill -9``
included) loses at most the trials in flight and, on rerun, duplicates none.

Two named presets: `preset("quick")` (minutes on a laptop) and `preset("paper")`
(280 traversals per controller, 60 s time limit, the paper's protocol).

Elbow scenes: `build_scene` requires the exit to lie past the bend, so an elbow's
centreline length is ``max(length_m, π R / 2 + elbow_exit_margin_m)`` (stored in the
scenario as ``length_m``); bend radii too tight for a clearance (`SpecError`) are
redrawn from the other radii and counted in `Design.n_rejected`.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
import traceback
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from snakeop.analysis.metrics import summarise
from snakeop.core.provenance import package_versions
from snakeop.analysis.store import SCENARIO_KEYS, ResultsStore, TrialRecord, claim_owner, code_version, make_trial_key
from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.control.nominal import shipped_nominal
from snakeop.control.registry import CONTROLLERS, controller_entry, make_controller
from snakeop.core.spec import SnakeSpec, SpecError
from snakeop.dynamics.disturbances import ChannelDropout, LoadPush, SensorNoise, YawImpulse, disturbance_from_dict
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import CLEARANCE_LEVELS, FIXTURES, FRICTION_LEVELS, SceneParams, build_scene, mjcf_hash
from snakeop.experiments.parallel import BACKENDS, ProgressArg, make_backend
from snakeop.experiments.physical_limit import search_physical_limit
from snakeop.serpenoid.gait import SerpenoidParams
from snakeop.serpenoid.gait_file import gait_from_dict

__all__ = [
    "SENSOR_CONDITIONS",
    "DISTURBANCE_KINDS",
    "PRESETS",
    "Payload",
    "ScenarioSpace",
    "Design",
    "CampaignConfig",
    "CampaignResult",
    "LimitConfig",
    "sample_design",
    "scenario_id",
    "scene_params",
    "elbow_length_m",
    "build_trials",
    "stratified_subset",
    "preset",
    "run_trial",
    "run_campaign",
    "run_physical_limit",
    "trace_filename",
]

SENSOR_CONDITIONS = ("nominal", "noisy")
DISTURBANCE_KINDS = ("none", "yaw_impulse", "load_push")
PRESETS = ("quick", "paper")
_SEED_MAX = 2**31 - 1
_MAX_SCENARIOS = 100_000
_MAX_RESAMPLE = 64  # scene-seed redraws for a scenario-id collision before giving up
_TRACE_KEYS = ("amp_corr", "phase_corr", "stiff_corr")


def _err(name: str, v: Any, valid: str) -> ValueError:
    return ValueError(f"{name}={v!r} is outside its valid range: {valid}")


def _chk_num(name: str, v: Any, lo: float, hi: float, *, lo_open: bool = False) -> float:
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number, got {v!r}")
    if (v <= lo if lo_open else v < lo) or v > hi:
        raise _err(name, v, f"{'(' if lo_open else '['}{lo}, {hi}]")
    return float(v)


def _chk_int(name: str, v: Any, lo: int, hi: int) -> int:
    if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or not lo <= v <= hi:
        raise ValueError(f"{name} must be an integer in [{lo}, {hi}], got {v!r}")
    return int(v)


def _tuple(name: str, v: Any) -> tuple:
    if isinstance(v, (str, bytes)) or not isinstance(v, Sequence) or len(v) == 0:
        raise ValueError(f"{name} must be a non-empty sequence, got {v!r}")
    t = tuple(v)
    if len(set(map(repr, t))) != len(t):
        raise ValueError(f"{name} must not repeat a level, got {v!r}")
    return t


def _from_dict(cls, d: Mapping[str, Any]):
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} key(s): {', '.join(unknown)} (valid: {', '.join(sorted(names))})")
    return cls(**d)


# --------------------------------------------------------------------------------------
# the scenario space and its design


@dataclass(frozen=True)
class Payload:
    """A payload setting: ``kg`` on link ``link`` at lateral ``offset_m`` (m) off its axis."""
    kg: float = 0.0
    link: int = 8
    offset_m: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "kg", _chk_num("Payload.kg", self.kg, 0.0, 5.0))
        object.__setattr__(self, "link", _chk_int("Payload.link", self.link, 0, 1000))
        object.__setattr__(self, "offset_m", _chk_num("Payload.offset_m", self.offset_m, -0.1, 0.1))


DEFAULT_PAYLOADS = (Payload(0.0, 8, 0.0), Payload(0.3, 8, 0.02))


@dataclass(frozen=True)
class ScenarioSpace:
    """The factors a campaign samples, with the disturbance settings.

    Attributes:
        fixtures: fixture names (subset of `snakeop.dynamics.scene.FIXTURES`).
        clearances: clearance ratios κ (> 1).
        frictions: liner friction coefficients (0, 2].
        payloads: `Payload` settings (or dicts of its fields).
        sensor_conditions: subset of ``("nominal", "noisy")``; noisy adds
            ``SensorNoise(scale=noise_scale)`` and a pressure ``ChannelDropout(prob=dropout_prob)``.
        disturbances: subset of ``("none", "yaw_impulse", "load_push")``.
        disturbance_weights: relative share of each disturbance level (None: equal).
        bend_radii_m: elbow centreline radii the design draws from (m).
        length_m: centreline distance to the exit (m); elbows may get more (module docstring).
        elbow_exit_margin_m: exit distance past the end of an elbow's bend (m).
        disturbance_start_s: when a physical disturbance starts (s from the trial's start).
        disturbance_duration_s: how long a load push lasts / the yaw impulse's window (s).
        yaw_angle_deg: yaw impulse size (deg, sign = direction).
        push_force_n: lateral load-push force (N).
        push_link: link the load push acts on.
        noise_scale: sensor noise multiple of the noisy condition.
        dropout_prob: per-sample pressure dropout probability of the noisy condition.
    """

    fixtures: tuple[str, ...] = FIXTURES
    clearances: tuple[float, ...] = CLEARANCE_LEVELS
    frictions: tuple[float, ...] = FRICTION_LEVELS
    payloads: tuple[Payload, ...] = DEFAULT_PAYLOADS
    sensor_conditions: tuple[str, ...] = SENSOR_CONDITIONS
    disturbances: tuple[str, ...] = DISTURBANCE_KINDS
    disturbance_weights: tuple[float, ...] | None = (2.0, 1.0, 1.0)
    bend_radii_m: tuple[float, ...] = (0.4, 0.5, 0.7)
    length_m: float = 1.0
    elbow_exit_margin_m: float = 0.15
    disturbance_start_s: float = 8.0
    disturbance_duration_s: float = 0.5
    yaw_angle_deg: float = 12.0
    push_force_n: float = 6.0
    push_link: int = 8
    noise_scale: float = 3.0
    dropout_prob: float = 0.1

    def __post_init__(self) -> None:
        put = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 - frozen dataclass normalisation
        fx = _tuple("fixtures", self.fixtures)
        for f in fx:
            if f not in FIXTURES:
                raise ValueError(f"fixtures: unknown fixture {f!r} (valid: {', '.join(FIXTURES)})")
        put("fixtures", fx)
        put("clearances", tuple(_chk_num("clearances", c, 1.0, 20.0, lo_open=True)
                                for c in _tuple("clearances", self.clearances)))
        put("frictions", tuple(_chk_num("frictions", m, 0.0, 2.0, lo_open=True)
                               for m in _tuple("frictions", self.frictions)))
        pl = tuple(p if isinstance(p, Payload) else _from_dict(Payload, p) for p in _tuple("payloads", self.payloads))
        put("payloads", pl)
        for name, valid in (("sensor_conditions", SENSOR_CONDITIONS), ("disturbances", DISTURBANCE_KINDS)):
            t = _tuple(name, getattr(self, name))
            for x in t:
                if x not in valid:
                    raise ValueError(f"{name}: unknown level {x!r} (valid: {', '.join(valid)})")
            put(name, t)
        w = self.disturbance_weights
        if w is not None:
            w = tuple(_chk_num("disturbance_weights", x, 0.0, 1e6, lo_open=True) for x in w)
            if len(w) != len(self.disturbances):
                # the default weights follow the default levels; a custom level list gets equal weights
                if self.disturbance_weights == (2.0, 1.0, 1.0):
                    w = None
                else:
                    raise ValueError(f"disturbance_weights has {len(w)} entries but disturbances has "
                                     f"{len(self.disturbances)} ({self.disturbances})")
        put("disturbance_weights", w)
        put("bend_radii_m", tuple(_chk_num("bend_radii_m", r, 0.15, 5.0)
                                  for r in _tuple("bend_radii_m", self.bend_radii_m)))
        _chk_num("length_m", self.length_m, 0.1, 20.0)
        _chk_num("elbow_exit_margin_m", self.elbow_exit_margin_m, 0.05, 5.0)
        _chk_num("disturbance_start_s", self.disturbance_start_s, 0.0, 3600.0)
        _chk_num("disturbance_duration_s", self.disturbance_duration_s, 0.0, 60.0, lo_open=True)
        _chk_num("yaw_angle_deg", abs(self.yaw_angle_deg), 0.0, 90.0)
        _chk_num("push_force_n", abs(self.push_force_n), 0.0, 1000.0)
        _chk_int("push_link", self.push_link, 0, 1000)
        _chk_num("noise_scale", self.noise_scale, 0.0, 100.0)
        _chk_num("dropout_prob", self.dropout_prob, 0.0, 1.0)

    def with_(self, **kw: Any) -> "ScenarioSpace":
        """A copy with some fields changed (validated)."""
        return _replace(self, kw)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["payloads"] = [asdict(p) for p in self.payloads]
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ScenarioSpace":
        """Inverse of `to_dict`; unknown keys are errors."""
        return _from_dict(cls, d)

    def disturbance_dicts(self, sensor_condition: str, disturbance: str) -> list[dict[str, Any]]:
        """The `snakeop.dynamics.disturbances` objects (as ``to_dict`` data) of a scenario."""
        out = []
        if sensor_condition == "noisy":
            out += [SensorNoise(scale=self.noise_scale), ChannelDropout(channel="pressure", prob=self.dropout_prob)]
        t0, t1 = self.disturbance_start_s, self.disturbance_start_s + self.disturbance_duration_s
        if disturbance == "yaw_impulse":
            out.append(YawImpulse(start_s=t0, end_s=t1, angle_deg=self.yaw_angle_deg))
        elif disturbance == "load_push":
            out.append(LoadPush(start_s=t0, end_s=t1, link=self.push_link, force_n=self.push_force_n))
        return [d.to_dict() for d in out]


def _replace(obj, kw: Mapping[str, Any]):
    names = {f.name for f in fields(obj)}
    unknown = sorted(set(kw) - names)
    if unknown:
        raise ValueError(f"unknown {type(obj).__name__} key(s): {', '.join(unknown)} "
                         f"(valid: {', '.join(sorted(names))})")
    return replace(obj, **kw)


def elbow_length_m(length_m: float, bend_radius_m: float, margin_m: float) -> float:
    """Centreline length of an elbow scene: at least the bend plus ``margin_m`` (m), rounded to mm."""
    return round(max(float(length_m), 0.5 * math.pi * float(bend_radius_m) + float(margin_m)), 3)


_ID_EXCLUDE = ("scenario_id", "seed", "index")


def scenario_id(scenario: Mapping[str, Any]) -> str:
    """Stable id of a scenario: SHA-256 (first 12 hex digits) of its parameters.

    Every key except ``scenario_id``, ``seed`` (the trial seed) and ``index`` counts,
    serialised as sorted JSON, so equal parameters give equal ids on any machine.
    """
    payload = {k: v for k, v in scenario.items() if k not in _ID_EXCLUDE}
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def scene_params(scenario: Mapping[str, Any]):
    """The `SceneParams` of a scenario dict (from `sample_design`)."""
    kw = dict(fixture=scenario["fixture"], clearance=float(scenario["clearance"]),
              friction=float(scenario["friction"]), length_m=float(scenario["length_m"]),
              payload_kg=float(scenario["payload_kg"]), payload_link=int(scenario["payload_link"]),
              payload_offset_m=float(scenario["payload_offset_m"]), seed=int(scenario["scene_seed"]))
    if scenario.get("bend_radius_m") is not None:
        kw["bend_radius_m"] = float(scenario["bend_radius_m"])
    return SceneParams(**kw)


def _allot(rng: np.random.Generator, n: int, k: int, weights: Sequence[float] | None = None) -> np.ndarray:
    """n level indices in [0, k): each level ⌊n wᵢ⌋ times plus a seeded share of the rest, shuffled."""
    w = np.ones(k) if weights is None else np.asarray(weights, dtype=float)
    quota = n * w / w.sum()
    counts = np.floor(quota).astype(int)
    rest = n - int(counts.sum())
    if rest:
        frac = quota - counts
        p = frac / frac.sum() if frac.sum() > 0 else np.full(k, 1.0 / k)
        counts[rng.choice(k, size=rest, replace=False, p=p)] += 1
    idx = np.repeat(np.arange(k), counts)
    rng.shuffle(idx)
    return idx


@dataclass(frozen=True)
class Design(Sequence):
    """A sampled scenario list (a read-only sequence of scenario dicts).

    Attributes:
        scenarios: the scenario dicts, in design order (``index`` 0..n-1).
        seed: the design seed.
        n_rejected: bend-radius draws rejected by `build_scene` (too tight) and redrawn.
        rejected: one dict (fixture, clearance, bend_radius_m, reason) per rejection.
    """

    scenarios: tuple[dict[str, Any], ...]
    seed: int
    n_rejected: int = 0
    rejected: tuple[dict[str, Any], ...] = ()

    def __len__(self) -> int:
        return len(self.scenarios)

    def __getitem__(self, i):  # type: ignore[override]
        return self.scenarios[i]

    def ids(self) -> list[str]:
        return [s["scenario_id"] for s in self.scenarios]


def sample_design(space: ScenarioSpace, n_scenarios: int, seed: int) -> Design:
    """Draw a stratified, seeded scenario design.

    Args:
        space: the factors.
        n_scenarios: number of scenarios (1 ..100000).
        seed: design seed (≥ 0); the same (space, n, seed) gives the same design.

    Returns:
        A `Design`. Each scenario dict holds ``index``, ``scenario_id``, ``seed`` (trial
        seed: sensor noise, disturbances' randomness), ``scene_seed`` (rubble layout),
        ``fixture``, ``clearance``, ``width_m``, ``friction``, ``bend_radius_m`` (None
        unless elbow), ``length_m``, ``payload_kg``, ``payload_link``,
        ``payload_offset_m``, ``sensor_condition``, ``disturbance`` and ``disturbances``
        (the disturbance objects as dicts).

    Each distinct scene geometry is built once here (a few ms each) so that an
    unbuildable scenario fails at once rather than in a worker.

    Raises:
        ValueError: bad arguments, an elbow clearance that no bend radius fits, or a
            scenario `build_scene` rejects (e.g. a payload link beyond the body).
    """

    if not isinstance(space, ScenarioSpace):
        raise ValueError(f"space must be a ScenarioSpace, got {type(space).__name__}")
    n = _chk_int("n_scenarios", n_scenarios, 1, _MAX_SCENARIOS)
    seed = _chk_int("seed", seed, 0, _SEED_MAX)
    rng = np.random.default_rng(seed)
    snake = SnakeSpec()
    fx = _allot(rng, n, len(space.fixtures))
    kap = _allot(rng, n, len(space.clearances))
    mu = _allot(rng, n, len(space.frictions))
    pay = _allot(rng, n, len(space.payloads))
    sens = _allot(rng, n, len(space.sensor_conditions))
    dist = _allot(rng, n, len(space.disturbances), space.disturbance_weights)
    elbows = [i for i in range(n) if space.fixtures[fx[i]] == "elbow"]
    bend = dict(zip(elbows, _allot(rng, len(elbows), len(space.bend_radii_m)))) if elbows else {}
    seeds = rng.integers(0, _SEED_MAX, size=(n, 2))
    rejected: list[dict[str, Any]] = []
    scenarios: list[dict[str, Any]] = []
    seen: set[str] = set()
    checked: dict[tuple, str | None] = {}

    def build_error(sc: dict[str, Any]) -> str | None:
        # geometry decides whether a scene builds; check each geometry once
        key = tuple(sc[k] for k in ("fixture", "clearance", "bend_radius_m", "length_m", "payload_kg",
                                    "payload_link", "payload_offset_m"))
        if key not in checked:
            try:
                build_scene(scene_params(sc), snake)
                checked[key] = None
            except SpecError as exc:
                checked[key] = str(exc)
        return checked[key]
    for i in range(n):
        p = space.payloads[pay[i]]
        fixture, clearance = space.fixtures[fx[i]], space.clearances[kap[i]]
        sc: dict[str, Any] = {
            "fixture": fixture,
            "clearance": clearance,
            "width_m": round(clearance * snake.diameter_m, 9),
            "friction": space.frictions[mu[i]],
            "bend_radius_m": None,
            "length_m": float(space.length_m),
            "payload_kg": p.kg,
            "payload_link": p.link,
            "payload_offset_m": p.offset_m,
            "sensor_condition": space.sensor_conditions[sens[i]],
            "disturbance": space.disturbances[dist[i]],
            "scene_seed": int(seeds[i, 1]),
        }
        sc["disturbances"] = space.disturbance_dicts(sc["sensor_condition"], sc["disturbance"])
        if fixture == "elbow":
            # preferred radius first, then the others in a seeded order
            first = int(bend[i])
            others = [j for j in rng.permutation(len(space.bend_radii_m)) if j != first]
            for j in [first, *others]:
                r = space.bend_radii_m[j]
                sc["bend_radius_m"] = r
                sc["length_m"] = elbow_length_m(space.length_m, r, space.elbow_exit_margin_m)
                why = build_error(sc)
                if why is None:
                    break
                rejected.append({"fixture": fixture, "clearance": clearance, "bend_radius_m": r, "reason": why})
            else:
                raise ValueError(f"no bend radius in bend_radii_m={space.bend_radii_m} fits an elbow at "
                                 f"clearance {clearance}: add a larger radius or drop that clearance")
        elif (why := build_error(sc)) is not None:  # fail here, not in a worker hours into the campaign
            raise ValueError(f"scenario {i} ({fixture}, clearance {clearance}) cannot be built: {why}")
        sid = scenario_id(sc)
        for _ in range(_MAX_RESAMPLE):  # same parameters and scene seed twice: redraw the scene seed
            if sid not in seen:
                break
            sc["scene_seed"] = int(rng.integers(0, _SEED_MAX))
            sid = scenario_id(sc)
        seen.add(sid)
        scenarios.append({"index": i, "scenario_id": sid, "seed": int(seeds[i, 0]), **sc})
    return Design(tuple(scenarios), seed, len(rejected), tuple(rejected))


# --------------------------------------------------------------------------------------
# campaign configuration


def _valid_controllers() -> list[str]:

    return CONTROLLERS()


@dataclass(frozen=True)
class CampaignConfig:
    """Everything that defines a campaign (frozen, validated; unknown keys are errors).

    Attributes:
        name: campaign name, part of every trial key (no ``|``).
        controllers: controller names from `snakeop.control.registry.CONTROLLERS()`.
        n_scenarios: scenarios in the design (each runs once per controller).
        seed: design seed (also seeds the per-scenario controller order).
        time_limit_s: trial time limit (s).
        jam_window_s: jam window (s).
        jam_eps_m: jam progress threshold (m).
        backend: ``"local"`` or ``"ray"``.
        workers: processes (local; 1 runs inline) or tasks in flight (ray); None: all CPUs.
        address: Ray cluster address (ray only; None starts or joins a local instance).
        store_path: the SQLite results store.
        out_dir: where the design file and traces go.
        controller_kwargs: per-controller keyword arguments for `make_controller`
            (e.g. ``{"gano": {"checkpoint": "runs/train/operator"}}``); JSON data only.
        nominal: the nominal gait every controller corrects (`NominalGait.to_dict` or
            `SerpenoidParams.to_dict` data; default: the shipped tuned gait,
            `snakeop.control.nominal.shipped_nominal`; None: each controller's default).
            Reference rows with a fixed gait of their own (``fixed_open_space``) are not
            handed it.
        space: the `ScenarioSpace`.
        traces: save the correction fields of one elbow scenario per controller.
        trace_hz: sample rate of the saved traces (Hz, ≤ the 80 Hz control rate).
        subset: run only a stratified subset of this many scenarios of the design (every
            fixture × κ stratum before any stratum twice; `stratified_subset`), e.g. the
            expensive MPC references; the design is unchanged, so the trials pair with a
            full campaign of the same name. None: every scenario.
    """

    name: str = "campaign"
    controllers: tuple[str, ...] = ("fixed", "impedance")
    n_scenarios: int = 8
    seed: int = 0
    time_limit_s: float = 60.0
    jam_window_s: float = 10.0
    jam_eps_m: float = 0.02
    backend: str = "local"
    workers: int | None = 1
    address: str | None = None
    store_path: str = "runs/campaign/results.sqlite"
    out_dir: str = "runs/campaign"
    controller_kwargs: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    nominal: Mapping[str, Any] | None = field(default_factory=lambda: shipped_nominal().to_dict())
    space: ScenarioSpace = field(default_factory=ScenarioSpace)
    traces: bool = True
    trace_hz: float = 10.0
    subset: int | None = None

    def __post_init__(self) -> None:
        put = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 - frozen dataclass normalisation
        if self.subset is not None:
            _chk_int("subset", self.subset, 1, _MAX_SCENARIOS)
        if not isinstance(self.name, str) or not self.name or "|" in self.name or "/" in self.name:
            raise ValueError(f"name must be a non-empty string without '|' or '/', got {self.name!r}")
        if isinstance(self.controllers, str):
            put("controllers", tuple(c.strip() for c in self.controllers.split(",") if c.strip()))
        ctrls = _tuple("controllers", self.controllers)
        valid = _valid_controllers()
        unknown = [c for c in ctrls if c not in valid]
        if unknown:
            raise ValueError(f"unknown controller(s) {', '.join(map(repr, unknown))}: valid controllers are "
                             f"{', '.join(valid)}")
        put("controllers", ctrls)
        _chk_int("n_scenarios", self.n_scenarios, 1, _MAX_SCENARIOS)
        _chk_int("seed", self.seed, 0, _SEED_MAX)
        _chk_num("time_limit_s", self.time_limit_s, 0.0, 3600.0, lo_open=True)
        _chk_num("jam_window_s", self.jam_window_s, 0.0, 3600.0, lo_open=True)
        _chk_num("jam_eps_m", self.jam_eps_m, 0.0, 10.0, lo_open=True)
        if self.backend not in BACKENDS:
            raise ValueError(f"backend={self.backend!r} must be one of {', '.join(BACKENDS)}")
        if self.workers is not None:
            _chk_int("workers", self.workers, 1, 4096)
        if self.address is not None and self.backend != "ray":
            raise ValueError(f"address is only valid with backend='ray', got address={self.address!r}")
        put("store_path", str(self.store_path))
        put("out_dir", str(self.out_dir))
        kw = self.controller_kwargs or {}
        if not isinstance(kw, Mapping):
            raise ValueError(f"controller_kwargs must map controller names to dicts, got {type(kw).__name__}")
        extra = sorted(set(kw) - set(ctrls))
        if extra:
            raise ValueError(f"controller_kwargs names controller(s) not in the campaign: {', '.join(extra)}")
        clean = {}
        for c, d in kw.items():
            if not isinstance(d, Mapping):
                raise ValueError(f"controller_kwargs[{c!r}] must be a dict, got {type(d).__name__}")
            try:
                clean[c] = json.loads(json.dumps(dict(d)))
            except (TypeError, ValueError) as exc:
                raise ValueError(f"controller_kwargs[{c!r}] must be JSON data (paths as strings): {exc}") from None
        put("controller_kwargs", clean)
        for c, d in clean.items():
            if "nominal" in d:
                raise ValueError(f"controller_kwargs[{c!r}] sets 'nominal': give the gait as nominal= (--gait) instead")
        if self.nominal is not None:
            g = self.nominal if isinstance(self.nominal, SerpenoidParams) else gait_from_dict(dict(self.nominal))
            put("nominal", g.to_dict())
        if isinstance(self.space, Mapping):
            put("space", ScenarioSpace.from_dict(self.space))
        elif not isinstance(self.space, ScenarioSpace):
            raise ValueError(f"space must be a ScenarioSpace, got {type(self.space).__name__}")
        if not isinstance(self.traces, bool):
            raise ValueError(f"traces must be a bool, got {self.traces!r}")
        _chk_num("trace_hz", self.trace_hz, 0.0, 80.0, lo_open=True)

    def with_(self, **kw: Any) -> "CampaignConfig":
        """A copy with some fields changed (validated; unknown keys are errors)."""
        return _replace(self, kw)

    def loop_dict(self) -> dict[str, float]:
        """The `LoopConfig` fields this campaign sets."""
        return {"time_limit_s": float(self.time_limit_s), "jam_window_s": float(self.jam_window_s),
                "jam_eps_m": float(self.jam_eps_m)}

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["controllers"] = list(self.controllers)
        d["space"] = self.space.to_dict()
        d["controller_kwargs"] = {k: dict(v) for k, v in self.controller_kwargs.items()}
        d["nominal"] = None if self.nominal is None else dict(self.nominal)
        return d

    def identity(self) -> dict[str, Any]:
        """What a campaign name stands for in a store: the design, the loop settings and the gait."""
        return {"n_scenarios": self.n_scenarios, "seed": self.seed, "space": self.space.to_dict(),
                "loop": self.loop_dict(), "nominal": None if self.nominal is None else dict(self.nominal)}

    def controller_kw(self, controller: str) -> dict[str, Any]:
        """`make_controller` keyword arguments of one controller (its JSON kwargs plus the nominal gait)."""
        return _controller_kw(dict(self.controller_kwargs.get(controller, {})), self.nominal, controller)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "CampaignConfig":
        """Inverse of `to_dict`; unknown keys are errors."""
        d = dict(d)
        if "controllers" in d:
            d["controllers"] = tuple(d["controllers"])
        return _from_dict(cls, d)


def preset(name: str, /, **overrides: Any) -> CampaignConfig:
    """A named campaign configuration, with optional field overrides.

    * ``quick``: 8 scenarios × every registered controller, time limit 25 s, exit at
      0.6 m (elbows longer, see the module docstring), all CPUs: a few minutes on 2 cores.
    * ``paper``: 280 scenarios (280 traversals per controller), time limit 60 s, exit at 1 m.

    Args:
        name: one of `PRESETS`.
        **overrides: `CampaignConfig` fields (``name`` included; ``controllers`` as a
            sequence or a comma-separated string); ``length_m`` sets ``space.length_m``.

    Raises:
        ValueError: unknown preset or field, or an invalid value.
    """
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}: valid presets are {', '.join(PRESETS)}")
    overrides = dict(overrides)
    out_name = overrides.get("name", name)
    length = overrides.pop("length_m", None)
    if name == "quick":
        base: dict[str, Any] = dict(name="quick", n_scenarios=8, time_limit_s=25.0,
                                    space=ScenarioSpace(length_m=0.6), workers=None)
    else:
        base = dict(name="paper", n_scenarios=280, time_limit_s=60.0, space=ScenarioSpace(length_m=1.0),
                    workers=None)
    base.update(store_path=f"runs/{out_name}/results.sqlite", out_dir=f"runs/{out_name}")
    if "controllers" not in overrides:
        base["controllers"] = tuple(_valid_controllers())
    base.update(overrides)
    if length is not None:
        sp = base["space"] if isinstance(base["space"], ScenarioSpace) else ScenarioSpace.from_dict(base["space"])
        base["space"] = sp.with_(length_m=length)
    return _from_dict(CampaignConfig, base)


# --------------------------------------------------------------------------------------
# trials and the worker


def _controller_kw(kw: dict[str, Any], nominal: Mapping[str, Any] | None, controller: str) -> dict[str, Any]:
    if nominal is not None and not controller_entry(controller).own_gait:
        kw["nominal"] = gait_from_dict(dict(nominal))
    return kw


def check_controllers(config: CampaignConfig) -> None:
    """Build every controller of the campaign once, so a bad argument or checkpoint fails now.

    Registry factories load and check their checkpoints at construction.

    Raises:
        ValueError: naming the controller and its arguments.
    """
    spec = SnakeSpec()
    for c in config.controllers:
        kw = config.controller_kwargs.get(c, {})
        try:
            make_controller(c, spec, **config.controller_kw(c))
        except (TypeError, ValueError, OSError, RuntimeError) as exc:
            raise ValueError(f"controller {c!r} with arguments {json.dumps(kw)}: {exc}") from None


def trace_filename(trial_key: str) -> str:
    """File name of a trial's trace: the trial key with ``|`` as ``__`` plus ``.npz``."""
    return trial_key.replace("|", "__").replace("/", "_") + ".npz"


def stratified_subset(design: Design, n: int) -> list[dict[str, Any]]:
    """``n`` scenarios of a design covering every fixture × κ stratum before any twice.

    Strata are visited in (fixture, κ) order, each giving its scenarios in design order;
    deterministic for a given design.
    """
    strata: dict[tuple, list[dict[str, Any]]] = {}
    for sc in design:
        strata.setdefault((sc["fixture"], float(sc["clearance"])), []).append(sc)
    keys = sorted(strata)
    out: list[dict[str, Any]] = []
    depth = 0
    while len(out) < n and any(len(strata[k]) > depth for k in keys):
        for k in keys:
            if len(strata[k]) > depth and len(out) < n:
                out.append(strata[k][depth])
        depth += 1
    return sorted(out, key=lambda sc: sc["index"])


def build_trials(config: CampaignConfig, design: Design, *, code_version: str = "") -> list[dict[str, Any]]:
    """The campaign's trial tasks (plain data), controller order shuffled per scenario.

    Every controller gets every scenario of the design with the scenario's trial seed.
    The first elbow scenario's trials carry a ``trace_path`` when ``config.traces``.
    """

    rng = np.random.default_rng([config.seed, 0x5EED])
    trace_idx = next((s["index"] for s in design if s["fixture"] == "elbow"), None) if config.traces else None
    tdir = Path(config.out_dir) / "traces"
    loop = config.loop_dict()
    tasks = []
    scenarios = list(design) if config.subset is None else stratified_subset(design, config.subset)
    for sc in scenarios:
        order = [config.controllers[j] for j in rng.permutation(len(config.controllers))]
        for pos, ctrl in enumerate(order):
            key = make_trial_key(config.name, ctrl, sc["scenario_id"], sc["seed"])
            tasks.append({
                "task_id": key,
                "campaign": config.name,
                "controller": ctrl,
                "controller_kwargs": dict(config.controller_kwargs.get(ctrl, {})),
                "nominal": None if config.nominal is None else dict(config.nominal),
                "scenario": sc,
                "seed": sc["seed"],
                "order": pos,
                "loop": loop,
                "code_version": code_version,
                "trace_path": str(tdir / trace_filename(key)) if sc["index"] == trace_idx else None,
                "trace_hz": config.trace_hz,
                "design_seed": config.seed,
            })
    return tasks


def _save_trace(path: str, log: Mapping[str, np.ndarray], hz: float, joint_s: Sequence[float], meta: dict) -> None:
    step = max(1, int(round(float(meta.get("control_hz", 80.0)) / hz)))
    arrays = {k: np.asarray(log[k][::step], dtype=np.float32) for k in _TRACE_KEYS if k in log}
    arrays["t"] = np.asarray(log["t"][::step], dtype=np.float64)
    arrays["head_s"] = np.asarray(log["head_s"][::step], dtype=np.float32)
    arrays["joint_s"] = np.asarray(joint_s, dtype=np.float64)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.stem}.{os.getpid()}.tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, p)  # atomic: a killed worker never leaves a half-written trace


_WATCHDOG_PERIOD_S = 1.0
_watchdog_started = False


def _watch_parent() -> None:
    """In a multiprocessing worker, exit when the parent dies (e.g. ``kill -9`` of the campaign).

    Spawned pool workers otherwise block on their task queue forever once their parent
    is gone. Inline (workers=1) and Ray workers are not multiprocessing children and
    start no watchdog.
    """
    global _watchdog_started
    import multiprocessing
    import threading

    if _watchdog_started or multiprocessing.parent_process() is None:
        return
    _watchdog_started = True
    parent = os.getppid()

    def watch() -> None:
        while True:
            time.sleep(_WATCHDOG_PERIOD_S)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="snakeop-parent-watchdog", daemon=True).start()


def run_trial(task: Mapping[str, Any]) -> dict[str, Any]:
    """Worker: run one traversal from plain data and return its store row (plain data).

    Rebuilds the scene from the scenario's parameters, the disturbances from their
    dicts, the controller by name; runs `run_traversal` and `summarise`.

    Returns:
        ``{"ok": True, "trial_key", "campaign", "controller", "scenario_id", "seed",
        "scenario", "metrics", "code_version", "mjcf_hash", "config", "trace_path"}``,
        or ``{"ok": False, "trial_key", "error"}`` (with the traceback) if it raised.
        ``metrics`` adds ``sim_duration_s`` (simulated s) and ``trial_wall_s`` (wall s).
    """

    _watch_parent()
    t_start = time.perf_counter()
    key = task["task_id"]
    try:
        sc = task["scenario"]
        scene = build_scene(scene_params(sc))
        dists = [disturbance_from_dict(d) for d in sc["disturbances"]]
        seed = int(task["seed"])
        rig = Rig(scene, seed=seed, disturbances=dists)
        ctrl = make_controller(task["controller"], scene.snake,
                               **_controller_kw(dict(task["controller_kwargs"]), task.get("nominal"),
                                                task["controller"]))
        tr = run_traversal(rig, ctrl, config=LoopConfig(**task["loop"]), seed=seed)
        metrics = dict(summarise(tr.log, tr.meta, spec=scene.snake))
        t = tr.log["t"]
        metrics["sim_duration_s"] = float(t[-1] - t[0] + scene.snake.control_period_s) if len(t) else 0.0
        trace = task.get("trace_path")
        if trace:
            _save_trace(trace, tr.log, float(task.get("trace_hz", 10.0)), scene.snake.joint_s, tr.meta)
        metrics["trial_wall_s"] = time.perf_counter() - t_start
        config = {
            "package_versions": package_versions(),
            "scenario": dict(sc),
            "loop": dict(task["loop"]),
            "controller_kwargs": dict(task["controller_kwargs"]),
            "nominal": task.get("nominal"),
            "order": task["order"],
            "design_seed": task["design_seed"],
            "outcome": tr.meta["outcome"],
            "events": [{k: (v if isinstance(v, (int, float, str, type(None))) else str(v)) for k, v in e.items()}
                       for e in tr.events][:50],
        }
        return {
            "ok": True, "trial_key": key, "campaign": task["campaign"], "controller": task["controller"],
            "scenario_id": sc["scenario_id"], "seed": seed,
            "scenario": {k: sc[k] for k in SCENARIO_KEYS if k in sc},
            "metrics": metrics, "code_version": task["code_version"], "mjcf_hash": mjcf_hash(scene.xml),
            "config": config, "trace_path": trace,
        }
    except Exception as exc:  # noqa: BLE001 - reported to the parent, which keeps the campaign going
        return {"ok": False, "trial_key": key, "error": f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"}


# --------------------------------------------------------------------------------------
# running


@dataclass(frozen=True)
class CampaignResult:
    """What `run_campaign` did.

    Attributes:
        name: campaign name.
        store_path, out_dir: where the rows and files went.
        n_scenarios: scenarios in the design; n_rejected: bend-radius redraws.
        n_trials: trials in the campaign (controllers × scenarios).
        n_skipped: trials already in the store before this run.
        n_new: rows this run inserted.
        errors: (trial key, error text) of trials that raised (not stored; rerun retries them).
        traces: trace files written by this run.
        wall_s: wall time of this run (s).
        n_claimed_elsewhere: pending trials left to another live process that claimed them.
        claim_owners: those processes (``host:pid``).
    """

    name: str
    store_path: str
    out_dir: str
    n_scenarios: int
    n_rejected: int
    n_trials: int
    n_skipped: int
    n_new: int
    errors: tuple[tuple[str, str], ...]
    traces: tuple[str, ...]
    wall_s: float
    n_claimed_elsewhere: int = 0
    claim_owners: tuple[str, ...] = ()

    @property
    def complete(self) -> bool:
        return not self.errors and self.n_skipped + self.n_new == self.n_trials

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["errors"] = [{"trial_key": k, "error": e.splitlines()[0] if e else ""} for k, e in self.errors]
        d["complete"] = self.complete
        return d


def _check_compatible(store, config: CampaignConfig, keys: set[str]) -> None:
    """Refuse to resume into rows of the same trial keys made with other loop or controller settings."""
    done = keys & store.done_keys(config.name)
    if not done:
        return
    loop = config.loop_dict()
    for row in store.rows(campaign=config.name):
        if row["trial_key"] not in done:
            continue
        cfg = row.get("config") or {}
        old_loop = cfg.get("loop")
        old_kw = cfg.get("controller_kwargs", {})
        new_kw = config.controller_kwargs.get(row["controller"], {})
        if old_loop is not None and old_loop != loop:
            raise ValueError(f"campaign {config.name!r} in {config.store_path} already holds traversals run with "
                             f"{old_loop}, this configuration has {loop}: choose another campaign name or store")
        if old_kw != new_kw:
            raise ValueError(f"campaign {config.name!r} in {config.store_path} already ran controller "
                             f"{row['controller']!r} with {old_kw}, this configuration has {new_kw}: choose "
                             "another campaign name or store")


def _write_json_atomic(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=1, default=str))
    os.replace(tmp, path)


_HEARTBEAT_S = 15.0
_STALE_S = 120.0


class _Heartbeat:
    """Keeps this process's trial claims alive from a thread with its own store connection."""

    def __init__(self, path: str, owner: str, period_s: float = _HEARTBEAT_S) -> None:
        import threading

        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, args=(path, owner, period_s),
                                        name="snakeop-claims-heartbeat", daemon=True)
        self._thread.start()

    def _beat(self, path: str, owner: str, period_s: float) -> None:
        while not self._stop.wait(period_s):
            try:
                with ResultsStore(path) as st:
                    st.heartbeat(owner)
            except Exception:  # noqa: BLE001 - a missed beat only risks a takeover after _STALE_S
                pass

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)


def run_campaign(config: CampaignConfig, *, progress: ProgressArg = None, backend: Any = None) -> CampaignResult:
    """Run a campaign's pending trials and insert each row into the store as it arrives.

    Before anything runs, every controller is built once (`check_controllers`: bad
    arguments and checkpoints fail now) and the campaign name is pinned in the store
    to its design (`ResultsStore.pin_campaign`: reusing a name for another design is
    refused, naming the difference). The pending trials are then claimed in the store,
    so a second process running the same campaign works only on trials nobody holds;
    the result then is not ``complete`` and counts ``n_claimed_elsewhere``.

    Args:
        config: the campaign.
        progress: `snakeop.experiments.parallel` progress argument (None quiet, ``"tqdm"``, ``"text"``,
            or ``progress(done, total)``) over the pending trials.
        backend: an open `snakeop.experiments.parallel.Backend` to use (left open); default: one
            built from ``config.backend``/``workers``/``address`` and closed afterwards.

    Returns:
        A `CampaignResult`. A trial that raises is reported in ``errors`` (not stored,
        so a rerun retries it); the others go on.

    Raises:
        ValueError: a controller cannot be built with its arguments, the campaign name
            is pinned to another design, or the store already holds some of these trials
            made with other loop settings or controller arguments.
    """

    t0 = time.perf_counter()
    check_controllers(config)
    design = sample_design(config.space, config.n_scenarios, config.seed)
    tasks = build_trials(config, design, code_version=code_version())
    errors: list[tuple[str, str]] = []
    traces: list[str] = []
    n_new = 0
    owner = claim_owner()
    with ResultsStore(config.store_path) as store:
        store.pin_campaign(config.name, config.identity())
        keys = [t["task_id"] for t in tasks]
        _check_compatible(store, config, set(keys))
        _write_json_atomic(Path(config.out_dir) / f"{config.name}.campaign.json", {
            "config": config.to_dict(), "n_rejected": design.n_rejected, "rejected": list(design.rejected),
            "scenarios": list(design.scenarios),
        })
        pending = store.pending(keys)
        n_skipped = len(tasks) - len(pending)
        mine, others = store.claim(pending, owner=owner, stale_s=_STALE_S)
        mine_set = set(mine)
        todo = [t for t in tasks if t["task_id"] in mine_set]
        beat = _Heartbeat(config.store_path, owner) if todo else None
        try:
            if todo:
                own = backend is None
                if own:
                    workers = config.workers
                    if config.backend == "local":
                        workers = min(workers or os.cpu_count() or 1, len(todo))
                    backend = make_backend(config.backend, workers=workers, address=config.address)
                try:
                    for res in backend.map_unordered(run_trial, todo, progress=progress):
                        if not res["ok"]:
                            errors.append((res["trial_key"], res["error"]))
                            continue
                        rec = TrialRecord(campaign=res["campaign"], controller=res["controller"],
                                          scenario_id=res["scenario_id"], seed=res["seed"],
                                          scenario=res["scenario"], metrics=res["metrics"],
                                          code_version=res["code_version"], mjcf_hash=res["mjcf_hash"],
                                          config=res["config"])
                        n_new += int(store.insert(rec))
                        if res.get("trace_path"):
                            traces.append(res["trace_path"])
                finally:
                    if own:
                        backend.close()
        finally:
            if beat is not None:
                beat.stop()
            store.release(owner)
    return CampaignResult(name=config.name, store_path=config.store_path, out_dir=config.out_dir,
                          n_scenarios=len(design), n_rejected=design.n_rejected, n_trials=len(tasks),
                          n_skipped=n_skipped, n_new=n_new, errors=tuple(errors), traces=tuple(traces),
                          wall_s=time.perf_counter() - t0, n_claimed_elsewhere=sum(others.values()),
                          claim_owners=tuple(sorted(others)))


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
    _watch_parent()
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
        _write_json_atomic(Path(out_dir) / "physical_limit.json", {"config": asdict(config), "cells": out})
    return out

