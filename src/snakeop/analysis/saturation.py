"""Saturation statistics from traversal logs: where `sat` and the projection act, and the margins left.

Input: the logs of `snakeop.control.loop.run_traversal` (``Traversal.log`` and
``Traversal.meta``), grouped by controller. Per controller the report gives

* ``sat``: how often the gait's smooth saturation is past its knee
  (``log["sat_active"]``, (T, n_joints) bool): fraction of ticks with any joint active,
  per joint, and per body region (head, middle, tail thirds of the body by the
  joints' body coordinate s);
* ``projection``: fraction of ticks on which the OSQP projection changed the command
  (``log["proj_active"]``);
* ``torque``: margin to the torque limit, peak_torque - |tau| (N m), over all
  joint-ticks: min, p5, median, mean, per-joint min, the share of joint-ticks within
  1 % of the limit, and 101 quantiles (for plots). The limit is the spec's peak torque
  (the rig derates it with winding temperature; a hot motor has less than this margin);
* ``current``: |i| / peak current (max, p95);
* ``clearance``: margin to the passage walls, half_width - (|lateral offset| + radius)
  (m), of every link centre and tick; link centres come from ``log["link_pose"]``
  (front joint x, y, heading; the centre is half a link behind) and their lateral
  offsets from ``scene.centreline.project``. Only for walled scenes (None on open
  ground). Negative values are wall penetration of the soft contacts;
* ``wall``: share of ticks with any wall force, mean and max of the largest link force.

Logs of several trials of one controller are pooled (tick-weighted).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from snakeop.dynamics.scene import Scene, SceneParams, build_scene
from snakeop.core.spec import SnakeSpec

__all__ = ["REGIONS", "link_clearance_margins", "saturation_report", "plot_saturation"]

REGIONS = ("head", "middle", "tail")
_N_QUANTILES = 101
_NEAR_LIMIT_FRAC = 0.01
_REQUIRED = ("sat_active", "proj_active", "tau", "current", "wall_force", "link_pose")


def _region_of(s: np.ndarray) -> np.ndarray:
    """Region index (0 head, 1 middle, 2 tail) of body coordinates s in [0, 1]."""
    return np.clip((np.asarray(s) * 3).astype(int), 0, 2)


def link_clearance_margins(link_pose: np.ndarray, scene: Scene, *, at: str = "centre") -> np.ndarray:
    """Clearance margin of every link: half_width - (|lateral offset| + radius).

    Args:
        link_pose: (T, n_links, 3) front-joint x, y (m) and heading (rad) per link.
        scene: the scene (its centreline and width).
        at: "centre": the offset of the link centre (half a link behind the front
            joint); "ends": the larger offset of the capsule axis' two end points (a
            straight capsule's largest offset is at an end, so this is its true margin
            in a straight passage).

    Returns:
        (T, n_links) margins (m); negative = the capsule's side is past the wall line.
    """
    if at not in ("centre", "ends"):
        raise ValueError(f"at={at!r} must be 'centre' or 'ends'")
    lp = np.asarray(link_pose, dtype=float)
    sp = scene.snake
    if lp.ndim != 3 or lp.shape[1:] != (sp.n_links, 3):
        raise ValueError(f"link_pose must have shape (T, {sp.n_links}, 3), got {lp.shape}")
    back = (0.5 if at == "centre" else 1.0) * sp.link_length_m
    cx = lp[..., 0] - back * np.cos(lp[..., 2])
    cy = lp[..., 1] - back * np.sin(lp[..., 2])
    _, lat, _ = scene.centreline.project(np.stack([cx, cy], axis=-1))
    lat = np.abs(lat)
    if at == "ends":
        _, lat_f, _ = scene.centreline.project(lp[..., :2])
        lat = np.maximum(lat, np.abs(lat_f))
    return 0.5 * scene.width_m - (lat + sp.radius_m)


def _quantiles(x: np.ndarray) -> list[float]:
    return [float(v) for v in np.quantile(x, np.linspace(0.0, 1.0, _N_QUANTILES))] if x.size else []


def _as_trials(entry: Any) -> list[tuple[Mapping[str, np.ndarray], Mapping[str, Any]]]:
    """Normalise one controller's entry to a list of (log, meta)."""
    if hasattr(entry, "log") and hasattr(entry, "meta"):
        return [(entry.log, entry.meta)]
    if isinstance(entry, tuple) and len(entry) == 2 and isinstance(entry[0], Mapping):
        return [(entry[0], entry[1])]
    if isinstance(entry, Sequence) and not isinstance(entry, (str, bytes)):
        out = []
        for e in entry:
            out.extend(_as_trials(e))
        return out
    raise ValueError("each controller's entry must be a Traversal, a (log, meta) pair or a list of them, "
                     f"got {type(entry).__name__}")


