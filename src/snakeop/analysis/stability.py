"""Orbital stability of the closed-loop gait and the incremental gain of the bounded residual.

**Floquet multipliers (Poincaré map on the gait phase).** Every gait controller is
periodic in time with the gait period T = 2π/ω (80 Hz ticks, T = 2 s = 160 ticks at the
spec's defaults), so the stroboscopic map P: state(t0) -> state(t0 + T) is a Poincaré
map whose section is the gait phase. A periodic gait is a fixed point x* of P (a
*relative* fixed point when the motion drifts along a symmetry); its multipliers are
the eigenvalues of the Jacobian DP(x*), found here by central finite differences on
MuJoCo: from a point on the settled orbit, each reduced coordinate is perturbed by
±ε, the closed loop (plant, controller) runs one period, and the reduced state is
read back.

*Reduced coordinates* (configurable, see `parse_reduced`): the body's SHAPE (the
joint angles q_0..q_{n-1}) and VELOCITY (joint rates, and the head link's velocity in
its own body frame: forward, lateral, yaw rate) plus any of the pose coordinates
x (root_x, along the entry axis), y (root_y, lateral) and heading (root_yaw).
The vertical slide (z, z') is left out: the floor holds it in a stiff, strongly
damped contact, and it is carried along unperturbed like the controller's and the
motors' internal states.

*Neutral directions* are the coordinates along which the scene is symmetric; a
symmetry gives a multiplier of exactly 1 and must not be mistaken for marginal
stability:

* straight pipe: the axial translation x is neutral; the lateral offset y and the
  heading are NOT (the walls restore them), so ``reduced="auto"`` keeps
  ``y+heading+shape+velocity``;
* open ground (``SceneParams(walls=False)``): x, y and heading are all neutral, so
  ``"auto"`` keeps ``shape+velocity`` (velocities in the head's body frame make the
  reduced map invariant under planar rigid motions);
* other fixtures: nothing is neutral (and no periodic orbit need exist).

Including a neutral coordinate (e.g. ``reduced="x+y+heading+shape+velocity"``) is the
check: a symmetry does not feed back into the other coordinates, so DP is block
triangular, ``neutral_coupling`` (the largest |∂(non-neutral)/∂(neutral)|) is ~0 and
the neutral block's multipliers are ~1. ``max_abs_nonneutral`` is always the spectral
radius of the non-neutral block.

*Controller state.* The controller (gait phase accumulator, supervisor timers and
filters, previous command) is deep-copied together with the MuJoCo state
(``mj_getState``/``mj_setState``, mjSTATE_INTEGRATION, which includes the solver's
warm start) for every perturbed run, and is not itself perturbed. The multipliers are
those of the full closed loop when the controller's state is a function of time only
on and near the orbit (true for `OpenLoopSerpenoid`, and for `fixed_serpenoid` while its
supervisor and projection stay inactive: see ``supervisor_active_frac`` and
``projection_active_frac`` in the result). Sensor noise is off (``sensor_noise=False``);
encoder quantisation stays, which matters only where the controller uses q.

*Convergence.* ``orbit_residual`` = max |P(x*) - x*| over the non-neutral
coordinates. A converged orbit has it ~0; a large value means the settled motion is
not periodic, and the eigenvalues then describe the one-period linearisation of an
aperiodic trajectory (finite-time growth), not the stability of an orbit.

*Non-smoothness.* Contacts make P piecewise smooth; the default ε = (1e-5 rad or m,
1e-4 rad/s or m/s) is far above the solver's tolerance and small against contact
transitions, and the tests check that the multipliers barely move when ε changes 10x.

**Incremental gain of the bounded residual** (`incremental_gain_bound`): the Lipschitz
constant, per control tick, of the map from the correction field (ΔA(s), Δφ(s)) to the
projected joint command, as the product of the stages' Lipschitz constants computed
from the `CorrectedGait` formulas; `empirical_incremental_gain` measures it through the
real `CorrectedGait` + `CommandProjector`; `operator_lipschitz_estimate` estimates a
torch operator's local Lipschitz constant by power iteration on its Jacobian.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import mujoco
import numpy as np

from snakeop.core.contract import Controller, SceneInfo
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.core.errors import SpecError
from snakeop.core.spec import SnakeSpec
from snakeop.dynamics.rig import Rig
from snakeop.serpenoid.corrected import FieldSampler
from snakeop.serpenoid.corrected import SaturationLimits
from snakeop.core.bounds import CorrectionBounds
from snakeop.control.projection import CommandProjector
from snakeop.serpenoid import CorrectedGait, ImpedanceMap, SerpenoidParams

__all__ = [
    "REDUCED_GROUPS",
    "parse_reduced",
    "finite_difference_jacobian",
    "floquet_from_jacobian",
    "RigPeriodMap",
    "FloquetResult",
    "floquet_multipliers",
    "IncrementalGainBound",
    "incremental_gain_bound",
    "EmpiricalGain",
    "empirical_incremental_gain",
    "LipschitzEstimate",
    "operator_lipschitz_estimate",
]

REDUCED_GROUPS = ("x", "y", "heading", "shape", "velocity", "body_velocity", "joint_velocity")
_DEFAULT_EPS = (1e-5, 1e-4)  # (position-like: rad or m, velocity-like: rad/s or m/s)


# ---------------------------------------------------------------------------------------
# generic finite-difference Floquet machinery
# ---------------------------------------------------------------------------------------
def finite_difference_jacobian(fn: Callable[[np.ndarray], np.ndarray], x0: np.ndarray,
                               eps: float | np.ndarray) -> np.ndarray:
    """Central-difference Jacobian of ``fn`` at ``x0``.

    Args:
        fn: map R^n -> R^m (called 2n times).
        x0: (n,) evaluation point.
        eps: step, scalar or (n,) per coordinate, every entry > 0.

    Returns:
        (m, n) Jacobian, column j = (fn(x0 + eps_j e_j) - fn(x0 - eps_j e_j)) / (2 eps_j).
    """
    x0 = np.asarray(x0, dtype=float).reshape(-1)
    n = x0.size
    e = np.broadcast_to(np.asarray(eps, dtype=float), (n,)).copy()
    if not np.all(np.isfinite(e)) or np.any(e <= 0):
        raise ValueError(f"eps must be positive and finite, got {eps!r}")
    cols = []
    for j in range(n):
        xp, xm = x0.copy(), x0.copy()
        xp[j] += e[j]
        xm[j] -= e[j]
        cols.append((np.asarray(fn(xp), dtype=float) - np.asarray(fn(xm), dtype=float)) / (2.0 * e[j]))
    return np.column_stack(cols)


def floquet_from_jacobian(jac: np.ndarray, neutral: np.ndarray | Sequence[bool] | None = None) -> dict[str, Any]:
    """Multipliers of a period-map Jacobian, split into neutral and non-neutral blocks.

    Args:
        jac: (n, n) Jacobian of the period map.
        neutral: (n,) bool mask of neutral (symmetry) coordinates, or None (none).

    Returns:
        dict with "multipliers" (all eigenvalues, by decreasing modulus), "nonneutral"
        (eigenvalues of the non-neutral block), "neutral" (of the neutral block),
        "max_abs_nonneutral" (spectral radius of the non-neutral block; nan if empty) and
        "neutral_coupling" (max |J[non-neutral, neutral]|, 0 if either block is empty).
    """
    J = np.asarray(jac, dtype=float)
    if J.ndim != 2 or J.shape[0] != J.shape[1]:
        raise ValueError(f"jac must be square, got shape {J.shape}")
    n = J.shape[0]
    mask = np.zeros(n, dtype=bool) if neutral is None else np.asarray(neutral, dtype=bool).reshape(-1)
    if mask.shape != (n,):
        raise ValueError(f"neutral must have shape ({n},), got {mask.shape}")

    def eig(M: np.ndarray) -> np.ndarray:
        if M.size == 0:
            return np.zeros(0, dtype=complex)
        w = np.linalg.eigvals(M).astype(complex)
        return w[np.argsort(-np.abs(w), kind="stable")]

    nn = ~mask
    lam_nn = eig(J[np.ix_(nn, nn)])
    lam_n = eig(J[np.ix_(mask, mask)])
    coupling = float(np.max(np.abs(J[np.ix_(nn, mask)]))) if nn.any() and mask.any() else 0.0
    return {
        "multipliers": eig(J),
        "nonneutral": lam_nn,
        "neutral": lam_n,
        "max_abs_nonneutral": float(np.abs(lam_nn).max()) if lam_nn.size else math.nan,
        "neutral_coupling": coupling,
    }


def parse_reduced(reduced: str, params: SceneParams) -> tuple[str, ...]:
    """The coordinate groups of a ``reduced`` description.

    Args:
        reduced: "auto", or groups joined by "+", from ``REDUCED_GROUPS``: "x", "y",
            "heading" (pose), "shape" (joint angles), "body_velocity" (head forward,
            lateral, yaw rate in the head frame), "joint_velocity", "velocity" (both).
            "auto": ``y+heading+shape+velocity`` in a walled scene, ``shape+velocity``
            on open ground (the non-neutral coordinates; see the module docstring).
        params: the scene (for "auto").

    Returns:
        The groups, in canonical order, "velocity" expanded.
    """
    if not isinstance(reduced, str) or not reduced.strip():
        raise ValueError(f"reduced must be 'auto' or groups joined by '+' from {REDUCED_GROUPS}, got {reduced!r}")
    if reduced == "auto":
        reduced = "y+heading+shape+velocity" if params.walls else "shape+velocity"
    toks = [t.strip() for t in reduced.split("+")]
    bad = [t for t in toks if t not in REDUCED_GROUPS]
    if bad:
        raise ValueError(f"reduced: unknown group(s) {bad}; valid groups are {REDUCED_GROUPS} or 'auto'")
    groups = set(toks)
    if "velocity" in groups:
        groups.discard("velocity")
        groups |= {"body_velocity", "joint_velocity"}
    order = ("x", "y", "heading", "shape", "body_velocity", "joint_velocity")
    return tuple(g for g in order if g in groups)


def _neutral_groups(params: SceneParams) -> frozenset[str]:
    if not params.walls:
        return frozenset({"x", "y", "heading"})
    if params.fixture == "straight":
        return frozenset({"x"})
    return frozenset()


# ---------------------------------------------------------------------------------------
# the rig's period map
# ---------------------------------------------------------------------------------------
class RigPeriodMap:
    """The closed loop's one-period map on reduced coordinates, from a settled state.

    Builds a `Rig` (no sensor noise) for ``params``, resets the controller, runs
    ``n_settle_cycles`` periods and snapshots the MuJoCo state, the controller and the
    rig's own state. Calling the map with a reduced-coordinate perturbation restores
    the snapshot, applies the perturbation, runs one period and returns the reduced
    state at its end.

    Args:
        params: the scene.
        controller_factory: () -> a fresh `Controller`.
        spec: the robot (None = defaults).
        n_settle_cycles: periods run before the snapshot, >= 1.
        reduced: see `parse_reduced`.
        period_s: map period (s); None = 1 / spec.gait.frequency_hz. Must be a whole
            number of control ticks.
        forward_speed_m_s: task command given to the controller.
    """

    def __init__(self, params: SceneParams, controller_factory: Callable[[], Controller], *,
                 spec: SnakeSpec | None = None, n_settle_cycles: int = 6, reduced: str = "auto",
                 period_s: float | None = None, forward_speed_m_s: float = 0.05) -> None:

        if not isinstance(n_settle_cycles, int) or isinstance(n_settle_cycles, bool) or n_settle_cycles < 1:
            raise ValueError(f"n_settle_cycles={n_settle_cycles!r} must be an integer >= 1")
        sp = spec or SnakeSpec()
        self.spec = sp
        self.params = params
        T = 1.0 / sp.gait.frequency_hz if period_s is None else float(period_s)
        n_ticks = T / sp.control_period_s
        if not (math.isfinite(T) and T > 0 and abs(n_ticks - round(n_ticks)) < 1e-9 and round(n_ticks) >= 1):
            raise ValueError(f"period_s={T!r} must be a positive whole number of control periods "
                             f"({sp.control_period_s} s)")
        self.period_s = T
        self.n_ticks = int(round(n_ticks))
        self.groups = parse_reduced(reduced, params)
        neutral = _neutral_groups(params)
        self.scene = build_scene(params, sp)
        self.rig = Rig(self.scene, sensor_noise=False)
        m = self.rig.model
        self._qadr = {nm: int(m.jnt_qposadr[m.joint(nm).id]) for nm in ("root_x", "root_y", "root_z", "root_yaw")}
        self._dadr = {nm: int(m.jnt_dofadr[m.joint(nm).id]) for nm in ("root_x", "root_y", "root_z", "root_yaw")}
        self._jq = self.rig.joint_qadr.copy()
        self._jd = self.rig.joint_dadr.copy()
        names, kinds, neut = [], [], []
        nj = sp.n_joints
        for g in self.groups:
            if g in ("x", "y", "heading"):
                names.append(g)
                kinds.append("pos")
                neut.append(g in neutral)
            elif g == "shape":
                names += [f"q{i}" for i in range(nj)]
                kinds += ["pos"] * nj
                neut += [False] * nj
            elif g == "body_velocity":
                names += ["v_forward", "v_lateral", "yaw_rate"]
                kinds += ["vel"] * 3
                neut += [False] * 3
            else:
                names += [f"qd{i}" for i in range(nj)]
                kinds += ["vel"] * nj
                neut += [False] * nj
        self.coordinates = tuple(names)
        self.kinds = tuple(kinds)
        self.neutral = np.asarray(neut, dtype=bool)
        self.factory = controller_factory
        self.forward_speed_m_s = forward_speed_m_s
        # world heading at root_yaw = 0 and the world axes of the root slides (constant:
        # the slides precede the yaw hinge)
        rig = self.rig
        rig.reset(seed=0)
        d = rig.data
        R0 = d.xmat[rig.link_body_ids[0]]
        self._h0 = math.atan2(R0[3], R0[0]) - float(d.qpos[self._qadr["root_yaw"]])
        self._ax = np.array([d.xaxis[m.joint("root_x").id, :2], d.xaxis[m.joint("root_y").id, :2]])  # (2, 2)
        self.settle_residuals = self._settle(n_settle_cycles)
        self.x_ref = self._reduce()
        self.n_evals = 0
        self.supervisor_ticks = 0
        self.projection_ticks = 0
        self.ticks_run = 0

    # ---- state handling ---------------------------------------------------------
    def _settle(self, n_cycles: int) -> list[float]:
        rig = self.rig
        ctrl = self.factory()
        obs = rig.reset(seed=0)
        ctrl.reset(SceneInfo(spec=self.spec, forward_speed_m_s=self.forward_speed_m_s), seed=0)
        res = []
        prev = None
        for _ in range(n_cycles):
            for _ in range(self.n_ticks):
                cmd = ctrl.step(obs)
                rig.apply(cmd)
                obs = rig.observe()
            x = self._reduce()
            if prev is not None:
                res.append(float(np.max(np.abs((x - prev)[~self.neutral]))) if (~self.neutral).any() else 0.0)
            prev = x
        # the public state APIs capture everything that decides the future (bit-exact)
        self._ctrl = ctrl
        self._snap_rig = rig.get_state()
        self._snap_ctrl = ctrl.get_state()
        return res

    def _restore(self) -> Controller:
        self.rig.set_state(self._snap_rig)
        self._ctrl.set_state(self._snap_ctrl)
        return self._ctrl

    def _heading(self, qpos: np.ndarray) -> float:
        return self._h0 + float(qpos[self._qadr["root_yaw"]])

    def _reduce(self) -> np.ndarray:
        d = self.rig.data
        qp, qv = d.qpos, d.qvel
        out = []
        for g in self.groups:
            if g == "x":
                out.append(qp[self._qadr["root_x"]])
            elif g == "y":
                out.append(qp[self._qadr["root_y"]])
            elif g == "heading":
                out.append(qp[self._qadr["root_yaw"]])
            elif g == "shape":
                out.extend(qp[self._jq])
            elif g == "body_velocity":
                vw = self._ax.T @ np.array([qv[self._dadr["root_x"]], qv[self._dadr["root_y"]]])
                h = self._heading(qp)
                c, s = math.cos(h), math.sin(h)
                out += [c * vw[0] + s * vw[1], -s * vw[0] + c * vw[1], qv[self._dadr["root_yaw"]]]
            else:
                out.extend(qv[self._jd])
        return np.asarray(out, dtype=float)

    def _write(self, x: np.ndarray) -> None:
        """Set the reduced coordinates ``x`` (others unchanged), then mj_forward."""
        d = self.rig.data
        qp, qv = d.qpos, d.qvel
        # body-frame velocity of the unperturbed state, kept if not in the reduced set
        vw = self._ax.T @ np.array([qv[self._dadr["root_x"]], qv[self._dadr["root_y"]]])
        h = self._heading(qp)
        c, s = math.cos(h), math.sin(h)
        vb = np.array([c * vw[0] + s * vw[1], -s * vw[0] + c * vw[1]])
        k = 0
        nj = self.spec.n_joints
        for g in self.groups:
            if g == "x":
                qp[self._qadr["root_x"]] = x[k]
                k += 1
            elif g == "y":
                qp[self._qadr["root_y"]] = x[k]
                k += 1
            elif g == "heading":
                qp[self._qadr["root_yaw"]] = x[k]
                k += 1
            elif g == "shape":
                qp[self._jq] = x[k:k + nj]
                k += nj
            elif g == "body_velocity":
                vb = np.array([x[k], x[k + 1]])
                qv[self._dadr["root_yaw"]] = x[k + 2]
                k += 3
            else:
                qv[self._jd] = x[k:k + nj]
                k += nj
        # world velocity from the (possibly new) heading and body-frame velocity
        h = self._heading(qp)
        c, s = math.cos(h), math.sin(h)
        vw = np.array([c * vb[0] - s * vb[1], s * vb[0] + c * vb[1]])
        v_slide = self._ax @ vw
        qv[self._dadr["root_x"]] = v_slide[0]
        qv[self._dadr["root_y"]] = v_slide[1]
        mujoco.mj_forward(self.rig.model, self.rig.data)

    # ---- the map ----------------------------------------------------------------
    def __call__(self, x: np.ndarray) -> np.ndarray:
        """P(x): the reduced state one period after starting from reduced state ``x``.

        Args:
            x: (n,) reduced coordinates (``self.x_ref`` is the settled point).

        Returns:
            (n,) reduced coordinates after ``self.n_ticks`` control ticks.
        """
        x = np.asarray(x, dtype=float).reshape(-1)
        if x.shape != self.x_ref.shape:
            raise ValueError(f"x must have shape {self.x_ref.shape}, got {x.shape}")
        ctrl = self._restore()
        self._write(x)
        rig = self.rig
        obs = rig.observe()
        for _ in range(self.n_ticks):
            cmd = ctrl.step(obs)
            rig.apply(cmd)
            obs = rig.observe()
            info = cmd.info
            self.supervisor_ticks += bool(info.get("supervisor_active", False))
            self.projection_ticks += bool(info.get("proj_active", False))
        self.ticks_run += self.n_ticks
        self.n_evals += 1
        return self._reduce()

    def eps_vector(self, eps: float | tuple[float, float]) -> np.ndarray:
        """Per-coordinate steps from a scalar or (position, velocity) pair."""
        if np.ndim(eps) == 0:
            e_pos = e_vel = float(eps)
        else:
            if len(eps) != 2:
                raise ValueError(f"eps must be a number or a (position, velocity) pair, got {eps!r}")
            e_pos, e_vel = float(eps[0]), float(eps[1])
        for nm, v in (("eps (position)", e_pos), ("eps (velocity)", e_vel)):
            if not (math.isfinite(v) and 0.0 < v <= 0.1):
                raise ValueError(f"{nm}={v!r} is outside its valid range (0, 0.1]")
        return np.array([e_pos if k == "pos" else e_vel for k in self.kinds])


@dataclass(frozen=True)
class FloquetResult:
    """Floquet multipliers of the closed-loop gait (see the module docstring).

    Attributes:
        multipliers: (n,) complex, all eigenvalues of DP, by decreasing modulus.
        max_abs_nonneutral: spectral radius of the non-neutral block (< 1: stable orbit).
        nonneutral_multipliers: eigenvalues of the non-neutral block.
        neutral_multipliers: eigenvalues of the neutral block (~1 when the symmetry holds).
        neutral_coupling: max |∂(non-neutral)/∂(neutral)| (~0 when the symmetry holds).
        period_s: map period T (s); n_ticks: control ticks per period.
        eps: (position, velocity) finite-difference steps.
        coordinates: names of the reduced coordinates; neutral: (n,) bool mask.
        jacobian: (n, n) DP.
        orbit_residual: max |P(x*) - x*| over non-neutral coordinates (rad, m, rad/s, m/s).
        settle_residuals: the same return residual after each settling period.
        supervisor_active_frac, projection_active_frac: share of the map's ticks on
            which the supervisor / the projection changed the command.
        reduced: the groups used.
    """

    multipliers: np.ndarray
    max_abs_nonneutral: float
    nonneutral_multipliers: np.ndarray
    neutral_multipliers: np.ndarray
    neutral_coupling: float
    period_s: float
    n_ticks: int
    eps: tuple[float, float]
    coordinates: tuple[str, ...]
    neutral: np.ndarray
    jacobian: np.ndarray = field(repr=False)
    orbit_residual: float = math.nan
    settle_residuals: tuple[float, ...] = ()
    supervisor_active_frac: float = 0.0
    projection_active_frac: float = 0.0
    reduced: tuple[str, ...] = ()

    def summary(self) -> dict[str, Any]:
        """JSON-friendly scalars."""
        return {
            "max_abs_nonneutral": self.max_abs_nonneutral,
            "neutral_multipliers_abs": [float(abs(v)) for v in self.neutral_multipliers],
            "neutral_coupling": self.neutral_coupling,
            "orbit_residual": self.orbit_residual,
            "period_s": self.period_s,
            "eps": list(self.eps),
            "n_coordinates": len(self.coordinates),
            "supervisor_active_frac": self.supervisor_active_frac,
            "projection_active_frac": self.projection_active_frac,
            "reduced": "+".join(self.reduced),
        }


def floquet_multipliers(scene_params: SceneParams | None = None,
                        controller_factory: Callable[[], Controller] | None = None, *,
                        n_settle_cycles: int = 6, eps: float | tuple[float, float] = _DEFAULT_EPS,
                        reduced: str = "auto", spec: SnakeSpec | None = None, period_s: float | None = None,
                        period_map: RigPeriodMap | None = None) -> FloquetResult:
    """Floquet multipliers of the closed-loop gait by central differences on MuJoCo.

    Args:
        scene_params: the scene (straight pipe, open ground with ``walls=False``, ...).
        controller_factory: () -> a fresh controller (e.g. ``fixed_serpenoid``).
        n_settle_cycles: gait periods run before linearising, >= 1.
        eps: finite-difference step: scalar, or (position rad|m, velocity rad/s|m/s).
        reduced: reduced coordinates, see `parse_reduced` ("auto" = the non-neutral ones).
        spec: the robot (None = defaults).
        period_s: map period (s), None = the gait period 1 / f.
        period_map: reuse an already settled `RigPeriodMap` (then scene_params,
            controller_factory, n_settle_cycles, reduced, spec and period_s are its own).

    Returns:
        `FloquetResult`.
    """
    if period_map is None and (scene_params is None or controller_factory is None):
        raise SpecError("floquet_multipliers needs scene_params and controller_factory, or period_map=")
    pm = period_map or RigPeriodMap(scene_params, controller_factory, spec=spec, n_settle_cycles=n_settle_cycles,
                                    reduced=reduced, period_s=period_s)
    e = pm.eps_vector(eps)
    t0, s0, p0 = pm.ticks_run, pm.supervisor_ticks, pm.projection_ticks
    x1 = pm(pm.x_ref)
    nn = ~pm.neutral
    resid = float(np.max(np.abs((x1 - pm.x_ref)[nn]))) if nn.any() else 0.0
    J = finite_difference_jacobian(pm, pm.x_ref, e)
    fl = floquet_from_jacobian(J, pm.neutral)
    ticks = max(1, pm.ticks_run - t0)
    e_pos = float(e[pm.kinds.index("pos")]) if "pos" in pm.kinds else math.nan
    e_vel = float(e[pm.kinds.index("vel")]) if "vel" in pm.kinds else math.nan
    return FloquetResult(
        multipliers=fl["multipliers"], max_abs_nonneutral=fl["max_abs_nonneutral"],
        nonneutral_multipliers=fl["nonneutral"], neutral_multipliers=fl["neutral"],
        neutral_coupling=fl["neutral_coupling"], period_s=pm.period_s, n_ticks=pm.n_ticks,
        eps=(e_pos, e_vel), coordinates=pm.coordinates, neutral=pm.neutral.copy(), jacobian=J,
        orbit_residual=resid, settle_residuals=tuple(pm.settle_residuals),
        supervisor_active_frac=(pm.supervisor_ticks - s0) / ticks,
        projection_active_frac=(pm.projection_ticks - p0) / ticks, reduced=pm.groups,
    )


# ---------------------------------------------------------------------------------------
# incremental gain of the bounded residual
# ---------------------------------------------------------------------------------------
def _default_grid(s_grid: np.ndarray | None) -> np.ndarray:
    g = np.linspace(0.0, 1.0, 32) if s_grid is None else np.asarray(s_grid, dtype=float)
    if g.ndim != 1 or g.size < 2:
        raise ValueError(f"s_grid must be 1-D with at least 2 points, got shape {g.shape}")
    return g


def _sampling_matrix(s_grid: np.ndarray, joint_s: np.ndarray) -> np.ndarray:
    """(n_joints, S) matrix of `FieldSampler` (linear interpolation, rows sum to 1)."""
    fs = FieldSampler(s_grid, joint_s)
    return fs(np.eye(s_grid.size)).T


def _applied_amplitude_max(spec: SnakeSpec, bounds: Any) -> tuple[float, Any]:

    limits = SaturationLimits.from_spec(spec)
    # CorrectedGait clips a_target = A + clip(dA, +-max_delta_amp) into [0, max_amplitude_rad]
    # (= the saturation limit in the gait pipeline); amp_scale <= 1 only lowers it.
    return min(limits.limit_rad, spec.gait.amplitude_rad + bounds.amp_rad), limits


@dataclass(frozen=True)
class IncrementalGainBound:
    """Analytic per-tick Lipschitz bound of (ΔA(s), Δφ(s)) -> projected joint command.

    Attributes:
        gain: G (rad of command per rad of field, Euclidean norms): for two correction
            fields u, u' applied for one tick from the same controller and plant state,
            ||q_cmd(u) - q_cmd(u')||_2 <= G ||u - u'||_2, u = (ΔA on the grid, Δφ on the grid).
        per_joint: (n_joints,) c_i = max(1, A_max i): joint i's gain from its sampled
            (ΔA_i, Δφ_i) (amplitude path |sin| <= 1, phase path a_i i |cos| <= A_max i).
        a_max_rad: A_max, the largest applied amplitude.
        sampling_norm: ||S||_2 of the (n_joints, S) sampling matrix.
        product_bound: the cruder product ||S||_2 * max_i c_i >= gain.
        factors: Lipschitz constant of each stage (the bounded field itself, sampling,
            gait amplitude / phase path, sat, projection).
        large_signal_bound_rad: ||Δq_cmd||_2 over one tick can never exceed this, whatever
            Δu: the rate limits cap |Δa_i| <= 2 r_a dt and |Δψ_i| <= 2 r_φ dt.
    """

    gain: float
    per_joint: np.ndarray
    a_max_rad: float
    sampling_norm: float
    product_bound: float
    factors: dict[str, float]
    large_signal_bound_rad: float


def incremental_gain_bound(spec: SnakeSpec | None = None, *, s_grid: np.ndarray | None = None,
                           bounds: Any = None) -> IncrementalGainBound:
    """Analytic incremental-gain bound of the correction path, per control tick.

    The path (as in `GaitPipeline.step`): field u(s) -> joint samples S u (linear
    interpolation, rows of S are convex weights) -> `CorrectedGait` (clip of ΔA, Δφ:
    slope <= 1; a_target = A + ΔA_i clipped into [0, A_max]; rate limiters
    a_i += clip(a_target - a_i, ±r_a dt), ψ_i += clip(i (φ + Δφ_i) - ψ_i, ±r_φ dt): slope
    <= 1 in the target at a fixed state; x_i = a_i sin(Θ + ψ_i) + b_i: ∂x_i/∂a_i = sin,
    ∂x_i/∂Δφ_i = a_i i cos) -> sat (slope <= 1, `sat_derivative`) -> projection (Euclidean
    projection onto a convex set, with W = I: nonexpansive). Per joint the Jacobian row
    (sin θ_i, a_i i cos θ_i) has norm <= c_i = max(1, A_max i), hence
    ||Δq|| <= ||diag(c) S||_2 ||Δu||. The bounded field u = bound * tanh(z) is the input
    here; the operator's own Lipschitz constant (tanh included) multiplies G (see
    `operator_lipschitz_estimate`). Δk does not enter Eq. 3 (it only moves the torque
    box of the projection) and is not part of u here.

    Args:
        spec: the robot (None = defaults).
        s_grid: (S,) body grid of the field (None = 32 equispaced points, the operator's).
        bounds: `CorrectionBounds` (None = the `CorrectionBounds` defaults).

    Returns:
        `IncrementalGainBound`.
    """

    sp = spec or SnakeSpec()
    b = CorrectionBounds() if bounds is None else bounds
    g = _default_grid(s_grid)
    S = _sampling_matrix(g, np.asarray(sp.joint_s))
    a_max, _ = _applied_amplitude_max(sp, b)
    i = np.arange(sp.n_joints, dtype=float)
    c = np.maximum(1.0, a_max * i)
    gain = float(np.linalg.norm(c[:, None] * S, 2))
    s_norm = float(np.linalg.norm(S, 2))
    dt = sp.control_period_s
    large = float(np.sqrt(np.sum((2 * b.amp_rate_rad_s * dt + a_max * 2 * b.phase_rate_rad_s * dt) ** 2
                                 * np.ones(sp.n_joints))))
    factors = {"bounded_field": 1.0, "sampling": s_norm, "gait_amplitude_path": 1.0,
               "gait_phase_path": float(a_max * i.max()), "sat": 1.0, "projection": 1.0}
    return IncrementalGainBound(gain=gain, per_joint=c, a_max_rad=a_max, sampling_norm=s_norm,
                                product_bound=s_norm * float(c.max()), factors=factors,
                                large_signal_bound_rad=large)


@dataclass(frozen=True)
class EmpiricalGain:
    """Measured incremental gain through the real CorrectedGait + CommandProjector.

    Attributes:
        max_ratio: largest ||Δq_cmd||_2 / ||Δu||_2 over all sampled pairs.
        max_local_gain: largest local Jacobian norm σ_1 (central differences).
        ratios: (n_pairs,) every measured ratio.
        bound: the analytic `IncrementalGainBound.gain` for the same settings.
        n_pairs: number of pairs.
    """

    max_ratio: float
    max_local_gain: float
    ratios: np.ndarray
    bound: float
    n_pairs: int


def empirical_incremental_gain(spec: SnakeSpec | None = None, *, s_grid: np.ndarray | None = None,
                               bounds: Any = None, n_states: int = 12, n_random: int = 8, n_warm_ticks: int = 40,
                               delta: float = 1e-6, adversarial: bool = True, seed: int = 0) -> EmpiricalGain:
    """Largest measured ratio of command to correction differences, one tick at a time.

    For each of ``n_states`` states: a random smooth base correction field u0(s) (ΔA,
    Δφ, within the correction bounds) is applied, the `CorrectedGait` is started in the
    steady state of u0 (a_i and ψ_i at their targets) at a random base phase, and the
    base sequence (u0 drifting slowly, within the rate limits) runs ``n_warm_ticks``
    ticks through the gait and a box-only `CommandProjector` (plant tracking the
    command: q = previous command, qd = the gait's feed-forward rate). There the two
    sequences fork: one more tick with u0 + δ v and with u0, for ``n_random`` random unit
    directions v and the top right-singular vector of the local Jacobian (by central
    differences), and ratio = ||Δq_cmd|| / ||δ v||. With ``adversarial`` an extra state
    per call puts every joint at its largest phase gain (a_i = A_max, cos θ_i = ±1),
    where the bound is nearly attained.

    Args:
        spec: the robot. s_grid: (S,) field grid (None = 32 points). bounds: `CorrectionBounds`.
        n_states: random states, >= 1. n_random: random directions per state, >= 0.
        n_warm_ticks: ticks of the base sequence before the fork, >= 0.
        delta: size of the correction difference (rad), in (0, 1e-2]: small enough that
            the rate limiters stay in their linear range.
        adversarial: add the adversarial state.
        seed: random seed.

    Returns:
        `EmpiricalGain`.
    """

    if not (isinstance(n_states, int) and n_states >= 1):
        raise ValueError(f"n_states={n_states!r} must be an integer >= 1")
    if not (isinstance(n_random, int) and n_random >= 0):
        raise ValueError(f"n_random={n_random!r} must be an integer >= 0")
    if not (isinstance(n_warm_ticks, int) and n_warm_ticks >= 0):
        raise ValueError(f"n_warm_ticks={n_warm_ticks!r} must be an integer >= 0")
    if not (math.isfinite(delta) and 0.0 < delta <= 1e-2):
        raise ValueError(f"delta={delta!r} is outside its valid range (0, 0.01]")
    sp = spec or SnakeSpec()
    b = CorrectionBounds() if bounds is None else bounds
    grid = _default_grid(s_grid)
    S = _sampling_matrix(grid, np.asarray(sp.joint_s))
    ns, nj = grid.size, sp.n_joints
    dt = sp.control_period_s
    rng = np.random.default_rng(seed)
    params = SerpenoidParams.from_spec(sp)
    a_max, limits = _applied_amplitude_max(sp, b)
    imp = ImpedanceMap(sp)
    k, c = imp.gains(np.zeros(nj), None)
    i = np.arange(nj, dtype=float)
    bound = incremental_gain_bound(sp, s_grid=grid, bounds=b).gain
    Spinv = np.linalg.pinv(S)

    def new_gait() -> CorrectedGait:
        return CorrectedGait(sp, params, bounds=b, limits=limits)

    def smooth_field(scale: float) -> np.ndarray:
        knots = rng.uniform(-1.0, 1.0, 5)
        return scale * np.interp(grid, np.linspace(0, 1, 5), knots)

    def tick(gait: CorrectedGait, proj: CommandProjector, u: np.ndarray, q_prev: np.ndarray,
             qd: np.ndarray) -> np.ndarray:
        da, dp = S @ u[:ns], S @ u[ns:]
        q_star = gait.step(dt, da, dp)
        return proj.project(q_des=q_star, q=q_prev, qd=qd, q_prev=q_prev, stiffness=k, damping=c,
                            w_est=None).q_cmd

    states = []
    for _ in range(n_states):
        states.append(("random", np.concatenate([smooth_field(0.8 * b.amp_rad), smooth_field(0.8 * b.phase_rad)]),
                       float(rng.uniform(0, 2 * math.pi))))
    if adversarial:
        # every joint at a_i = A_max and theta_i = 0 (mod 2 pi): psi_i = i (phi + dphi_i) = -Theta + 2 pi m_i
        theta0 = 0.0
        dphi = np.zeros(nj)
        for j in range(1, nj):
            cands = (2 * math.pi * np.arange(-10, 11) - theta0) / j - params.phase_lag_rad
            cands = cands[np.abs(cands) <= 0.95 * b.phase_rad]
            dphi[j] = cands[np.argmin(np.abs(cands))] if cands.size else 0.0
        da = np.full(nj, a_max - params.amplitude_rad - 1e-3)
        states.append(("adversarial", np.concatenate([Spinv @ da, Spinv @ dphi]), theta0))

    ratios, local = [], []
    for kind, u0, theta0 in states:
        gait = new_gait()
        gait.reset(phase0_rad=theta0)
        da0 = np.clip(S @ u0[:ns], -b.amp_rad, b.amp_rad)
        dp0 = np.clip(S @ u0[ns:], -b.phase_rad, b.phase_rad)
        gait.set_wave(amp=np.clip(params.amplitude_rad + da0, 0.0, gait.max_amplitude_rad),
                      psi=i * (params.phase_lag_rad + dp0))
        proj = CommandProjector(sp)
        q_prev = gait.q_star.copy()
        qd = np.zeros(nj)
        u = u0.copy()
        n_warm = 0 if kind == "adversarial" else n_warm_ticks
        drift = np.concatenate([smooth_field(0.05 * b.amp_rate_rad_s * dt),
                                smooth_field(0.05 * b.phase_rate_rad_s * dt / max(nj - 1, 1))])
        for _ in range(n_warm):
            u = u + drift
            q_new = tick(gait, proj, u, q_prev, qd)
            qd = (q_new - q_prev) / dt
            q_prev = q_new
        if kind == "adversarial":
            # step back one tick of base phase so the forked tick lands on theta = 0
            gait.set_wave(base_phase=gait.base_phase - params.omega_rad_s * dt)

        def f(uu: np.ndarray) -> np.ndarray:
            saved = gait.get_state()
            out = tick(gait, CommandProjector(sp), uu, q_prev, qd)
            gait.set_state(saved)
            return out

        q0 = f(u)
        J = np.column_stack([(f(u + delta * e) - f(u - delta * e)) / (2 * delta) for e in np.eye(2 * ns)])
        _, sv, vt = np.linalg.svd(J)
        local.append(float(sv[0]))
        dirs = [vt[0]] + [v / np.linalg.norm(v) for v in rng.normal(size=(n_random, 2 * ns))]
        for v in dirs:
            ratios.append(float(np.linalg.norm(f(u + delta * v) - q0) / delta))
    r = np.asarray(ratios)
    return EmpiricalGain(max_ratio=float(r.max()), max_local_gain=float(max(local)), ratios=r, bound=bound,
                         n_pairs=int(r.size))


# ---------------------------------------------------------------------------------------
# the operator's own Lipschitz constant
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LipschitzEstimate:
    """Power-iteration estimate of a module's local Lipschitz constant.

    Attributes:
        max_gain: largest σ_1 of the input-output Jacobian over the samples (a lower bound
            of the global Lipschitz constant, in output units per input unit, Euclidean).
        per_sample: (B,) σ_1 at each sample.
        n_iter: power iterations run.
    """

    max_gain: float
    per_sample: np.ndarray
    n_iter: int


def operator_lipschitz_estimate(model: Any, x_samples: Any, *, n_iter: int = 30, seed: int = 0,
                                tol: float = 1e-6) -> LipschitzEstimate:
    """Largest singular value of ∂model(x)/∂x at each sample, by power iteration on JᵀJ.

    Works for any torch module mapping (B, C, S, T) -> (B, 3, S) (any shapes, in fact):
    each sample is processed alone (batch 1), with Jacobian-vector products (forward
    mode, ``torch.func.jvp``) and vector-Jacobian products (``torch.func.vjp``); the
    module is put in eval mode for the estimate and restored afterwards.

    Args:
        model: a torch.nn.Module (or any callable on tensors).
        x_samples: (B, ...) tensor or array of inputs.
        n_iter: maximum power iterations, >= 1.
        seed: seeds the start vectors.
        tol: stop when σ changes by less than this relative amount.

    Returns:
        `LipschitzEstimate`.
    """
    import torch
    from torch.func import jvp, vjp

    if not (isinstance(n_iter, int) and n_iter >= 1):
        raise ValueError(f"n_iter={n_iter!r} must be an integer >= 1")
    x = torch.as_tensor(np.asarray(x_samples) if not isinstance(x_samples, torch.Tensor) else x_samples)
    if x.ndim < 1 or x.shape[0] < 1:
        raise ValueError(f"x_samples must be (B, ...) with B >= 1, got shape {tuple(x.shape)}")
    x = x.to(torch.get_default_dtype()) if not x.is_floating_point() else x
    was_training = getattr(model, "training", False)
    if hasattr(model, "eval"):
        model.eval()
    gen = torch.Generator().manual_seed(seed)
    sig = []
    try:
        for b in range(x.shape[0]):
            xb = x[b:b + 1].detach()

            def f(z: torch.Tensor) -> torch.Tensor:
                return model(z)

            v = torch.randn(xb.shape, generator=gen, dtype=xb.dtype)
            v = v / v.norm()
            s_prev = 0.0
            s = 0.0
            _, pullback = vjp(f, xb)
            for _ in range(n_iter):
                _, jv = jvp(f, (xb,), (v,))
                s = float(jv.detach().norm())
                if s == 0.0:
                    break
                (w,) = pullback(jv)
                v = w / w.norm()
                if abs(s - s_prev) <= tol * max(s, 1e-30):
                    break
                s_prev = s
            sig.append(s)
    finally:
        if was_training and hasattr(model, "train"):
            model.train()
    ps = np.asarray(sig, dtype=float)
    return LipschitzEstimate(max_gain=float(ps.max()), per_sample=ps, n_iter=n_iter)
