"""Free supervision for the clearance estimator: driven rollouts with the true width under the body.

Each episode is one randomised scene (the labels-at-scale sampler,
`snakeop.experiments.targets.sample_episode_scene`: the four paper fixtures and centreline
passages, κ continuous, friction, payload, a quarter under the noisy sensor condition),
driven by one of the shipped controllers. Half of the episodes (``capped_prob``) run with
the wave's width bounded by the true width minus a drawn margin, so the estimator also
sees the states it will meet when its own estimate bounds the wave. Every
``stride_ticks`` after ``warmup_s`` the estimator's features (`ClearanceFeatures`) are
recorded with the clearance ratio under the body: the smallest κ over the body's span
behind the head (the passage's width profile at the head's progress).

No teacher is involved, so an episode costs one rollout. Episodes are written one file
each (``ep_00000.npz`` with a JSON ``meta``), atomically; a rerun skips the episodes
already written, so a killed run resumes.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.control.registry import make_controller
from snakeop.core.contract import Corrections, Observation, SceneInfo
from snakeop.core.errors import SpecError, check_int, check_range
from snakeop.core.provenance import code_version, package_versions
from snakeop.core.spec import SnakeSpec
from snakeop.dynamics import Rig, build_scene
from snakeop.dynamics.passage import PassageParams
from snakeop.experiments.parallel import make_backend
from snakeop.experiments.targets import scale_config, sample_episode_scene, sensor_condition, sensor_disturbances
from snakeop.operator.clearance import KAPPA_BANDS, ClearanceConfig, ClearanceFeatures, same_features
from snakeop.operator.fields import Calibration, FieldBuilder
from snakeop.operator.width import load_clearance_estimator

__all__ = ["ClearanceDataConfig", "body_clearance", "collect_episode", "collect_clearance_data", "episode_path",
           "load_clearance_data", "clearance_card"]

DRIVERS = ("gano_scale", "recurrent_scale", "fixed", "gano_steer_dart", "recurrent_steer_dart")


@dataclass(frozen=True)
class ClearanceDataConfig:
    """Settings of a clearance-data run (stored in every episode's meta).

    Attributes:
        n_episodes: episodes (one randomised scene each).
        seed: scene seed (episode k's scene is the labels-at-scale sampler's with this seed).
        drivers: registered controllers drawn per episode.
        capped_prob: share of episodes run with the true width (minus a margin) bounding the wave.
        margin_range_m: the margin's uniform range (m); negative overstates the width.
        clearance_range: κ range of the sampled scenes.
        episode_s: time limit of an episode (s).
        stride_ticks: ticks between recorded samples.
        features: the estimator's feature settings (``tau_s``, ``warmup_s``, ``n_s``).
        estimator: a clearance checkpoint (DAgger for the estimator): with it, a capped
            episode is bounded by that estimator's own width (minus the margin) with
            probability ``estimator_prob``, and by the true width otherwise, so the data
            holds the states the estimate itself leads to (a narrower wave reads as a
            narrower passage: trained only on the true width, the estimate feeds on itself).
        estimator_prob: see ``estimator``.
    """

    n_episodes: int = 600
    seed: int = 11
    drivers: tuple[str, ...] = DRIVERS
    capped_prob: float = 0.5
    margin_range_m: tuple[float, float] = (-0.002, 0.006)
    clearance_range: tuple[float, float] = (1.05, 2.0)
    episode_s: float = 20.0
    stride_ticks: int = 8
    features: ClearanceConfig = ClearanceConfig()
    estimator: str | None = None
    estimator_prob: float = 0.5

    def __post_init__(self) -> None:
        check_int("n_episodes", self.n_episodes, 0, 1_000_000)
        check_int("seed", self.seed, 0, 2**31 - 1)
        if not self.drivers:
            raise SpecError("drivers must name at least one controller")
        check_range("capped_prob", self.capped_prob, 0.0, 1.0)
        lo, hi = self.margin_range_m
        check_range("margin_range_m[0]", lo, -0.05, 0.05)
        check_range("margin_range_m[1]", hi, lo, 0.05)
        klo, khi = self.clearance_range
        check_range("clearance_range[0]", klo, 1.0, 4.0, lo_open=True)
        check_range("clearance_range[1]", khi, klo, 4.0)
        check_range("episode_s", self.episode_s, 1.0, 600.0)
        check_int("stride_ticks", self.stride_ticks, 1, 10_000)
        check_range("estimator_prob", self.estimator_prob, 0.0, 1.0)
        if self.estimator is not None and not (Path(self.estimator) / "config.json").is_file():
            raise SpecError(f"estimator {self.estimator}: no clearance checkpoint there")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["features"] = self.features.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ClearanceDataConfig":
        """The inverse of `to_dict` (tuples from lists, the feature config from its dict)."""
        return cls(**{**d, "features": ClearanceConfig.from_dict(d["features"]), "drivers": tuple(d["drivers"]),
                      "margin_range_m": tuple(d["margin_range_m"]), "clearance_range": tuple(d["clearance_range"])})


def episode_path(out: str | Path, episode: int) -> Path:
    return Path(out) / f"ep_{episode:05d}.npz"


def body_clearance(params, head_s: np.ndarray, body_length_m: float) -> np.ndarray:
    """κ under the body: the smallest κ over head progress [s − body length, s] (constant for
    the paper fixtures; a centreline passage's profile is piecewise linear, so its minimum
    over the span is at an end or a breakpoint inside it)."""
    s = np.asarray(head_s, dtype=float)
    if not isinstance(params, PassageParams):
        return np.full(s.shape, float(params.clearance))
    lo = s - body_length_m
    out = np.minimum(params.clearance_at(lo), params.clearance_at(s))
    for sb, kb in params.profile:
        inside = (lo < sb) & (sb < s)
        out = np.where(inside, np.minimum(out, kb), out)
    return out


class _Recorder:
    """Wraps the driver's policy: records the estimator's features, and sets the width bound.

    With an ``estimator`` bounding the wave, the recorded features are the estimator's own
    (one update a tick, not two); its feature settings must then be the data's.
    """

    privileged = False

    def __init__(self, inner, spec: SnakeSpec, features: ClearanceConfig, stride: int,
                 width_m: float | None, estimator=None, margin_m: float = 0.0) -> None:
        self.inner, self.name = inner, getattr(inner, "name", "driver")
        self.bounds = getattr(inner, "bounds", None)
        self.steers = bool(getattr(inner, "steers", False))
        self.fields = FieldBuilder(spec, Calibration.default(spec), n_s=features.n_s, window=1)
        if estimator is not None:
            differ = same_features(estimator.config.to_dict(), features.to_dict())
            if differ:
                raise SpecError(f"the estimator's features differ from the data's in {', '.join(differ)}")
        self.features = estimator.features if estimator is not None else ClearanceFeatures(features)
        self.stride, self.width_m, self.warmup_s = stride, width_m, features.warmup_s
        self.estimator, self.margin_m = estimator, margin_m
        self.rows: list[np.ndarray] = []
        self.times: list[float] = []

    def reset(self, info: SceneInfo, *, seed: int = 0) -> None:
        self.inner.reset(info, seed=seed)
        self.fields.reset()
        if self.estimator is not None:
            self.estimator.reset()  # its features too
        else:
            self.features.reset()
        self.rows, self.times = [], []

    def __call__(self, obs: Observation) -> Corrections:
        c = self.inner(obs)
        self.fields.update(obs)
        if self.estimator is not None:
            w = self.estimator.update(self.fields.latest)
            c.envelope_width_m = None if w is None else w - self.margin_m
            f = self.features.latest
        else:
            f = self.features.update(self.fields.latest)
            if self.width_m is not None:
                c.envelope_width_m = self.width_m
        if self.features.n % self.stride == 0 and self.features.elapsed_s >= self.warmup_s:
            self.rows.append(f.astype(np.float32))
            self.times.append(float(obs.t))
        return c


def collect_episode(task: dict) -> dict:
    """Worker: run one episode and write its file (plain data in, a summary out)."""
    cfg = ClearanceDataConfig.from_dict(task["config"])
    ep, out = int(task["episode"]), Path(task["out"])
    t0 = time.perf_counter()
    spec = SnakeSpec()
    tcfg = scale_config(seed=cfg.seed, clearance_range=cfg.clearance_range)
    params, _ = sample_episode_scene(tcfg, ep, spec)
    cond = sensor_condition(tcfg, ep)
    rng = np.random.default_rng([cfg.seed, ep, 7])
    driver = str(cfg.drivers[int(rng.integers(len(cfg.drivers)))])
    capped = bool(rng.random() < cfg.capped_prob)
    margin = float(rng.uniform(*cfg.margin_range_m)) if capped else None
    by_estimate = bool(capped and cfg.estimator is not None and rng.random() < cfg.estimator_prob)
    scene = build_scene(params, spec)
    ctrl = make_controller(driver, spec)
    width = float(scene.width_m) - margin if capped else None
    est = load_clearance_estimator(cfg.estimator, spec) if by_estimate else None
    rec = _Recorder(ctrl.policy, spec, cfg.features, cfg.stride_ticks, width, est, margin or 0.0)
    ctrl.policy = rec
    seed = int(np.random.default_rng([cfg.seed, ep, 8]).integers(2**31 - 1))
    tr = run_traversal(Rig(scene, seed=seed, disturbances=sensor_disturbances(cond)), ctrl,
                       config=LoopConfig(time_limit_s=cfg.episode_s), seed=seed)
    times = np.asarray(rec.times)
    head = np.interp(times, tr.log["t"], tr.log["head_s"]) if times.size else times
    kappa = body_clearance(params, head, spec.body_length_m)
    feats = np.stack(rec.rows) if rec.rows else np.zeros((0, cfg.features.n_features, cfg.features.n_s), np.float32)
    meta = {"episode": ep, "fixture": params.fixture, "scene": params.to_dict(), "sensor_condition": cond,
            "driver": driver, "capped": capped, "margin_m": margin,
            "bounded_by": "estimate" if by_estimate else ("true_width" if capped else None),
            "outcome": tr.meta["outcome"],
            "head_progress_m": float(tr.log["head_s"][-1]), "n_samples": int(len(times)), "config": cfg.to_dict(),
            "code_version": code_version(), "package_versions": package_versions(),
            "wall_s": time.perf_counter() - t0}
    path = episode_path(out, ep)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, features=feats, kappa=kappa.astype(np.float32), t=times, head_s=head,
                        meta=np.array(json.dumps(meta)))
    os.replace(tmp, path)
    return {"episode": ep, "n_samples": int(len(times)), "driver": driver, "fixture": meta["fixture"]}


def collect_clearance_data(out: str | Path, cfg: ClearanceDataConfig, *, workers: int = 1,
                           progress: Any = None) -> dict:
    """Collect (or resume) ``cfg.n_episodes`` episodes into ``out``; returns counts."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    todo = [k for k in range(cfg.n_episodes) if not episode_path(out, k).exists()]
    plain = cfg.to_dict()
    tasks = [{"config": plain, "episode": k, "out": str(out)} for k in todo]
    done = 0
    if tasks:
        backend = make_backend("local", workers=workers)
        try:
            for _ in backend.map_unordered(collect_episode, tasks, progress=progress):
                done += 1
        finally:
            backend.close()
    return {"n_episodes": cfg.n_episodes, "collected": done, "already_there": cfg.n_episodes - len(todo)}


def load_clearance_data(dirs: list[str | Path]) -> dict[str, np.ndarray]:
    """Every episode file under ``dirs``: features (N, F, S), kappa (N,), episode ids (N,) and metas.

    Raises:
        SpecError: no episode files, or a corrupt one (named).
    """
    feats, kap, ids, metas = [], [], [], []
    files = sorted(p for d in dirs for p in Path(d).glob("ep_*.npz") if not p.name.endswith(".tmp.npz"))
    if not files:
        raise SpecError(f"no clearance episodes (ep_*.npz) under {', '.join(map(str, dirs))}: run `snakeop clearance`")
    for i, p in enumerate(files):
        try:
            with np.load(p, allow_pickle=False) as z:
                f, k, meta = z["features"], z["kappa"], json.loads(str(z["meta"]))
        except (OSError, ValueError, KeyError, json.JSONDecodeError) as exc:
            raise SpecError(f"corrupt clearance episode {p}: {exc}") from None
        if f.ndim != 3 or len(f) != len(k) or not np.all(np.isfinite(k)):
            raise SpecError(f"corrupt clearance episode {p}: features {f.shape} and kappa {k.shape} disagree")
        feats.append(f)
        kap.append(k)
        ids.append(np.full(len(k), i))
        metas.append(meta)
    return {"features": np.concatenate(feats), "kappa": np.concatenate(kap), "episode": np.concatenate(ids),
            "metas": metas}


def clearance_card(data: dict[str, Any], *, command: str | None = None) -> str:
    """A Markdown card of loaded clearance data: samples per scene kind × κ band, drivers,
    capped share, sensor conditions and cost (what the estimator learned from)."""
    metas, kap, ep = data["metas"], data["kappa"], data["episode"]
    bands = KAPPA_BANDS + (np.inf,)
    kinds = sorted({m["fixture"] for m in metas})
    kind_of = np.array([m["fixture"] for m in metas])[ep]
    head = [f"{lo:g}–{hi:g}" for lo, hi in zip(bands[:-1], bands[1:])]
    lines = ["# Clearance-estimator data", "",
             f"{len(metas)} episodes (one randomised scene each), {len(kap)} samples (features with the true κ "
             f"under the body), no teacher.", ""]
    if command:
        lines += ["Regenerate: `" + command + "`", ""]
    lines += ["| scene kind | episodes | " + " | ".join(f"κ {h}" for h in head) + " |",
              "|---|---|" + "---|" * len(head)]
    for k in kinds:
        m = kind_of == k
        counts = [int(((kap >= lo) & (kap < hi) & m).sum()) for lo, hi in zip(bands[:-1], bands[1:])]
        lines.append(f"| {k} | {sum(mm['fixture'] == k for mm in metas)} | " + " | ".join(map(str, counts)) + " |")
    drivers: dict[str, int] = {}
    for m in metas:
        drivers[m["driver"]] = drivers.get(m["driver"], 0) + 1
    by = [m.get("bounded_by", "true_width" if m["capped"] else None) for m in metas]
    noisy = sum(m["sensor_condition"] == "noisy" for m in metas)
    wall = np.array([m["wall_s"] for m in metas])
    lines += ["", "Drivers (episodes): " + ", ".join(f"`{d}` {n}" for d, n in sorted(drivers.items())) + ".",
              f"Wave bounded by the true width minus a margin: {by.count('true_width')} episodes; by an "
              f"earlier estimator's own estimate minus a margin (DAgger): {by.count('estimate')}; unbounded: "
              f"{by.count(None)}. Noisy sensors: {noisy}.",
              f"Cost: {np.median(wall):.1f} s of wall time per episode at the median in a worker, "
              f"{wall.sum() / 3600:.2f} CPU-hours in all.", ""]
    return "\n".join(lines)