def _scene_from_meta(meta: Mapping[str, Any], spec: SnakeSpec, cache: dict) -> Scene:
    names = set(SceneParams.__dataclass_fields__)
    kw = {k: meta[k] for k in names if k in meta}
    key = tuple(sorted(kw.items()))
    if key not in cache:
        cache[key] = build_scene(SceneParams(**kw), spec)
    return cache[key]


def saturation_report(logs_by_controller: Mapping[str, Any], *, spec: SnakeSpec | None = None,
                      scenes: Mapping[str, Scene] | None = None, clearance_at: str = "centre"
                      ) -> dict[str, dict[str, Any]]:
    """Saturation and margin statistics per controller (see the module docstring).

    Args:
        logs_by_controller: controller name -> a `Traversal`, a (log, meta) pair, or a
            list of them (pooled). Logs need the keys "sat_active" (T, nj) bool,
            "proj_active" (T,) bool, "tau", "current" (T, nj), "wall_force" (T, nl),
            "link_pose" (T, nl, 3); meta needs the scene parameters (as
            `run_traversal` writes them) unless ``scenes`` is given.
        spec: the robot (None = defaults): peak torque and current, joint and link s.
        scenes: optional controller name -> `Scene` (else rebuilt from each meta).
        clearance_at: "centre" (link centres) or "ends" (capsule ends), see
            `link_clearance_margins`.

    Returns:
        {controller: {"n_ticks", "n_trials", "sat", "projection", "torque", "current",
        "clearance", "wall"}}, plain floats and lists (JSON-serialisable).

    Raises:
        ValueError: an entry is malformed or a log lacks a key or has a wrong shape.
    """
    sp = spec or SnakeSpec()
    nj, nl = sp.n_joints, sp.n_links
    peak_tau = sp.actuator.peak_torque_nm
    peak_i = sp.actuator.peak_current_a
    jreg = _region_of(np.asarray(sp.joint_s))
    lreg = _region_of(np.asarray(sp.link_s))
    cache: dict = {}
    out: dict[str, dict[str, Any]] = {}
    if clearance_at not in ("centre", "ends"):
        raise ValueError(f"clearance_at={clearance_at!r} must be 'centre' or 'ends'")
    if not isinstance(logs_by_controller, Mapping) or not logs_by_controller:
        raise ValueError("logs_by_controller must be a non-empty mapping of controller name -> logs")
    for name, entry in logs_by_controller.items():
        trials = _as_trials(entry)
        if not trials:
            raise ValueError(f"controller {name!r} has no logs")
        sat, proj, tau, cur, wall, clear = [], [], [], [], [], []
        walled = True
        for log, meta in trials:
            for k in _REQUIRED:
                if k not in log:
                    raise ValueError(f"log of controller {name!r} is missing key {k!r}")
            s_a = np.asarray(log["sat_active"], dtype=bool)
            T = s_a.shape[0]
            shapes = {"sat_active": (T, nj), "proj_active": (T,), "tau": (T, nj), "current": (T, nj),
                      "wall_force": (T, nl), "link_pose": (T, nl, 3)}
            for k, shp in shapes.items():
                if np.shape(log[k]) != shp:
                    raise ValueError(f"log[{k!r}] of controller {name!r} has shape {np.shape(log[k])}, expected {shp}")
            sat.append(s_a)
            proj.append(np.asarray(log["proj_active"], dtype=bool))
            tau.append(np.asarray(log["tau"], dtype=float))
            cur.append(np.asarray(log["current"], dtype=float))
            wall.append(np.asarray(log["wall_force"], dtype=float))
            scene = scenes[name] if scenes is not None and name in scenes else _scene_from_meta(meta, sp, cache)
            if scene.params.walls:
                clear.append(link_clearance_margins(log["link_pose"], scene, at=clearance_at))
            else:
                walled = False
        S = np.concatenate(sat)
        P = np.concatenate(proj)
        tau_m = peak_tau - np.abs(np.concatenate(tau))
        I = np.abs(np.concatenate(cur)) / peak_i
        W = np.concatenate(wall)
        rep: dict[str, Any] = {"n_ticks": int(S.shape[0]), "n_trials": len(trials)}
        rep["sat"] = {
            "any_frac": float(S.any(axis=1).mean()),
            "joint_tick_frac": float(S.mean()),
            "per_joint_frac": [float(v) for v in S.mean(axis=0)],
            "per_region_frac": {r: float(S[:, jreg == k].mean()) for k, r in enumerate(REGIONS)},
        }
        rep["projection"] = {"active_frac": float(P.mean())}
        flat = tau_m.ravel()
        rep["torque"] = {
            "peak_nm": peak_tau,
            "min_margin_nm": float(flat.min()),
            "p5_margin_nm": float(np.percentile(flat, 5)),
            "median_margin_nm": float(np.median(flat)),
            "mean_margin_nm": float(flat.mean()),
            "per_joint_min_margin_nm": [float(v) for v in tau_m.min(axis=0)],
            "per_region_min_margin_nm": {r: float(tau_m[:, jreg == k].min()) for k, r in enumerate(REGIONS)},
            "near_limit_frac": float(np.mean(flat <= _NEAR_LIMIT_FRAC * peak_tau)),
            "quantiles_nm": _quantiles(flat),
        }
        rep["current"] = {"max_norm": float(I.max()), "p95_norm": float(np.percentile(I, 95))}
        if walled and clear:
            C = np.concatenate(clear)
            cf = C.ravel()
            rep["clearance"] = {
                "min_margin_m": float(cf.min()),
                "p5_margin_m": float(np.percentile(cf, 5)),
                "median_margin_m": float(np.median(cf)),
                "per_link_min_margin_m": [float(v) for v in C.min(axis=0)],
                "per_region_min_margin_m": {r: float(C[:, lreg == k].min()) for k, r in enumerate(REGIONS)},
                "contact_frac": float(np.mean(cf <= 0.0)),
                "quantiles_m": _quantiles(cf),
                "at": clearance_at,
            }
        else:
            rep["clearance"] = None
        wmax = W.max(axis=1)
        rep["wall"] = {"contact_frac": float(np.mean(wmax > 0.0)), "mean_max_force_n": float(wmax.mean()),
                       "max_force_n": float(wmax.max())}
        out[str(name)] = rep
    return out


