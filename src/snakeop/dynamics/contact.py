"""Smooth contact and friction models for optimisation, in numpy and CasADi.

Each formula is written once over a small backend (`numpy` or `casadi`), picked from the
inputs' types, so the numpy path (batched over leading axes) and the CasADi path (SX/MX,
differentiable) are the same maths.

* `wall_sdf`: signed distance (m) of capsule sample points to the passage walls, from
  the privileged geometry `Scene.walls` (M, 5) = (cx, cy, heading, half_len, half_thick)
  boxes: a smoothed 2-D box SDF per wall, blended over walls by a softmax-weighted mean
  (exact where one wall is nearest or several tie; the error is ≤ 0.37·blend_m
  otherwise). Positive = clear of the wall, minus the capsule radius.
* `wall_force`: softplus spring + gated damping on the penetration, smoothly clamped
  non-negative, along the wall normal; plus smooth Coulomb friction with the liner's μ.
* `ground_friction`: smooth anisotropic Coulomb friction in the link frame with
  μ_t = μ/anisotropy along the link and μ_n = μ across it (as the rig's floor pairs set
  them): the "componentwise" law F = −N (μ_t v_t t̂ + μ_n v_n n̂)/sqrt(|v|² + ε²), or the
  default "elliptic" (maximum-dissipation) law, which is what MuJoCo's elliptic cone does
  for oblique slip.
* `snake_contact_tau`: all of it as a generalised force on the snake's coordinates.
* `contact_effective_mass`: the mass MuJoCo's soft contact scales its spring/damper by.
* `identify_wall_contact`: fit the wall spring/damper to MuJoCo's soft contact.

Units: m, m/s, N, N s/m, N/m, rad. Forces are world-frame forces ON the snake.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import casadi as ca
import numpy as np

from snakeop.dynamics import casadi_dynamics as cd
from snakeop.core.config import known_kwargs
from snakeop.core.errors import check_range
from snakeop.core.spec import SnakeSpec

__all__ = [
    "GRAVITY_M_S2",
    "WallContactParams",
    "WallContactFit",
    "softplus",
    "wall_sdf",
    "wall_force",
    "ground_friction",
    "FRICTION_LAWS",
    "select_walls",
    "snake_contact_tau",
    "identify_wall_contact",
    "contact_effective_mass",
]

GRAVITY_M_S2 = 9.81  # (m/s²), as MuJoCo's default
_CASADI = (ca.SX, ca.MX, ca.DM)


@dataclass(frozen=True)
class WallContactParams:
    """Smooth wall contact law (see `wall_force`).

    Attributes:
        stiffness_n_per_m: spring rate k on the penetration δ (N/m).
        damping_ns_per_m: damping c on the penetration rate δ̇ (N s/m).
        smoothing_m: softplus width of the penetration, and of the gate on damping (m).
        force_smoothing_n: softplus width of the final non-negativity clamp (N).
        blend_m: softmax length of the blend over walls in `wall_sdf` (m).
        corner_m: rounding length of the box SDF (m).
        slip_eps_m_s: regularising speed ε of the wall friction (m/s).

    The defaults are MuJoCo's contact for one link pressed alone (solref 10 ms, critically
    damped; see `identify_wall_contact`), rounded.
    """

    stiffness_n_per_m: float = 3000.0
    damping_ns_per_m: float = 60.0
    smoothing_m: float = 2e-4
    force_smoothing_n: float = 0.02
    blend_m: float = 3e-4
    corner_m: float = 1e-4
    slip_eps_m_s: float = 5e-3

    def __post_init__(self) -> None:
        check_range("stiffness_n_per_m", self.stiffness_n_per_m, 0.0, 1e8, lo_open=True)
        if not (isinstance(self.damping_ns_per_m, (int, float)) and 0.0 <= self.damping_ns_per_m <= 1e6):
            raise ValueError(f"damping_ns_per_m={self.damping_ns_per_m!r} is outside its valid range [0, 1e6]")
        check_range("smoothing_m", self.smoothing_m, 0.0, 0.1, lo_open=True)
        check_range("force_smoothing_n", self.force_smoothing_n, 0.0, 100.0, lo_open=True)
        check_range("blend_m", self.blend_m, 0.0, 0.1, lo_open=True)
        check_range("corner_m", self.corner_m, 0.0, 0.1, lo_open=True)
        check_range("slip_eps_m_s", self.slip_eps_m_s, 0.0, 10.0, lo_open=True)

    @classmethod
    def from_dict(cls, d: dict[str, float]) -> "WallContactParams":
        """Build from a mapping; unknown keys are errors (SpecError)."""
        return cls(**known_kwargs(cls, d))


# ---------------------------------------------------------------------------------
# backend
# ---------------------------------------------------------------------------------


class _Np:
    cas = False
    sqrt, exp, log1p, tanh, fabs, fmax = np.sqrt, np.exp, np.log1p, np.tanh, np.abs, np.maximum
    cos, sin = np.cos, np.sin

    @staticmethod
    def wsum(x):  # reduce over the wall axis
        return np.sum(x, axis=-1)

    @staticmethod
    def wmin(x):
        return np.min(x, axis=-1, keepdims=True)


class _Ca:
    cas = True
    sqrt, exp, log1p, tanh, fabs, fmax = ca.sqrt, ca.exp, ca.log1p, ca.tanh, ca.fabs, ca.fmax
    cos, sin = ca.cos, ca.sin

    @staticmethod
    def wsum(x):
        return ca.sum1(x)

    @staticmethod
    def wmin(x):
        return ca.mmin(x)


def _be(*xs: Any):
    return _Ca if any(isinstance(x, _CASADI) for x in xs) else _Np


def softplus(x, width: float):
    """Smooth max(x, 0): width·log(1 + exp(x/width)), overflow-free; same units as x."""
    xp = _be(x)
    return xp.fmax(x, 0.0) + width * xp.log1p(xp.exp(-xp.fabs(x) / width))


def _sigmoid(x, width: float):
    xp = _be(x)
    return 0.5 * (1.0 + xp.tanh(0.5 * x / width))


def _relu_s(x, s, xp):
    return 0.5 * (x + xp.sqrt(x * x + s * s))


# ---------------------------------------------------------------------------------
# geometry
# ---------------------------------------------------------------------------------


def _box_sdf(px, py, walls, s, xp):
    """Smoothed SDF and outward unit normal of every wall box at one point / batch.

    numpy: px, py (..., 1) against walls (M, 5) -> (..., M); casadi: scalars -> (M, 1).
    """
    if xp.cas:
        W = walls if isinstance(walls, (ca.SX, ca.MX)) else ca.DM(walls)
        cx, cy, hd, hl, ht = (W[:, i] for i in range(5))
    else:
        cx, cy, hd, hl, ht = (walls[:, i] for i in range(5))
    c, sn = xp.cos(hd), xp.sin(hd)
    dx, dy = px - cx, py - cy
    u = c * dx + sn * dy
    w = -sn * dx + c * dy
    au, aw = xp.sqrt(u * u + s * s), xp.sqrt(w * w + s * s)
    qx, qy = au - hl, aw - ht
    rx, ry = _relu_s(qx, s, xp), _relu_s(qy, s, xp)
    outside = xp.sqrt(rx * rx + ry * ry)
    mx = 0.5 * (qx + qy + xp.sqrt((qx - qy) * (qx - qy) + s * s))
    d = outside - _relu_s(-mx, s, xp)
    # outward normal: towards the nearest face/corner, in the box frame, then world
    gu, gw = (u / au) * rx, (w / aw) * ry
    gn = xp.sqrt(gu * gu + gw * gw + 1e-30)
    gu, gw = gu / gn, gw / gn
    return d, c * gu - sn * gw, sn * gu + c * gw


def _blend(d_i, nx_i, ny_i, blend_m, xp):
    """Softmax-weighted mean over walls of the distances and normals (normal renormalised).

    The shift by the minimum only guards exp against overflow: the weights do not depend on it.
    """
    e = xp.exp(-(d_i - xp.wmin(d_i)) / blend_m)
    z = xp.wsum(e)
    d, nx, ny = xp.wsum(e * d_i) / z, xp.wsum(e * nx_i) / z, xp.wsum(e * ny_i) / z
    nn = xp.sqrt(nx * nx + ny * ny + 1e-30)
    return d, nx / nn, ny / nn


def wall_sdf(points, walls, *, radius: float, blend_m: float = 3e-4, corner_m: float = 1e-4):
    """Signed distance of capsule-axis points to the nearest wall, and the wall normal.

    Args:
        points: world points (m): numpy (..., 2), or casadi (P, 2) / (2,) / (1, 2).
        walls: (M, 5) boxes (cx m, cy m, heading rad, half_len m, half_thick m), e.g.
            `Scene.walls`; numpy, or casadi (a symbolic parameter is fine).
        radius: capsule radius (m), subtracted: the result is the surface clearance.
        blend_m: softmax length of the blend over walls (m).
        corner_m: rounding of each box SDF (m).

    Returns:
        ``(d, n)``: d clearance (m; < 0 = penetration), numpy (...,) or casadi (P, 1);
        n unit normal pointing from the wall towards the point, numpy (..., 2) or casadi
        (P, 2). n is the blend of the walls' normals (not the exact gradient of d; equal to
        it where one wall is nearest).
    """
    check_range("blend_m", blend_m, 0.0, 0.1, lo_open=True)
    check_range("corner_m", corner_m, 0.0, 0.1, lo_open=True)
    xp = _be(points, walls)
    if not xp.cas:
        walls = np.asarray(walls, dtype=float).reshape(-1, 5)
        if walls.shape[0] == 0:
            raise ValueError("walls is empty: a wall SDF needs at least one wall box")
        P = np.asarray(points, dtype=float)
        if P.shape[-1:] != (2,):
            raise ValueError(f"points must have last axis of length 2, got shape {P.shape}")
        d, nx, ny = _blend(*_box_sdf(P[..., 0:1], P[..., 1:2], walls, corner_m, xp), blend_m, xp)
        return d - radius, np.stack([nx, ny], axis=-1)
    if not isinstance(walls, (ca.SX, ca.MX)):
        walls = np.asarray(walls, dtype=float).reshape(-1, 5)
    if walls.shape[0] == 0 or walls.shape[1] != 5:
        raise ValueError(f"walls must be (M, 5) with M >= 1, got shape {walls.shape}")
    pts = _as_ca(points)
    if pts.shape == (2, 1):
        pts = pts.T
    if pts.shape[1] != 2:
        raise ValueError(f"points must be (P, 2), got shape {pts.shape}")
    ds, ns = [], []
    for i in range(pts.shape[0]):
        d, nx, ny = _blend(*_box_sdf(pts[i, 0], pts[i, 1], walls, corner_m, xp), blend_m, xp)
        ds.append(d - radius)
        ns.append(ca.horzcat(nx, ny))
    return ca.vertcat(*ds), ca.vertcat(*ns)


def select_walls(walls: np.ndarray, points: np.ndarray, *, margin_m: float) -> np.ndarray:
    """The walls whose box lies within ``margin_m`` of any of ``points`` (numpy).

    Use it to keep a CasADi problem small: the blend over walls is O(P·M).

    Args:
        walls: (M, 5) boxes; points: (P, 2) world points (m); margin_m: distance (m).

    Returns:
        (K, 5) the selected boxes (K ≥ 1 when walls is non-empty: the nearest is kept).
    """
    check_range("margin_m", margin_m, 0.0, 100.0, lo_open=True)
    walls = np.asarray(walls, dtype=float).reshape(-1, 5)
    P = np.asarray(points, dtype=float).reshape(-1, 2)
    if walls.shape[0] == 0:
        return walls
    d_i, _, _ = _box_sdf(P[:, 0:1], P[:, 1:2], walls, 1e-9, _Np)  # (P, M)
    dmin = d_i.min(axis=0)
    keep = dmin <= margin_m
    keep[np.argmin(dmin)] = True
    return walls[keep]


# ---------------------------------------------------------------------------------
# forces
# ---------------------------------------------------------------------------------


def _as_ca(x):
    """A casadi matrix of x (numpy 1-D arrays become columns)."""
    if isinstance(x, _CASADI):
        return x
    a = np.asarray(x, dtype=float)
    return ca.DM(a.reshape(-1, 1) if a.ndim <= 1 else a)


def _cols(x, xp):
    if xp.cas:
        x = _as_ca(x)
        if x.shape == (2, 1):
            x = x.T
        return x[:, 0], x[:, 1]
    x = np.asarray(x, dtype=float)
    return x[..., 0], x[..., 1]


def _stack2(a, b, xp):
    return ca.horzcat(a, b) if xp.cas else np.stack(np.broadcast_arrays(a, b), axis=-1)


def wall_force(points, velocities, walls, *, radius: float, mu_wall: float,
               params: WallContactParams = WallContactParams()):
    """Smooth wall reaction (normal spring/damper + liner friction) on capsule points.

    With clearance d and normal n from `wall_sdf`, penetration δ = −d (m) and its rate
    δ̇ = −v·n (m/s), the normal force is

        F_n = σ(δ/s) · sp_f( k·sp_s(δ) + c·δ̇·σ(δ/s) ),   sp_w(x) = w·log(1 + e^{x/w}),

    (s = smoothing_m, f = force_smoothing_n, σ the logistic), and the liner friction
    −μ_wall F_n v_t/sqrt(v_t² + ε²) acts along the wall tangent t = (−n_y, n_x).

    Args:
        points: capsule-axis points (m): numpy (..., 2) or casadi (P, 2).
        velocities: their world velocities (m/s), same shape.
        walls: (M, 5) wall boxes (see `wall_sdf`).
        radius: capsule radius (m).
        mu_wall: the liner's friction coefficient (> 0).
        params: the contact law.

    Returns:
        ``(force, normal_force, clearance)``: world force on the snake (N) numpy (..., 2) /
        casadi (P, 2); F_n ≥ 0 (N) and d (m), numpy (...,) / casadi (P, 1).
    """
    check_range("radius", radius, 0.0, 1.0, lo_open=True)
    check_range("mu_wall", mu_wall, 0.0, 5.0, lo_open=True)
    xp = _be(points, velocities, walls)
    d, n = wall_sdf(points, walls, radius=radius, blend_m=params.blend_m, corner_m=params.corner_m)
    nx, ny = _cols(n, xp)
    vx, vy = _cols(velocities, xp)
    if xp.cas:
        d = d[:, 0]
    pen = -d
    pen_rate = -(vx * nx + vy * ny)
    s = params.smoothing_m
    gate = _sigmoid(pen, s)
    raw = params.stiffness_n_per_m * softplus(pen, s) + params.damping_ns_per_m * pen_rate * gate
    # the gate also removes the clamp's offset (f·log 2 at raw = 0) away from contact
    fn = gate * softplus(raw, params.force_smoothing_n)
    vt = -vx * ny + vy * nx  # along t = (−n_y, n_x)
    ft = -mu_wall * fn * vt / xp.sqrt(vt * vt + params.slip_eps_m_s ** 2)
    fx = fn * nx - ft * ny
    fy = fn * ny + ft * nx
    return _stack2(fx, fy, xp), fn, d


FRICTION_LAWS = ("elliptic", "componentwise")


def ground_friction(velocities, heading, normal_force, *, mu: float, anisotropy: float,
                    eps_m_s: float = 5e-3, law: str = "elliptic"):
    """Smooth anisotropic Coulomb friction of the floor on body points.

    In the link frame (t̂ = (cos θ, sin θ) along the link, n̂ = (−sin θ, cos θ) across it),
    with μ_t = μ/anisotropy, μ_n = μ (the rig's floor-pair ``friction[0]``, ``friction[1]``):

    * ``"componentwise"``: F = −N (μ_t v_t t̂ + μ_n v_n n̂) / sqrt(v_t² + v_n² + ε²);
    * ``"elliptic"`` (default): F = −N (μ_t² v_t t̂ + μ_n² v_n n̂) / sqrt(μ_t² v_t² + μ_n² v_n² + μ_n² ε²),
      the maximum-dissipation force on the friction ellipse, which is what MuJoCo's
      elliptic cone tends to for |v| ≫ ε (checked in tests; componentwise is off by up
      to ~30 % in MuJoCo for oblique slip).

    Both give exactly μ_t N (μ_n N) for a slip along t̂ (n̂) with |v| ≫ ε.

    Args:
        velocities: point velocities (m/s): numpy (..., 2) or casadi (P, 2).
        heading: link heading θ of each point (rad): numpy (...,) or casadi (P, 1).
        normal_force: N per point (N), broadcastable to heading.
        mu: the floor liner's friction coefficient (across the body).
        anisotropy: across ÷ along (≥ 1), `SnakeSpec.friction_anisotropy`.
        eps_m_s: regularising speed ε (m/s).
        law: one of ``FRICTION_LAWS``.

    Returns:
        World friction forces on the points (N): numpy (..., 2) or casadi (P, 2).
    """
    check_range("mu", mu, 0.0, 5.0, lo_open=True)
    check_range("eps_m_s", eps_m_s, 0.0, 10.0, lo_open=True)
    if not (isinstance(anisotropy, (int, float)) and 1.0 <= anisotropy <= 50.0):
        raise ValueError(f"anisotropy={anisotropy!r} is outside its valid range [1, 50]")
    if law not in FRICTION_LAWS:
        raise ValueError(f"law={law!r} is not one of {FRICTION_LAWS}")
    xp = _be(velocities, heading, normal_force)
    vx, vy = _cols(velocities, xp)
    if xp.cas:
        heading = _as_ca(heading)
        if not isinstance(normal_force, (int, float)):
            normal_force = _as_ca(normal_force)
    c, s = xp.cos(heading), xp.sin(heading)
    vt = c * vx + s * vy
    vn = -s * vx + c * vy
    mt, mn = mu / anisotropy, mu
    if law == "componentwise":
        k = -normal_force / xp.sqrt(vt * vt + vn * vn + eps_m_s ** 2)
        ft, fn = k * mt * vt, k * mn * vn
    else:
        k = -normal_force / xp.sqrt((mt * vt) ** 2 + (mn * vn) ** 2 + (mn * eps_m_s) ** 2)
        ft, fn = k * mt * mt * vt, k * mn * mn * vn
    return _stack2(c * ft - s * fn, s * ft + c * fn, xp)


def snake_contact_tau(q, v, spec: SnakeSpec | None = None, *, mu_floor: float, walls=None,
                      mu_wall: float | None = None, wall_params: WallContactParams = WallContactParams(),
                      per_link: int = 2, eps_m_s: float = 5e-3, law: str = "elliptic"):
    """Generalised contact force on the snake: floor friction (+ walls when given).

    The floor carries each link's weight m g, shared equally by ``per_link`` points on its
    capsule axis (per_link = 2: the segment ends, as MuJoCo's capsule–plane contacts); the
    wall force acts at the same points.

    Args:
        q, v: (nq,), (nv,) state (casadi, or 1-D numpy).
        spec: the robot.
        mu_floor: floor friction μ (across the body).
        walls: (M, 5) wall boxes or None (open floor).
        mu_wall: liner friction at the walls (default mu_floor).
        wall_params: wall contact law.
        per_link: contact points per link.
        eps_m_s: floor friction regularisation (m/s).
        law: floor friction law (see `ground_friction`).

    Returns:
        τ_contact: (nv,) to add on the right of M a + b = τ_act + τ_contact; casadi
        column or numpy (nv,).
    """
    spec = spec or SnakeSpec()
    pts = cd.capsule_points(spec, per_link=per_link)
    P, V = cd.point_states(q, v, pts, spec)
    _, _, ths = cd.link_frames(q, None, spec)
    cas = isinstance(P, _CASADI)
    heading = [ths[k] for k, _, _ in pts]
    heading = ca.vertcat(*heading) if cas else np.stack(np.broadcast_arrays(*heading), axis=-1)
    N = spec.link_mass_kg * GRAVITY_M_S2 / per_link
    F = ground_friction(V, heading, N, mu=mu_floor, anisotropy=spec.friction_anisotropy, eps_m_s=eps_m_s,
                        law=law)
    if walls is not None:
        Fw, _, _ = wall_force(P, V, walls, radius=spec.radius_m, mu_wall=mu_wall or mu_floor, params=wall_params)
        F = F + Fw
    return cd.generalized_force(q, pts, F, spec)


def contact_effective_mass(q, point: tuple[int, float, float], direction, spec: SnakeSpec | None = None) -> float:
    """Effective mass 1/(dᵀ J M⁻¹ Jᵀ d) of the snake at a body point along a world direction.

    MuJoCo's soft contact is a spring-damper scaled by this mass (k ∝ m_eff, c ∝ m_eff; see
    `identify_wall_contact`), so it converts a fitted single-link law to a point on the snake.

    Args:
        q: (nq,) numpy positions.
        point: (link, px m, py m) in the link's frame.
        direction: (2,) world direction (normalised here).
        spec: the robot.

    Returns:
        m_eff (kg).
    """
    spec = spec or SnakeSpec()
    dvec = np.asarray(direction, dtype=float).reshape(2)
    nrm = float(np.linalg.norm(dvec))
    if not nrm > 0:
        raise ValueError(f"direction must be a non-zero 2-vector, got {direction!r}")
    jt = cd.generalized_force(np.asarray(q, dtype=float), (point,), (dvec / nrm)[None, :], spec)
    M = cd.mass_matrix(np.asarray(q, dtype=float), spec)
    return float(1.0 / (jt @ np.linalg.solve(M, jt)))


# ---------------------------------------------------------------------------------
# identification against MuJoCo
# ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class WallContactFit:
    """Result of `identify_wall_contact`.

    Attributes:
        stiffness_n_per_m, damping_ns_per_m: least-squares fit of F = k δ + c δ̇ (δ > 0).
        rms_residual_n: RMS fit residual (N); max_force_n: largest measured force (N).
        n_samples: samples used.
        params: `WallContactParams` with the fitted k and c (other fields default).
    """

    stiffness_n_per_m: float
    damping_ns_per_m: float
    rms_residual_n: float
    max_force_n: float
    n_samples: int
    params: WallContactParams


def _press_model(spec: SnakeSpec, mass_kg: float, friction: float):
    import mujoco

    r, ell = spec.radius_m, spec.link_length_m
    ixx, iyy, izz = spec.link_inertia_kgm2
    tc, dr = spec.contact_timeconst_s, spec.contact_dampratio
    xml = f"""
<mujoco>
  <option timestep="{spec.physics_dt_s}" gravity="0 0 0" cone="elliptic"/>
  <worldbody>
    <geom name="wall" type="box" pos="0 {-0.01} 0" size="0.5 0.01 0.05" friction="{friction} 0.005 0.0001"
          priority="1" solref="{tc} {dr}"/>
    <body name="link" pos="0 0 0">
      <joint name="press" type="slide" axis="0 1 0"/>
      <inertial pos="0 0 0" mass="{mass_kg}" diaginertia="{ixx} {iyy} {izz}"/>
      <geom name="capsule" type="capsule" fromto="{-0.5 * ell} 0 0 {0.5 * ell} 0 0" size="{r}"
            friction="0.1 0.005 0.0001" solref="{tc} {dr}"/>
    </body>
  </worldbody>
</mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    return m, mujoco.MjData(m)


def identify_wall_contact(spec: SnakeSpec | None = None, *, speeds_m_s: Sequence[float] = (0.01, 0.03, 0.1),
                          max_depth_m: float = 0.003, mass_kg: float | None = None,
                          friction: float = 0.45, n_depths: int = 30) -> WallContactFit:
    """Fit the wall spring/damper to MuJoCo's soft contact, pressing a capsule into a wall.

    A link capsule (radius, length, mass of ``spec``; its axis parallel to the wall face)
    is moved into a box wall along the face normal at each prescribed speed; at each
    penetration depth in (0, max_depth_m] the state (depth, speed) is set and `mj_forward`
    gives the contact force (the constraint force on the sliding coordinate). MuJoCo's
    contact (solref = the spec's time constant and damping ratio, default solimp) is a
    spring-damper scaled by the effective mass: k_eff ∝ mass, so pass the effective mass
    the snake's links see at a wall (default: one link's mass).

    Args:
        spec: the robot (its contact time constant, damping ratio, link geometry).
        speeds_m_s: penetration speeds (m/s, > 0); at least two distinct to separate k and c.
        max_depth_m: largest penetration (m).
        mass_kg: moving mass (kg), default ``spec.link_mass_kg``.
        friction: wall friction (does not enter the normal force).
        n_depths: depth samples per speed.

    Returns:
        The `WallContactFit`.
    """
    import mujoco

    spec = spec or SnakeSpec()
    speeds = [float(s) for s in speeds_m_s]
    if len(set(speeds)) < 2 or any(not 0 < s <= 10 for s in speeds):
        raise ValueError(f"speeds_m_s={speeds_m_s!r} must hold at least two distinct speeds in (0, 10] m/s")
    check_range("max_depth_m", max_depth_m, 0.0, spec.radius_m, lo_open=True)
    mass = spec.link_mass_kg if mass_kg is None else mass_kg
    check_range("mass_kg", mass, 0.0, 1e3, lo_open=True)
    if not isinstance(n_depths, int) or not 2 <= n_depths <= 10_000:
        raise ValueError(f"n_depths={n_depths!r} is outside its valid range [2, 10000]")
    m, d = _press_model(spec, mass, friction)
    r = spec.radius_m
    rows, forces = [], []
    for speed in speeds:
        for depth in np.linspace(max_depth_m / n_depths, max_depth_m, n_depths):
            d.qpos[0] = r - depth  # capsule axis height above the wall face (y = 0)
            d.qvel[0] = -speed
            mujoco.mj_forward(m, d)
            rows.append((depth, speed))
            forces.append(float(d.qfrc_constraint[0]))
    A, f = np.asarray(rows), np.asarray(forces)
    (k, c), *_ = np.linalg.lstsq(A, f, rcond=None)
    res = f - A @ np.array([k, c])
    return WallContactFit(
        stiffness_n_per_m=float(k),
        damping_ns_per_m=float(c),
        rms_residual_n=float(np.sqrt(np.mean(res ** 2))),
        max_force_n=float(f.max()),
        n_samples=len(f),
        params=WallContactParams(stiffness_n_per_m=float(k), damping_ns_per_m=float(max(c, 0.0))),
    )
