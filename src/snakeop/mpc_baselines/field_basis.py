"""A compact smooth basis for correction fields along the body, and their MuJoCo evaluation.

A correction field u(s) = (ΔA, Δφ, Δk)(s), s in [0, 1] (head = 0), is written in a
few shifted Legendre polynomials per channel: ``coefs`` of shape (3, n_coef). The same
basis serves the CasADi teacher (decision variables), the shooting teacher and the
label check in MuJoCo.

`FieldEvaluator` applies candidate fields from a saved simulator state through the
exact gait pipeline of the controllers (Eq. 3 with the phase accumulator and its rate
limits, the impedance map), open loop, as batched `mujoco.rollout` calls, and scores
each by the head's centreline progress — the check every teacher label must pass.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import mujoco
import numpy as np
from mujoco import rollout

from snakeop.dynamics.scene import Scene
from snakeop.serpenoid import CorrectedGait, ImpedanceMap

__all__ = ["FieldBasis", "PlantState", "FieldEvaluator"]

CHANNELS = ("amp", "phase", "stiffness")


@dataclass(frozen=True)
class FieldBasis:
    """Shifted Legendre polynomials P_0..P_{n-1}(2s - 1) per channel.

    Attributes:
        n_coef: polynomials per channel.
        scale: physical size of a unit coefficient per channel (rad, rad, Δk units).
    """

    n_coef: int = 3
    scale: tuple[float, float, float] = (0.3, 0.8, 1.0)

    def __post_init__(self) -> None:
        if not 1 <= self.n_coef <= 8:
            raise ValueError(f"n_coef={self.n_coef} is outside its valid range [1, 8]")

    def matrix(self, s: np.ndarray) -> np.ndarray:
        """(len(s), n_coef) basis values."""
        x = 2.0 * np.asarray(s, dtype=float) - 1.0
        return np.stack([np.polynomial.legendre.Legendre.basis(k)(x) for k in range(self.n_coef)], axis=-1)

    def field(self, coefs: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Field values (..., 3, len(s)) of coefficients (..., 3, n_coef)."""
        B = self.matrix(s)
        return np.einsum("...ck,sk->...cs", np.asarray(coefs, dtype=float), B) * np.asarray(self.scale)[:, None]

    def fit(self, field: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Least-squares coefficients (3, n_coef) of a field (3, len(s))."""
        B = self.matrix(s)
        return np.linalg.lstsq(B, (np.asarray(field) / np.asarray(self.scale)[:, None]).T, rcond=None)[0].T


@dataclass
class PlantState:
    """Everything needed to continue a traversal from a tick: simulator and gait state."""

    mj_state: np.ndarray  # mjSTATE_FULLPHYSICS
    gait: CorrectedGait
    t: float
    warmstart: np.ndarray | None = None  # the solver's qacc_warmstart
    torque_limit_nm: np.ndarray | None = None  # the drives' (temperature-derated) limits
    # the nominal gait's constant stiffness the Δk corrections are around (None: the spec's)
    nominal_stiffness_nm_per_rad: float | None = None

    @staticmethod
    def capture(rig, gait: CorrectedGait, *, nominal_stiffness_nm_per_rad: float | None = None) -> "PlantState":
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        st = np.empty(mujoco.mj_stateSize(rig.model, spec))
        mujoco.mj_getState(rig.model, rig.data, st, spec)
        return PlantState(mj_state=st, gait=copy.deepcopy(gait), t=rig.t,
                          warmstart=rig.data.qacc_warmstart.copy(),
                          torque_limit_nm=rig.model.actuator_forcerange[:, 1].copy(),
                          nominal_stiffness_nm_per_rad=nominal_stiffness_nm_per_rad)


class FieldEvaluator:
    """Scores candidate correction fields in MuJoCo from a `PlantState`.

    Args:
        scene: the scene (its saved MJCF is compiled once per candidate slot).
        basis: the field basis.
        max_batch: candidate slots (one model each, gains rewritten per call).
        nthread: rollout threads.
    """

    def __init__(self, scene: Scene, *, basis: FieldBasis = FieldBasis(), max_batch: int = 16, nthread: int = 1):
        self.scene = scene
        self.spec = scene.snake
        self.basis = basis
        self.models = [scene.compile() for _ in range(max_batch)]
        self.datas = [mujoco.MjData(self.models[0]) for _ in range(max(1, nthread))]
        self.impedance = ImpedanceMap(self.spec)
        self._k0_state: float | None = None
        self.joint_B = basis.matrix(np.asarray(self.spec.joint_s))
        base = self.models[0]
        self._p0 = base.body_pos[base.body("link0").id][:2].copy()
        q0 = base.body_quat[base.body("link0").id]
        self._h0 = 2 * math.atan2(q0[3], q0[0])
        # FULLPHYSICS state = [time, qpos, qvel, ...]; loose blocks may precede the snake in qpos
        self._root = [1 + int(base.jnt_qposadr[base.joint(n).id]) for n in ("root_x", "root_y", "root_yaw")]

    def joint_corrections(self, coefs: np.ndarray) -> np.ndarray:
        """(..., 3, n_joints) corrections at the joints."""
        return np.einsum("...ck,jk->...cj", np.asarray(coefs, float), self.joint_B) * np.asarray(self.basis.scale)[:, None]

    def controls(self, state: PlantState, corr: np.ndarray, n_ticks: int,
                 travel_offsets: np.ndarray | None = None) -> np.ndarray:
        """(B, n_ticks * substeps, nu) servo targets from the gait pipeline, open loop.

        ``travel_offsets``: (B, n_joints) travelling curvature offsets (rad) held over the
        horizon, through the gait's own clip and rate limit (`CorrectedGait.step`); None: the
        state's gait keeps no travelling offset target (as a plain teacher's candidates)."""
        sp = self.spec
        B = corr.shape[0]
        out = np.empty((B, n_ticks, sp.n_joints))
        for b in range(B):
            g = copy.deepcopy(state.gait)
            tb = None if travel_offsets is None else travel_offsets[b]
            for k in range(n_ticks):
                out[b, k] = g.step(sp.control_period_s, corr[b, 0], corr[b, 1], travel_offsets=tb)
        return np.repeat(out, sp.substeps, axis=1)

    def head_progress(self, state_traj: np.ndarray) -> np.ndarray:
        """(B, T) head centreline coordinate from rollout states (FULLPHYSICS layout)."""
        sp = self.spec
        ix, iy, iyaw = self._root
        X, Y, yaw = state_traj[..., ix], state_traj[..., iy], state_traj[..., iyaw]
        hx = self._p0[0] + X + sp.radius_m * np.cos(self._h0 + yaw)
        hy = self._p0[1] + Y + sp.radius_m * np.sin(self._h0 + yaw)
        s, _, _ = self.scene.centreline.project(np.stack([hx, hy], axis=-1))
        return s

    def evaluate(self, state: PlantState, coefs: np.ndarray, *, horizon_s: float, skip_s: float = 0.0,
                 travel_offsets: np.ndarray | None = None) -> dict:
        """Progress (m) and mean speed (m/s) of each candidate (B, 3, n_coef) over the horizon
        (``travel_offsets``: (B, n_joints) per candidate, see `controls`)."""
        coefs = np.asarray(coefs, dtype=float)
        B = coefs.shape[0]
        if B > len(self.models):
            raise ValueError(f"batch {B} exceeds max_batch={len(self.models)}")
        sp = self.spec
        corr = self.joint_corrections(coefs)
        n_ticks = int(round(horizon_s / sp.control_period_s))
        if travel_offsets is not None:
            travel_offsets = np.asarray(travel_offsets, dtype=float).reshape(B, sp.n_joints)
        ctrl = self.controls(state, corr, n_ticks, travel_offsets)
        models = self.models[:B]
        if state.nominal_stiffness_nm_per_rad != self._k0_state:  # Δk is around the state's nominal
            self._k0_state = state.nominal_stiffness_nm_per_rad
            self.impedance = ImpedanceMap(sp, nominal_stiffness_nm_per_rad=self._k0_state)
        for b, m in enumerate(models):
            k, c = self.impedance.gains(corr[b, 2])
            m.actuator_gainprm[:, 0] = k
            m.actuator_biasprm[:, 1] = -k
            m.actuator_biasprm[:, 2] = -c
            if state.torque_limit_nm is not None:
                m.actuator_forcerange[:, 0] = -state.torque_limit_nm
                m.actuator_forcerange[:, 1] = state.torque_limit_nm
        init = np.tile(state.mj_state, (B, 1))
        warm = None if state.warmstart is None else np.tile(state.warmstart, (B, 1))
        traj, _ = rollout.rollout(models, self.datas, init, ctrl, initial_warmstart=warm)
        sub = sp.substeps
        s_head = self.head_progress(traj[:, sub - 1::sub])
        s_start = float(self.head_progress(state.mj_state[None, None, :])[0, 0])
        t = (np.arange(n_ticks) + 1) * sp.control_period_s
        i0 = int(np.searchsorted(t, skip_s)) if skip_s > 0 else 0
        s_ref = s_start if i0 == 0 else s_head[:, i0]
        span = t[-1] - (0.0 if i0 == 0 else t[i0])
        progress = s_head[:, -1] - s_ref
        return {"progress_m": progress, "speed_m_s": progress / span, "final_s": s_head[:, -1],
                "qpos_final": traj[:, -1, 1:1 + self.models[0].nq]}
