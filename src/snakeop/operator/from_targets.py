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

from snakeop.core.spec import SnakeSpec
from snakeop.operator.fields import Calibration
from snakeop.operator.train import OperatorDataset, merge_training_sets, training_set_from_arrays
from snakeop.core.contract import SceneInfo
from snakeop.control.fixed import OpenLoopSerpenoid
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.operator.recurrent import grid_to_joints
from snakeop.serpenoid import envelope_keeping_amplitude, lag_from_phase
from snakeop.operator.dataset import DatasetReader

__all__ = ["calibration_routine", "load_training_set", "envelope_labels", "lag_labels", "grid_lift", "GEOMETRY_GROUP", "CLEARANCE_BANDS"]

#: the context key that groups samples by passage geometry for the held-out split
GEOMETRY_GROUP = "geometry_group"
#: κ band edges of the held-out geometry groups (fixture × band)
CLEARANCE_BANDS = (1.2, 1.4, 1.6)


def calibration_routine(spec: SnakeSpec, *, seed: int = 0, duration_s: float = 4.0,
                        amplitude_rad: float = 0.05) -> Calibration:
    """Fit a `Calibration` from low-amplitude body waves in a wide straight fixture.

    Records no-load current, encoder drift and pressure-strip offsets (the body barely
    touches the walls at this amplitude). Deterministic for a seed.
    """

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


def load_training_set(paths: Sequence[str | Path], spec: SnakeSpec, calibration: Calibration, *,
                      n_s: int = 32, accepted_only: bool = True, every_window: bool = False) -> OperatorDataset:
    """Concatenate teacher datasets (e.g. DAgger rounds) into an `OperatorDataset`.

    Only fresh states are training pairs: windows recorded while their label was
    executing (``executing_label``) are dropped (a dataset without that field is used whole).

    ``every_window``: keep every stored window instead, for the free supervision of an
    operator's clearance head (`snakeop.operator.model`): the windows that are not training
    pairs (executing a label, or, with ``accepted_only``, not accepted) stay with sample
    weight 0 and every channel unlabelled (mask 0, target 0), so that the imitation terms
    and the validation fits see exactly the pairs of ``every_window=False``.
    """
    keys = ["obs_t", "obs_q", "obs_qd", "obs_current", "obs_accel", "obs_pressure", "obs_module_ok", "target_u",
            "ctx_fixture", "ctx_clearance", "ctx_friction", "ctx_bend_radius_m", "ctx_payload_offset_m",
            "ctx_payload_kg", "ctx_scene_hash", "dagger_round"]
    parts = []
    for p in paths:
        rd = DatasetReader(str(p))
        # every window read whole when it is kept; its acceptance is then a flag, not a filter
        flag_accepted = every_window and accepted_only
        extra = [k for k in ("executing_label",) + (("accepted",) if flag_accepted else ()) if rd.schema.get(k)]
        a = rd.arrays(keys + extra, accepted_only=accepted_only and not every_window)
        pair = np.ones(len(a["obs_q"]), dtype=bool)
        if "executing_label" in a:
            pair &= ~np.asarray(a.pop("executing_label"), dtype=bool)
        if "accepted" in a:
            pair &= np.asarray(a.pop("accepted"), dtype=bool)
        if every_window:
            a["target_u"] = np.where(pair[:, None, None], np.nan_to_num(a["target_u"]), 0.0)
        else:
            a = {k: v[pair] for k, v in a.items()}
        ds = training_set_from_arrays(a, spec, s_grid=np.asarray(rd.constant("s_grid"), dtype=float),
                                      calibration=calibration, n_s=n_s, window=int(a["obs_q"].shape[1]))
        if every_window:
            ds.weights = pair.astype(np.float32)
            ds.channel_mask = np.repeat(pair.astype(np.float32)[:, None], ds.U.shape[1], axis=1)
        ds.context["bend_radius_m"] = np.nan_to_num(ds.context["bend_radius_m"], nan=0.0)
        # held out by passage geometry, not at random: clearance bands x fixture
        ds.context["geometry_group"] = np.array([f"{f}:{int(np.digitize(k, CLEARANCE_BANDS))}" for f, k in
                                                 zip(ds.context["fixture_id"], ds.context["clearance"])])
        parts.append(ds)
    return parts[0] if len(parts) == 1 else merge_training_sets(*parts)


