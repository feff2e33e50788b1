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

Three named presets: `preset("quick")` (minutes on a laptop), `preset("paper")`
(280 traversals per controller, 60 s time limit, the paper's protocol) and
`preset("heldout")` (generalisation: shipped passages and off-grid κ and friction that
no controller was tuned or trained on).

Modules: `snakeop.experiments.scenarios` (the design), `snakeop.experiments.trial` (the
worker), `snakeop.experiments.limit_search` (the physical-limit reference); this module
holds the configuration and the runner and re-exports the others' public names.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from snakeop.analysis.store import ResultsStore, TrialRecord, claim_owner, code_version, make_trial_key
from snakeop.control.loop import LoopConfig
from snakeop.control.nominal import shipped_nominal
from snakeop.control.registry import CONTROLLERS, make_controller
from snakeop.core.spec import SnakeSpec
from snakeop.dynamics.scene import mjcf_hash
from snakeop.experiments.limit_search import LimitConfig, run_physical_limit
from snakeop.experiments.parallel import BACKENDS, ProgressArg, make_backend
from snakeop.experiments.scenarios import (  # the design's public names are re-exported here
    _MAX_SCENARIOS, _SEED_MAX, DISTURBANCE_KINDS, PRESETS, SENSOR_CONDITIONS, Design, Payload, ScenarioSpace,
    _chk_int, _chk_num, _from_dict, _replace, _tuple, elbow_length_m, exit_distance_m, passage_fixtures, sample_design,
    scenario_id, scene_params, stratified_subset,
)
from snakeop.core.provenance import write_json_atomic
from snakeop.experiments.trial import _controller_kw, run_trial, trace_filename, trial_task
from snakeop.serpenoid.gait import SerpenoidParams
from snakeop.serpenoid.gait_file import gait_from_dict

__all__ = ["CampaignConfig", "CampaignResult", "preset", "HELDOUT_FIXTURES", "HELDOUT_SEED", "HELDOUT_SPACE", "check_controllers", "build_trials", "run_campaign", "SENSOR_CONDITIONS", "DISTURBANCE_KINDS", "PRESETS", "Payload", "ScenarioSpace", "Design", "sample_design", "scenario_id", "scene_params", "elbow_length_m", "exit_distance_m", "stratified_subset", "passage_fixtures", "run_trial", "trace_filename", "LimitConfig", "run_physical_limit"]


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
        time_per_m_s: None, or seconds per metre of the scenario's exit distance
            (`exit_distance_m`): each trial's time limit is then this × its exit distance
            instead of ``time_limit_s``, so a long passage asks the same mean speed as a
            short one (the paper preset's 60 s for its 1 m exits is 60 s per metre).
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
    time_per_m_s: float | None = None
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
        if self.time_per_m_s is not None:
            _chk_num("time_per_m_s", self.time_per_m_s, 0.0, 600.0, lo_open=True)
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
        """The `LoopConfig` fields this campaign sets (with ``time_per_m_s``, the time limit is
        per scenario: `loop_for`)."""
        return {"time_limit_s": float(self.time_limit_s), "jam_window_s": float(self.jam_window_s),
                "jam_eps_m": float(self.jam_eps_m)}

    def loop_for(self, scenario: Mapping[str, Any]) -> dict[str, float]:
        """The `LoopConfig` fields of one scenario's trials: `loop_dict`, with the time limit
        ``time_per_m_s`` × the scenario's exit distance when ``time_per_m_s`` is set."""
        loop = self.loop_dict()
        if self.time_per_m_s is not None:
            loop["time_limit_s"] = round(float(self.time_per_m_s) * exit_distance_m(scenario), 3)
        return loop

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["controllers"] = list(self.controllers)
        d["space"] = self.space.to_dict()
        d["controller_kwargs"] = {k: dict(v) for k, v in self.controller_kwargs.items()}
        d["nominal"] = None if self.nominal is None else dict(self.nominal)
        return d

    def identity(self) -> dict[str, Any]:
        """What a campaign name stands for in a store: the design, the loop settings and the gait."""
        loop = self.loop_dict()
        if self.time_per_m_s is not None:  # absent when unset, so earlier stores keep their identity
            loop["time_per_m_s"] = float(self.time_per_m_s)
        return {"n_scenarios": self.n_scenarios, "seed": self.seed, "space": self.space.to_dict(),
                "loop": loop, "nominal": None if self.nominal is None else dict(self.nominal)}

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


#: The held-out campaign's passages (``snakeop/assets/passages/``).
HELDOUT_FIXTURES = ("passage:s_bend", "passage:bend_60", "passage:bend_135", "passage:narrowing",
                    "passage:straight_085")
#: Its design seed: quick and paper draw with seed 0, training scenes with seeds >= 7 000 000.
HELDOUT_SEED = 4_100_001
HELDOUT_SPACE = ScenarioSpace(fixtures=HELDOUT_FIXTURES, clearances=(1.5, 1.7), frictions=(0.38, 0.5),
                              payloads=(Payload(0.0, 8, 0.0),), sensor_conditions=("nominal",),
                              disturbances=("none",), disturbance_weights=None)


def preset(name: str, /, **overrides: Any) -> CampaignConfig:
    """A named campaign configuration, with optional field overrides.

    * ``quick``: 8 scenarios × every registered controller, time limit 25 s, exit at
      0.6 m (elbows longer, see the module docstring), all CPUs: a few minutes on 2 cores.
    * ``paper``: 280 scenarios (280 traversals per controller), time limit 60 s, exit at 1 m.
    * ``heldout``: 20 scenarios drawn (`sample_design`, stratified, design seed
      `HELDOUT_SEED`) from the shipped passages (`HELDOUT_FIXTURES`: s_bend, bend_60,
      bend_135, narrowing, straight_085), κ (1.5, 1.7) and friction (0.38, 0.5), all
      off the paper's grids: 4 per passage and 10 per κ, but not one per passage × κ ×
      friction cell (the 135° bend has three κ 1.7 scenarios and one κ 1.5); no payload,
      nominal sensors, no disturbances, time limit 60 s, each passage's own exit.

    Args:
        name: one of `PRESETS`.
        **overrides: `CampaignConfig` fields (``name`` included; ``controllers`` as a
            sequence or a comma-separated string); ``length_m`` sets ``space.length_m``
            (refused for ``heldout``: a passage's exit is its own).

    Raises:
        ValueError: unknown preset or field, or an invalid value.
    """
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}: valid presets are {', '.join(PRESETS)}")
    overrides = dict(overrides)
    out_name = overrides.get("name", name)
    length = overrides.pop("length_m", None)
    if name == "heldout" and length is not None:
        raise ValueError("length_m does not apply to the heldout preset: each passage has its own exit")
    if name == "heldout":
        base: dict[str, Any] = dict(name="heldout", n_scenarios=20, seed=HELDOUT_SEED, time_limit_s=60.0,
                                    space=HELDOUT_SPACE, workers=None)
    elif name == "quick":
        base = dict(name="quick", n_scenarios=8, time_limit_s=25.0,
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


def build_trials(config: CampaignConfig, design: Design, *, code_version: str = "") -> list[dict[str, Any]]:
    """The campaign's trial tasks (plain data), controller order shuffled per scenario.

    Every controller gets every scenario of the design with the scenario's trial seed.
    The first elbow scenario's trials carry a ``trace_path`` when ``config.traces``.
    """

    rng = np.random.default_rng([config.seed, 0x5EED])
    trace_idx = next((s["index"] for s in design if s["fixture"] == "elbow"), None) if config.traces else None
    tdir = Path(config.out_dir) / "traces"
    tasks = []
    scenarios = list(design) if config.subset is None else stratified_subset(design, config.subset)
    for sc in scenarios:
        order = [config.controllers[j] for j in rng.permutation(len(config.controllers))]
        for pos, ctrl in enumerate(order):
            key = make_trial_key(config.name, ctrl, sc["scenario_id"], sc["seed"])
            tasks.append(trial_task(
                key, config.name, ctrl, sc, loop=config.loop_for(sc), controller_kwargs=config.controller_kwargs.get(ctrl, {}),
                nominal=config.nominal, order=pos, code_version=code_version,
                trace_path=str(tdir / trace_filename(key)) if sc["index"] == trace_idx else None,
                trace_hz=config.trace_hz, design_seed=config.seed))
    return tasks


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


def _check_compatible(store, config: CampaignConfig, loops: Mapping[str, Mapping[str, float]]) -> None:
    """Refuse to resume into rows of the same trial keys made with other loop or controller settings.

    ``loops``: each trial key's loop settings (`CampaignConfig.loop_for` its scenario).
    """
    done = set(loops) & store.done_keys(config.name)
    if not done:
        return
    for row in store.rows(campaign=config.name):
        if row["trial_key"] not in done:
            continue
        loop = dict(loops[row["trial_key"]])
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
        _check_compatible(store, config, {t["task_id"]: t["loop"] for t in tasks})
        write_json_atomic(Path(config.out_dir) / f"{config.name}.campaign.json", {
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


