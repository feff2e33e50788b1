"""From teacher datasets to training sets: calibration, field windows, context.

The dataset keeps the raw proprioceptive window of every sample (the `Observation`
streams), so the fields are recomputed here with the deployed `FieldBuilder` — the
exact causal path the controller runs — under a `Calibration` fitted by the paper's
low-amplitude routine in a straight fixture (never the test scene).
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from snakeop.control.base import Observation
from snakeop.dynamics.scene import FIXTURES
from snakeop.dynamics.spec import SnakeSpec
from snakeop.operator.fields import Calibration, FieldBuilder, body_grid
from snakeop.operator.train import OperatorDataset

__all__ = ["calibration_routine", "fields_from_windows", "load_training_set"]


def calibration_routine(spec: SnakeSpec, *, seed: int = 0, duration_s: float = 4.0,
                        amplitude_rad: float = 0.05) -> Calibration:
    """Fit a `Calibration` from low-amplitude body waves in a wide straight fixture.

    Records no-load current, encoder drift and pressure-strip offsets (the body barely
    touches the walls at this amplitude). Deterministic for a seed.
    """
    from snakeop.control.base import SceneInfo
    from snakeop.control.fixed import OpenLoopSerpenoid
    from snakeop.dynamics.rig import Rig
    from snakeop.dynamics.scene import SceneParams, build_scene

    rig = Rig(build_scene(SceneParams(fixture="straight", clearance=1.8, length_m=2.0), spec), seed=seed)
    ctrl = OpenLoopSerpenoid(amplitude_rad=amplitude_rad, ramp_s=0.5)
    ctrl.reset(SceneInfo(spec=spec))
    obs = rig.observe()
    observations, commanded = [], []
    for _ in range(int(round(duration_s * spec.control_hz))):
        cmd = ctrl.step(obs)
        rig.apply(cmd)
        obs = rig.observe()
        observations.append(obs)
        commanded.append(rig.commanded.copy())
    return Calibration.fit(spec, observations, commanded_q=np.asarray(commanded))


def fields_from_windows(arrays: dict[str, np.ndarray], spec: SnakeSpec, calibration: Calibration, *,
                        n_s: int = 32) -> np.ndarray:
    """Field windows (N, C, S, W) from stored raw windows (``obs_*`` arrays, (N, W, ...))."""
    n, W = arrays["obs_q"].shape[:2]
    fb = FieldBuilder(spec, calibration, n_s=n_s, window=W)
    out = np.empty((n, *fb.shape), np.float32)
    for i in range(n):
        fb.reset()
        for k in range(W):
            fb.update(Observation(t=float(arrays["obs_t"][i, k]), q=arrays["obs_q"][i, k], qd=arrays["obs_qd"][i, k],
                                  current=arrays["obs_current"][i, k], accel=arrays["obs_accel"][i, k],
                                  pressure=arrays["obs_pressure"][i, k], module_ok=arrays["obs_module_ok"][i, k]))
        out[i] = fb.window_view()
    return out


def load_training_set(paths: Sequence[str | Path], spec: SnakeSpec, calibration: Calibration, *,
                      n_s: int = 32, accepted_only: bool = True) -> OperatorDataset:
    """Concatenate teacher datasets (e.g. DAgger rounds) into an `OperatorDataset`."""
    from snakeop.operator.dataset import DatasetReader

    keys = ["obs_t", "obs_q", "obs_qd", "obs_current", "obs_accel", "obs_pressure", "obs_module_ok", "target_u",
            "ctx_fixture", "ctx_clearance", "ctx_friction", "ctx_bend_radius_m", "ctx_payload_offset_m",
            "ctx_scene_seed", "dagger_round"]
    parts = []
    for p in paths:
        rd = DatasetReader(str(p))
        a = rd.arrays(keys, accepted_only=accepted_only)
        s_grid = np.asarray(rd.constant("s_grid"), dtype=float)
        U = a["target_u"].astype(np.float64)
        grid = body_grid(n_s)
        if s_grid.shape != grid.shape or not np.allclose(s_grid, grid):
            U = np.stack([np.stack([np.interp(grid, s_grid, U[i, c]) for c in range(3)]) for i in range(len(U))])
        fixture = np.array([FIXTURES.index(f.decode() if isinstance(f, bytes) else str(f)) for f in a["ctx_fixture"]])
        ctx = {"fixture_id": fixture.astype(np.int64), "clearance": a["ctx_clearance"], "friction": a["ctx_friction"],
               "bend_radius_m": np.nan_to_num(a["ctx_bend_radius_m"], nan=0.0),
               "payload_offset_m": a["ctx_payload_offset_m"], "scene_id": a["ctx_scene_seed"].astype(np.int64)}
        X = fields_from_windows(a, spec, calibration, n_s=n_s)
        parts.append(OperatorDataset(X=X, U=U.astype(np.float32), context=ctx))
    if len(parts) == 1:
        return parts[0]
    from snakeop.operator.train import merge_training_sets

    return merge_training_sets(*parts)