def lag_labels(U: np.ndarray, bounds, *, n_joints: int) -> tuple[np.ndarray, int]:
    """Labels' phase channel in the local phase-lag coordinates of `snakeop.operator.policies.PHASE_COORDINATES`.

    The lag field is a field over the joints (`snakeop.serpenoid.lag_from_phase` of the
    label's Δφ at the joints, clipped to the phase bound); the labels live on the body grid
    and both networks' outputs reach the joints by the same linear interpolation
    (`grid_to_joints`), so the body-grid lag field is the smoothest one (least squares of its
    first differences) whose interpolation at the joints is exactly the joint lag field. A
    label whose lags lie inside the bound is then commanded exactly as labelled.

    Args:
        U: labels (N, K, S) on the body grid, channel 1 Δφ (rad); not modified.
        bounds: the output bounds (`CorrectionBounds`): δφ is clipped to ``phase_rad``.
        n_joints: the robot's joints.

    Returns:
        (a copy of U with channel 1 replaced, the number of joint lag values clipped to the bound).
    """
    out = np.array(U, copy=True)
    S = out.shape[-1]
    J = grid_to_joints(S, n_joints)  # (n_joints, S)
    lag = lag_from_phase(np.einsum("js,ns->nj", J, out[:, 1].astype(np.float64)))
    n_clipped = int(np.count_nonzero(np.abs(lag) > bounds.phase_rad))
    lag = np.clip(lag, -bounds.phase_rad, bounds.phase_rad)
    out[:, 1] = np.einsum("sj,nj->ns", grid_lift(J), lag)
    return out, n_clipped


def grid_lift(J: np.ndarray) -> np.ndarray:
    """(S, n) map from joint values y to the body-grid field f with J f = y exactly and the
    least Σ (f_{k+1} − f_k)² (the equality-constrained least squares, by its KKT system)."""
    n, S = J.shape
    D = np.diff(np.eye(S), axis=0)
    K = np.block([[2.0 * D.T @ D, J.T], [J, np.zeros((n, n))]])
    rhs = np.vstack([np.zeros((S, n)), np.eye(n)])
    return np.linalg.solve(K, rhs)[:S]


def envelope_labels(U: np.ndarray, bounds, *, amplitude_rad: float, phase_lag_rad: float) -> tuple[np.ndarray, int]:
    """Labels' joint-amplitude channel in the envelope coordinates of `snakeop.operator.policies.AMPLITUDE_COORDINATES`.

    ΔW = (A + ΔA) sin²(φ/2) / sin²((φ + Δφ)/2) − A per body point, the amplitude at the
    nominal lag φ of a wave as wide as the label's (A + ΔA at φ + Δφ, Δφ clipped to its
    bound); the inverse of the policy's read-out, so a label whose ΔW lies inside the
    amplitude bound is commanded exactly as labelled.

    Args:
        U: labels (N, K, S), channel 0 ΔA and channel 1 Δφ (rad); not modified.
        bounds: the output bounds (`CorrectionBounds`): Δφ is clipped to ``phase_rad`` and
            ΔW to ``amp_rad``.
        amplitude_rad, phase_lag_rad: the nominal gait the labels correct.

    Returns:
        (a copy of U with channel 0 replaced, the number of label values ΔW clipped to the bound).
    """
    out = np.array(U, copy=True)
    lag = phase_lag_rad + np.clip(out[:, 1], -bounds.phase_rad, bounds.phase_rad)
    dw = envelope_keeping_amplitude(amplitude_rad + out[:, 0].astype(np.float64), phase_lag_rad, lag) - amplitude_rad
    n_clipped = int(np.count_nonzero(np.abs(dw) > bounds.amp_rad))
    out[:, 0] = np.clip(dw, -bounds.amp_rad, bounds.amp_rad)
    return out, n_clipped