def plot_saturation(report: Mapping[str, Mapping[str, Any]], out_dir: str | Path, *, prefix: str = "saturation"
                    ) -> list[Path]:
    """Write the saturation figures (PNG, Agg backend) and return their paths.

    Figures: per-joint `sat` activity; torque-margin CDF; clearance-margin CDF and
    per-link minimum clearance (walled scenes only).

    Args:
        report: the output of `saturation_report`.
        out_dir: directory (created if missing).
        prefix: file-name prefix.

    Returns:
        The PNG paths written.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    if not report:
        raise ValueError("report is empty")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    names = list(report)

    fig, ax = plt.subplots(figsize=(7, 3.5))
    nj = len(report[names[0]]["sat"]["per_joint_frac"])
    wbar = 0.8 / len(names)
    for k, nm in enumerate(names):
        ax.bar(np.arange(nj) + k * wbar, report[nm]["sat"]["per_joint_frac"], width=wbar,
               label=f"{nm} (proj {report[nm]['projection']['active_frac']:.1%})")
    ax.set_xlabel("joint (0 = head)")
    ax.set_ylabel("fraction of ticks past the sat knee")
    ax.legend(fontsize=8)
    fig.tight_layout()
    p = out / f"{prefix}_sat_per_joint.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for nm in names:
        q = report[nm]["torque"]["quantiles_nm"]
        ax.plot(q, np.linspace(0, 1, len(q)), label=nm)
    ax.set_xlabel("torque margin  peak - |tau|  (N m)")
    ax.set_ylabel("CDF over joint-ticks")
    ax.legend(fontsize=8)
    fig.tight_layout()
    p = out / f"{prefix}_torque_margin_cdf.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    walled = [nm for nm in names if report[nm].get("clearance")]
    if walled:
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.5))
        for nm in walled:
            c = report[nm]["clearance"]
            q = np.asarray(c["quantiles_m"]) * 1e3
            a1.plot(q, np.linspace(0, 1, q.size), label=nm)
            a2.plot(np.asarray(c["per_link_min_margin_m"]) * 1e3, marker="o", ms=3, label=nm)
        a1.set_xlabel("clearance margin (mm)")
        a1.set_ylabel("CDF over link-ticks")
        a2.set_xlabel("link (0 = head)")
        a2.set_ylabel("min clearance margin (mm)")
        a2.axhline(0.0, color="k", lw=0.6)
        a1.legend(fontsize=8)
        fig.tight_layout()
        p = out / f"{prefix}_clearance.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    return paths
