"""Floquet multipliers of the closed-loop gait: the rig's period map by central differences.

See `snakeop.analysis.stability` for the method; this module holds the period map
(`RigPeriodMap`, rewound through the rig's and the controller's state APIs) and
`floquet_multipliers`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import mujoco
import numpy as np

from snakeop.core.contract import Controller, SceneInfo
from snakeop.core.errors import SpecError
from snakeop.core.spec import SnakeSpec
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene

__all__ = ["REDUCED_GROUPS", "parse_reduced", "finite_difference_jacobian", "floquet_from_jacobian",
           "RigPeriodMap", "FloquetResult", "floquet_multipliers"]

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


