"""Scenario designs: the factors a campaign samples and the seeded, stratified draw.

A `ScenarioSpace` (fixture × clearance × friction × payload × sensor condition × disturbance,
elbow bend radius) is turned by `sample_design` into a `Design`, a stratified
(Latin-hypercube-like) draw: each factor's levels are allotted in proportion to their
weights and shuffled independently; the design is a pure function of (space, n, seed).
Elbow scenes get a centreline length of ``max(length_m, π R / 2 + elbow_exit_margin_m)``;
bend radii too tight for a clearance are redrawn and counted in `Design.n_rejected`.

Besides the paper's fixtures (`snakeop.dynamics.scene.FIXTURES`), a fixture may be a
shipped passage, ``passage:<name>``, read from ``snakeop/assets/passages/<name>.toml``
(`PASSAGE_DIR`, `passage_fixtures`). Its scene is the file's passage with the scenario's
clearance, friction, scene seed and payload in place of the file's: a constant κ is
replaced by the scenario's κ; a κ profile is scaled (every breakpoint by the same factor)
so that its narrowest point is the scenario's κ. The scenario's ``length_m`` is the
passage's own exit distance (`ScenarioSpace.length_m` does not apply), its
``bend_radius_m`` is None, and ``passage_sha256`` pins the file's text (12 hex digits):
`scene_params` refuses a scenario whose file has since changed.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from snakeop.core.spec import SnakeSpec, SpecError
from snakeop.dynamics.disturbances import ChannelDropout, LoadPush, SensorNoise, YawImpulse
from snakeop.dynamics.passage import PassageParams, load_passage
from snakeop.dynamics.scene import CLEARANCE_LEVELS, FIXTURES, FRICTION_LEVELS, SceneParams, build_scene


__all__ = ["SENSOR_CONDITIONS", "DISTURBANCE_KINDS", "PRESETS", "Payload", "ScenarioSpace", "Design", "sample_design", "scenario_id", "scene_params", "elbow_length_m", "exit_distance_m", "stratified_subset",
           "PASSAGE_DIR", "PASSAGE_PREFIX", "passage_fixtures", "fixture_passage"]


SENSOR_CONDITIONS = ("nominal", "noisy")
DISTURBANCE_KINDS = ("none", "yaw_impulse", "load_push")
PRESETS = ("quick", "paper", "heldout")
PASSAGE_DIR = Path(__file__).resolve().parents[1] / "assets" / "passages"
PASSAGE_PREFIX = "passage:"
_SEED_MAX = 2**31 - 1
_MAX_SCENARIOS = 100_000
_MAX_RESAMPLE = 64  # scene-seed redraws for a scenario-id collision before giving up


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
# shipped passages as fixtures


def passage_fixtures() -> tuple[str, ...]:
    """The fixture names of the shipped passages, ``passage:<name>``, sorted."""
    return tuple(PASSAGE_PREFIX + f.stem for f in sorted(PASSAGE_DIR.glob("*.toml")))


def _passage_file(fixture: str) -> Path:
    name = fixture[len(PASSAGE_PREFIX):]
    path = PASSAGE_DIR / f"{name}.toml"
    if not name or "/" in name or "\\" in name or not path.is_file():
        raise SpecError(f"fixture {fixture!r}: no shipped passage {name!r} "
                        f"(valid: {', '.join(passage_fixtures())})")
    return path


def _passage_sha(fixture: str) -> str:
    return hashlib.sha256(_passage_file(fixture).read_bytes()).hexdigest()[:12]


def fixture_passage(fixture: str, clearance: float | None = None) -> PassageParams:
    """The shipped passage of fixture ``passage:<name>``; with ``clearance``, its κ set to it.

    A constant κ becomes ``clearance``; a profile is scaled so that its minimum is ``clearance``.

    Raises:
        SpecError: not a shipped passage, or an invalid file.
    """
    pp = load_passage(_passage_file(fixture))
    if clearance is None:
        return pp
    if isinstance(pp.clearance, tuple):
        k = float(clearance) / pp.clearance_min
        return pp.with_(clearance=tuple((s, round(c * k, 9)) for s, c in pp.clearance))
    return pp.with_(clearance=float(clearance))


def _is_fixture(f: Any) -> bool:
    return f in FIXTURES or (isinstance(f, str) and f in passage_fixtures())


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
        fixtures: fixture names: `snakeop.dynamics.scene.FIXTURES` or shipped passages
            (`passage_fixtures`, ``passage:<name>``).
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
            if not _is_fixture(f):
                raise ValueError(f"fixtures: unknown fixture {f!r} "
                                 f"(valid: {', '.join(FIXTURES + passage_fixtures())})")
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


def exit_distance_m(scenario: Mapping[str, Any]) -> float:
    """The head's centreline progress from its start to the scenario's exit (m): a paper
    fixture's ``length_m`` (an elbow's `elbow_length_m`), a shipped passage's own exit."""
    sp = scene_params(scenario)
    return float(sp.exit_distance_m if isinstance(sp, PassageParams) else sp.length_m)


_ID_EXCLUDE = ("scenario_id", "seed", "index")


def scenario_id(scenario: Mapping[str, Any]) -> str:
    """Stable id of a scenario: SHA-256 (first 12 hex digits) of its parameters.

    Every key except ``scenario_id``, ``seed`` (the trial seed) and ``index`` counts,
    serialised as sorted JSON, so equal parameters give equal ids on any machine.
    """
    payload = {k: v for k, v in scenario.items() if k not in _ID_EXCLUDE}
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def scene_params(scenario: Mapping[str, Any]) -> SceneParams | PassageParams:
    """The scene parameters of a scenario dict (from `sample_design`).

    A paper fixture gives its `SceneParams`; a ``passage:<name>`` fixture the shipped
    passage's `PassageParams` with the scenario's κ, friction, scene seed and payload
    (module docstring).

    Raises:
        SpecError: a passage fixture whose file is missing or no longer the one the
            scenario was drawn from (``passage_sha256``).
    """
    fixture = scenario["fixture"]
    if isinstance(fixture, str) and fixture.startswith(PASSAGE_PREFIX):
        want = scenario.get("passage_sha256")
        if want is not None and _passage_sha(fixture) != want:
            raise SpecError(f"fixture {fixture!r}: the shipped passage file has changed since this scenario "
                            f"was drawn (sha256 {want}…, now {_passage_sha(fixture)}…): draw the design again")
        return fixture_passage(fixture, float(scenario["clearance"])).with_(
            friction=float(scenario["friction"]), seed=int(scenario["scene_seed"]),
            payload_kg=float(scenario["payload_kg"]), payload_link=int(scenario["payload_link"]),
            payload_offset_m=float(scenario["payload_offset_m"]))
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
        if fixture.startswith(PASSAGE_PREFIX):
            sc["length_m"] = round(fixture_passage(fixture).exit_distance_m, 9)  # the passage's exit
            sc["passage_sha256"] = _passage_sha(fixture)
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


