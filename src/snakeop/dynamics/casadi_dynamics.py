"""The planar snake's rigid-body dynamics, written once for CasADi SX and numpy.

The pip Pinocchio wheel has no ``pinocchio.casadi``, so the recursions are written here
in planar spatial algebra: a motion vector is ``[ω, vx, vy]`` (rad/s, m/s) and a force
vector ``[n, fx, fy]`` (N m, N), both in a body frame at the body's origin. The chain and
coordinates are those of `snakeop.dynamics.pinocchio_model` (and of the MuJoCo rig):
``q = [x, y, yaw, q0..q14]`` (m, m, rad, rad...), link k's frame at its front joint,
the link along its -x, link k+1 at (-link_length, 0) of link k, joint armature on the
body joints. Gravity is normal to the plane and does no work, so it is absent.

Every function takes ``xp``-agnostic inputs: CasADi SX/MX vectors, or numpy arrays whose
LAST axis is the coordinate axis (leading axes are a batch, evaluated vectorised).
`rnea_fn`, `mass_matrix_fn`, `planar_fk`, `point_velocity`, ... return
`casadi.Function` objects built once per spec (cached by a hash of the spec).

Shapes: nq = nv = 3 + n_joints (18 by default); n_links = 16.
"""

from __future__ import annotations

import os
import subprocess
import tempfile
from functools import lru_cache
from pathlib import Path
from typing import Any, Sequence

import casadi as ca
import numpy as np

from snakeop.core.provenance import short_hash
from snakeop.core.spec import SnakeSpec

__all__ = [
    "spec_hash",
    "rnea",
    "mass_matrix",
    "link_frames",
    "point_states",
    "rnea_fn",
    "bias_fn",
    "mass_matrix_fn",
    "forward_dynamics_fn",
    "planar_fk",
    "point_velocity",
    "point_force_fn",
    "generalized_force",
    "capsule_points",
    "compile_function",
]

_CASADI = (ca.SX, ca.MX, ca.DM)


def spec_hash(spec: SnakeSpec) -> str:
    """16-hex-digit SHA-256 of the spec's JSON: the cache key of its functions."""
    return spec.hash()


# ---------------------------------------------------------------------------------
# backend-generic helpers
# ---------------------------------------------------------------------------------


def _is_casadi(*xs: Any) -> bool:
    return any(isinstance(x, _CASADI) for x in xs)


def _split(x: Any, n: int, name: str) -> list:
    """The n coordinates of x as a list of scalars (casadi) or batch arrays (numpy)."""
    if _is_casadi(x):
        if x.numel() != n:
            raise ValueError(f"{name} must have {n} entries, got shape {x.shape}")
        x = ca.vec(x)
        return [x[i] for i in range(n)]
    x = np.asarray(x, dtype=float)
    if x.shape[-1:] != (n,):
        raise ValueError(f"{name} must have last axis of length {n}, got shape {x.shape}")
    return [x[..., i] for i in range(n)]


def _stack(items: list, like_casadi: bool):
    if like_casadi:
        return ca.vertcat(*items)
    return np.stack(np.broadcast_arrays(*items), axis=-1)


def _trig(th):
    if _is_casadi(th):
        return ca.cos(th), ca.sin(th)
    return np.cos(th), np.sin(th)


# planar spatial algebra on 3-tuples of scalars -----------------------------------


def _x_motion(c, s, rx, ry, m):
    """Motion vector from a parent frame to a child frame at (rx, ry) rotated by θ."""
    w, vx, vy = m
    ux = vx - w * ry
    uy = vy + w * rx
    return (w, c * ux + s * uy, -s * ux + c * uy)


def _xt_force(c, s, rx, ry, f):
    """Force vector from the child frame back to the parent frame (X^T f)."""
    n, fx, fy = f
    gx = c * fx - s * fy
    gy = s * fx + c * fy
    return (n + rx * gy - ry * gx, gx, gy)


def _cross_motion(m1, m2):
    w1, v1x, v1y = m1
    w2, v2x, v2y = m2
    return (0.0 * w1, -w1 * v2y + w2 * v1y, w1 * v2x - w2 * v1x)


def _cross_force(m, f):
    w, vx, vy = m
    n, fx, fy = f
    return (vx * fy - vy * fx, -w * fy, w * fx)


def _inertia_matrix(mass: float, cx: float, cy: float, izz: float) -> np.ndarray:
    """3×3 planar spatial inertia at the body origin (CoM at (cx, cy), izz about the CoM)."""
    return np.array(
        [
            [izz + mass * (cx * cx + cy * cy), -mass * cy, mass * cx],
            [-mass * cy, mass, 0.0],
            [mass * cx, 0.0, mass],
        ]
    )


def _apply(I, m):
    return tuple(I[i][0] * m[0] + I[i][1] * m[1] + I[i][2] * m[2] for i in range(3))


class _Chain:
    """The joint chain: per joint its type, fixed offset and the body it carries."""

    def __init__(self, spec: SnakeSpec) -> None:
        self.spec = spec
        self.n = 3 + spec.n_joints
        ell = spec.link_length_m
        # (kind, fixed offset (x, y)) ; kind in {"px", "py", "rz"}
        self.kind = ["px", "py"] + ["rz"] * (1 + spec.n_joints)
        self.offset = [(0.0, 0.0)] * 3 + [(-ell, 0.0)] * spec.n_joints
        izz = spec.link_inertia_kgm2[2]
        body = _inertia_matrix(spec.link_mass_kg, -0.5 * ell, 0.0, izz)
        zero = np.zeros((3, 3))
        self.inertia = [zero, zero] + [body] * spec.n_links
        self.armature = [0.0] * 3 + [spec.actuator.joint_armature_kgm2] * spec.n_joints
        self.S = {"px": (0.0, 1.0, 0.0), "py": (0.0, 0.0, 1.0), "rz": (1.0, 0.0, 0.0)}

    def joint_transform(self, i: int, qi):
        """(cos θ, sin θ, rx, ry) of joint i's child frame in its parent frame."""
        ox, oy = self.offset[i]
        k = self.kind[i]
        if k == "px":
            return 1.0, 0.0, ox + qi, oy
        if k == "py":
            return 1.0, 0.0, ox, oy + qi
        c, s = _trig(qi)
        return c, s, ox, oy


def _chain(spec: SnakeSpec) -> _Chain:
    return _Chain(spec)


# ---------------------------------------------------------------------------------
# dynamics
# ---------------------------------------------------------------------------------


def rnea(q, v, a, spec: SnakeSpec | None = None):
    """Inverse dynamics τ = M(q) a + C(q, v) v by the planar recursive Newton–Euler.

    Args:
        q: (nq,) positions [x m, y m, yaw rad, joint angles rad] (casadi or numpy (..., nq)).
        v: (nv,) velocities (m/s, rad/s).
        a: (nv,) accelerations (m/s², rad/s²).
        spec: the robot (default `SnakeSpec()`).

    Returns:
        τ: (nv,) generalised forces (N on x/y, N m on yaw and joints), armature included;
        casadi column or numpy (..., nv).
    """
    spec = spec or SnakeSpec()
    ch = _chain(spec)
    cas = _is_casadi(q, v, a)
    qs, vs, as_ = _split(q, ch.n, "q"), _split(v, ch.n, "v"), _split(a, ch.n, "a")
    zero = 0.0 * qs[0]
    vel, acc = (zero, zero, zero), (zero, zero, zero)
    X, F = [], []
    for i in range(ch.n):
        c, s, rx, ry = ch.joint_transform(i, qs[i])
        S = ch.S[ch.kind[i]]
        vJ = tuple(Sk * vs[i] for Sk in S)
        vel = tuple(p + j for p, j in zip(_x_motion(c, s, rx, ry, vel), vJ))
        acc = tuple(p + Sk * as_[i] + cr for p, Sk, cr in
                    zip(_x_motion(c, s, rx, ry, acc), S, _cross_motion(vel, vJ)))
        I = ch.inertia[i]
        f = tuple(x + y for x, y in zip(_apply(I, acc), _cross_force(vel, _apply(I, vel))))
        X.append((c, s, rx, ry))
        F.append(f)
    tau = [None] * ch.n
    for i in reversed(range(ch.n)):
        S = ch.S[ch.kind[i]]
        f = F[i]
        tau[i] = S[0] * f[0] + S[1] * f[1] + S[2] * f[2] + ch.armature[i] * as_[i]
        if i > 0:
            F[i - 1] = tuple(x + y for x, y in zip(F[i - 1], _xt_force(*X[i], f)))
    return _stack(tau, cas)


def mass_matrix(q, spec: SnakeSpec | None = None):
    """Joint-space inertia M(q) by the composite-rigid-body algorithm.

    Args:
        q: (nq,) positions (casadi or numpy (..., nq)).
        spec: the robot.

    Returns:
        M: (nv, nv) symmetric positive definite (kg, kg m, kg m²), armature on the
        body-joint diagonal; casadi matrix or numpy (..., nv, nv).
    """
    spec = spec or SnakeSpec()
    ch = _chain(spec)
    cas = _is_casadi(q)
    qs = _split(q, ch.n, "q")
    zero = 0.0 * qs[0]
    X = [ch.joint_transform(i, qs[i]) for i in range(ch.n)]

    def xmat(c, s, rx, ry):
        # motion transform matrix parent -> child: rows give (w, vx, vy) of the child
        return [[1.0, 0.0, 0.0],
                [c * (-ry) + s * rx, c, s],
                [-s * (-ry) + c * rx, -s, c]]

    def congruence(Xm, I):  # X^T I X
        IX = [[sum(I[r][k] * Xm[k][col] for k in range(3)) for col in range(3)] for r in range(3)]
        return [[sum(Xm[k][r] * IX[k][col] for k in range(3)) for col in range(3)] for r in range(3)]

    Ic = [[[ch.inertia[i][r][col] + zero for col in range(3)] for r in range(3)] for i in range(ch.n)]
    for i in reversed(range(1, ch.n)):
        add = congruence(xmat(*X[i]), Ic[i])
        Ic[i - 1] = [[Ic[i - 1][r][col] + add[r][col] for col in range(3)] for r in range(3)]
    M = [[None] * ch.n for _ in range(ch.n)]
    for i in range(ch.n):
        S = ch.S[ch.kind[i]]
        f = _apply(Ic[i], S)
        M[i][i] = sum(Sk * fk for Sk, fk in zip(S, f)) + ch.armature[i]
        j = i
        while j > 0:
            f = _xt_force(*X[j], f)
            j -= 1
            Sj = ch.S[ch.kind[j]]
            M[i][j] = M[j][i] = sum(Sk * fk for Sk, fk in zip(Sj, f))
    if cas:
        return ca.vertcat(*[ca.horzcat(*row) for row in M])
    rows = [np.stack(np.broadcast_arrays(*row), axis=-1) for row in M]
    return np.stack(rows, axis=-2)


# ---------------------------------------------------------------------------------
# kinematics
# ---------------------------------------------------------------------------------


def link_frames(q, v=None, spec: SnakeSpec | None = None):
    """World poses (and velocities) of the link frames (origin at each front joint).

    Args:
        q: (nq,) positions; v: (nv,) velocities or None.
        spec: the robot.

    Returns:
        ``(x, y, th)`` lists of n_links scalars/batch arrays (m, m, rad), and when v is given
        also ``(xd, yd, thd)`` (m/s, m/s, rad/s).
    """
    spec = spec or SnakeSpec()
    n = 3 + spec.n_joints
    qs = _split(q, n, "q")
    vs = _split(v, n, "v") if v is not None else None
    ell = spec.link_length_m
    xs, ys, ths = [qs[0]], [qs[1]], [qs[2]]
    if vs is not None:
        xds, yds, thds = [vs[0]], [vs[1]], [vs[2]]
    for k in range(1, spec.n_links):
        c, s = _trig(ths[-1])
        xs.append(xs[-1] - ell * c)
        ys.append(ys[-1] - ell * s)
        if vs is not None:
            # d/dt of R(θ)(-ℓ, 0) = θ̇ (ℓ sin θ, -ℓ cos θ)
            xds.append(xds[-1] + ell * s * thds[-1])
            yds.append(yds[-1] - ell * c * thds[-1])
            thds.append(thds[-1] + vs[2 + k])
        ths.append(ths[-1] + qs[2 + k])
    if vs is None:
        return xs, ys, ths
    return (xs, ys, ths), (xds, yds, thds)


def point_states(q, v, points: Sequence[tuple[int, float, float]], spec: SnakeSpec | None = None):
    """World positions and velocities of body-fixed points.

    Args:
        q, v: (nq,), (nv,) state (casadi or numpy (..., nq)).
        points: P triples (link index, px m, py m) in the link's frame (origin at its front
            joint, link along -x, +y to the left).
        spec: the robot.

    Returns:
        ``(pos, vel)``: casadi (P, 2) matrices, or numpy (..., P, 2) (m, m/s).
    """
    spec = spec or SnakeSpec()
    (xs, ys, ths), (xds, yds, thds) = link_frames(q, v, spec)
    cas = _is_casadi(q, v)
    pos, vel = [], []
    for link, px, py in points:
        if not 0 <= int(link) < spec.n_links:
            raise ValueError(f"point link index {link} is outside its valid range [0, {spec.n_links - 1}]")
        c, s = _trig(ths[link])
        wx, wy = c * px - s * py, s * px + c * py
        pos.append((xs[link] + wx, ys[link] + wy))
        vel.append((xds[link] - thds[link] * wy, yds[link] + thds[link] * wx))
    if cas:
        P = ca.vertcat(*[ca.horzcat(*p) for p in pos])
        V = ca.vertcat(*[ca.horzcat(*p) for p in vel])
        return P, V
    P = np.stack([np.stack(np.broadcast_arrays(*p), axis=-1) for p in pos], axis=-2)
    V = np.stack([np.stack(np.broadcast_arrays(*p), axis=-1) for p in vel], axis=-2)
    return P, V


def generalized_force(q, points: Sequence[tuple[int, float, float]], forces, spec: SnakeSpec | None = None):
    """Generalised force τ = Σ_p J_p(q)ᵀ F_p of world-frame forces at body points.

    Written out (no Jacobian is formed): a force F at world point P on link k gives
    (F_x, F_y) on the base x, y, the moment (P − p_0) × F on yaw, and (P − p_{j+1}) × F
    on every joint j < k (joint j turns links j+1 and beyond about p_{j+1}).

    Args:
        q: (nq,) positions (casadi or numpy (..., nq)).
        points: P triples (link, px m, py m) in link frames.
        forces: world forces (N) on the points: casadi (P, 2) or numpy (..., P, 2).
        spec: the robot.

    Returns:
        τ: (nv,) (N, N, N m, N m...): casadi column or numpy (..., nv).
    """
    spec = spec or SnakeSpec()
    n = 3 + spec.n_joints
    cas = _is_casadi(q, forces)
    xs, ys, ths = link_frames(q, None, spec)
    if cas:
        Fx = [forces[i, 0] for i in range(len(points))]
        Fy = [forces[i, 1] for i in range(len(points))]
    else:
        forces = np.asarray(forces, dtype=float)
        if forces.shape[-2:] != (len(points), 2):
            raise ValueError(f"forces must have trailing shape ({len(points)}, 2), got {forces.shape}")
        Fx = [forces[..., i, 0] for i in range(len(points))]
        Fy = [forces[..., i, 1] for i in range(len(points))]
    zero = 0.0 * xs[0]
    tau = [zero] * n
    for i, (link, px, py) in enumerate(points):
        if not 0 <= int(link) < spec.n_links:
            raise ValueError(f"point link index {link} is outside its valid range [0, {spec.n_links - 1}]")
        c, s = _trig(ths[link])
        Px, Py = xs[link] + c * px - s * py, ys[link] + s * px + c * py
        tau[0] = tau[0] + Fx[i]
        tau[1] = tau[1] + Fy[i]
        for j in range(link + 1):  # coordinate 2 + j turns link j and beyond about p_j
            tau[2 + j] = tau[2 + j] + (Px - xs[j]) * Fy[i] - (Py - ys[j]) * Fx[i]
    return _stack(tau, cas)


def capsule_points(spec: SnakeSpec | None = None, *, per_link: int = 2) -> tuple[tuple[int, float, float], ...]:
    """Evenly spaced sample points on every link's capsule axis, front to back.

    Args:
        spec: the robot.
        per_link: samples per link (≥ 1); 1 gives the link centre, 2 the segment ends
            (where MuJoCo's capsule–plane collider puts its two contacts).

    Returns:
        n_links·per_link triples (link, px m, 0.0) for `point_states` / `point_velocity`.
    """
    spec = spec or SnakeSpec()
    if not isinstance(per_link, int) or per_link < 1 or per_link > 64:
        raise ValueError(f"per_link={per_link!r} is outside its valid range [1, 64]")
    ell = spec.link_length_m
    xs = [-0.5 * ell] if per_link == 1 else list(np.linspace(0.0, -ell, per_link))
    return tuple((k, float(x), 0.0) for k in range(spec.n_links) for x in xs)


# ---------------------------------------------------------------------------------
# casadi Functions, built once per spec
# ---------------------------------------------------------------------------------


def _syms(spec: SnakeSpec, *names: str):
    n = 3 + spec.n_joints
    return [ca.SX.sym(nm, n) for nm in names]


@lru_cache(maxsize=32)
def _rnea_fn(key: str, spec: SnakeSpec) -> ca.Function:
    q, v, a = _syms(spec, "q", "v", "a")
    return ca.Function("rnea", [q, v, a], [rnea(q, v, a, spec)], ["q", "v", "a"], ["tau"])


@lru_cache(maxsize=32)
def _bias_fn(key: str, spec: SnakeSpec) -> ca.Function:
    q, v = _syms(spec, "q", "v")
    return ca.Function("bias", [q, v], [rnea(q, v, ca.SX.zeros(q.shape), spec)], ["q", "v"], ["b"])


@lru_cache(maxsize=32)
def _mass_fn(key: str, spec: SnakeSpec) -> ca.Function:
    (q,) = _syms(spec, "q")
    return ca.Function("mass_matrix", [q], [mass_matrix(q, spec)], ["q"], ["M"])


@lru_cache(maxsize=32)
def _fd_fn(key: str, spec: SnakeSpec) -> ca.Function:
    n = 3 + spec.n_joints
    q, v, tau = (ca.MX.sym(nm, n) for nm in ("q", "v", "tau"))
    M = _mass_fn(key, spec)(q)
    b = _bias_fn(key, spec)(q, v)
    # a numerical (QR) solve: a symbolic SX factorisation loses ~1e-9 to rounding
    a = ca.solve(M, tau - b, "qr")
    return ca.Function("forward_dynamics", [q, v, tau], [a], ["q", "v", "tau"], ["a"])


@lru_cache(maxsize=32)
def _fk_fn(key: str, spec: SnakeSpec) -> ca.Function:
    (q,) = _syms(spec, "q")
    xs, ys, ths = link_frames(q, None, spec)
    out = ca.horzcat(ca.vertcat(*xs), ca.vertcat(*ys), ca.vertcat(*ths))
    return ca.Function("planar_fk", [q], [out], ["q"], ["frames"])


@lru_cache(maxsize=64)
def _pv_fn(key: str, spec: SnakeSpec, points: tuple) -> ca.Function:
    q, v = _syms(spec, "q", "v")
    P, V = point_states(q, v, points, spec)
    return ca.Function("point_velocity", [q, v], [P, V], ["q", "v"], ["pos", "vel"])


@lru_cache(maxsize=64)
def _pf_fn(key: str, spec: SnakeSpec, points: tuple) -> ca.Function:
    (q,) = _syms(spec, "q")
    F = ca.SX.sym("F", len(points), 2)
    P, _ = point_states(q, ca.SX.zeros(q.shape), points, spec)
    tau = ca.jtimes(ca.vec(P), q, ca.vec(F), True)  # J(q)^T F
    return ca.Function("point_force", [q, F], [tau], ["q", "F"], ["tau"])


def rnea_fn(spec: SnakeSpec | None = None) -> ca.Function:
    """``rnea(q[nq], v[nv], a[nv]) -> tau[nv]``: inverse dynamics (see `rnea`), SX, cached."""
    spec = spec or SnakeSpec()
    return _rnea_fn(spec_hash(spec), spec)


def bias_fn(spec: SnakeSpec | None = None) -> ca.Function:
    """``bias(q, v) -> b[nv]``: Coriolis/centrifugal forces C(q, v) v = rnea(q, v, 0)."""
    spec = spec or SnakeSpec()
    return _bias_fn(spec_hash(spec), spec)


def mass_matrix_fn(spec: SnakeSpec | None = None) -> ca.Function:
    """``mass_matrix(q[nq]) -> M[nv×nv]``: CRBA (see `mass_matrix`), SX, cached."""
    spec = spec or SnakeSpec()
    return _mass_fn(spec_hash(spec), spec)


def forward_dynamics_fn(spec: SnakeSpec | None = None) -> ca.Function:
    """``forward_dynamics(q, v, tau) -> a = M⁻¹(τ − b)`` (MX, a numerical QR solve inside).

    For checks only: the trajectory optimisation uses inverse-dynamics residuals.
    """
    spec = spec or SnakeSpec()
    return _fd_fn(spec_hash(spec), spec)


def planar_fk(spec: SnakeSpec | None = None) -> ca.Function:
    """``planar_fk(q[nq]) -> frames[n_links×3]``: rows (x m, y m, θ rad) of each link frame
    (origin at the link's front joint; θ its world heading)."""
    spec = spec or SnakeSpec()
    return _fk_fn(spec_hash(spec), spec)


def point_velocity(spec: SnakeSpec | None = None, points: Sequence[tuple[int, float, float]] | None = None
                   ) -> ca.Function:
    """``point_velocity(q, v) -> (pos[P×2], vel[P×2])`` of body points (world, m and m/s).

    Args:
        spec: the robot.
        points: (link, px, py) triples in link frames; default `capsule_points(spec)`.
    """
    spec = spec or SnakeSpec()
    pts = tuple((int(k), float(x), float(y)) for k, x, y in (points or capsule_points(spec)))
    return _pv_fn(spec_hash(spec), spec, pts)


def point_force_fn(spec: SnakeSpec | None = None, points: Sequence[tuple[int, float, float]] | None = None
                   ) -> ca.Function:
    """``point_force(q, F[P×2]) -> tau[nv]``: generalised force Σ J_pᵀ F_p of world-frame
    forces F (N) applied at body points (default `capsule_points(spec)`)."""
    spec = spec or SnakeSpec()
    pts = tuple((int(k), float(x), float(y)) for k, x, y in (points or capsule_points(spec)))
    return _pf_fn(spec_hash(spec), spec, pts)


# ---------------------------------------------------------------------------------
# C code generation
# ---------------------------------------------------------------------------------


def _cache_dir() -> Path:
    base = os.environ.get("SNAKEOP_CACHE_DIR") or os.path.join(os.path.expanduser("~"), ".cache", "snakeop")
    return Path(base) / "casadi"


def compile_function(fn: ca.Function, *, key: str, cache_dir: str | Path | None = None,
                     compiler: str = "gcc", flags: Sequence[str] = ("-O2",)) -> ca.Function:
    """C-generate ``fn``, build a shared library with the system compiler, load it.

    The ``.so`` is cached under ``~/.cache/snakeop/casadi`` (or ``$SNAKEOP_CACHE_DIR``)
    by a hash of ``key`` (e.g. `spec_hash`), the function's name and serialisation, and
    the CasADi version; a cached build is reused.

    Args:
        fn: the CasADi function (SX or MX).
        key: model identity for the cache (e.g. ``spec_hash(spec)``).
        cache_dir: override of the cache folder.
        compiler: the C compiler command.
        flags: optimisation flags.

    Returns:
        A `casadi.external` function with the same signature as ``fn``.
    """
    cdir = Path(cache_dir) if cache_dir is not None else _cache_dir()
    cdir.mkdir(parents=True, exist_ok=True)
    h = short_hash(key + fn.name() + fn.serialize() + ca.__version__ + " ".join(flags), 16)
    name = f"{fn.name()}_{h}"
    so = cdir / f"{name}.so"
    if not so.exists():
        with tempfile.TemporaryDirectory(dir=cdir) as tmp:
            cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
            cg.add(fn.expand() if fn.is_a("MXFunction") else fn)
            cg.generate(tmp + os.sep)
            tmp_so = Path(tmp) / f"{name}.so"
            subprocess.run([compiler, *flags, "-fPIC", "-shared", str(Path(tmp) / f"{name}.c"), "-o", str(tmp_so)],
                           check=True, capture_output=True)
            os.replace(tmp_so, so)  # atomic: concurrent builders do not see a partial file
    ext = ca.external(fn.name(), str(so))
    return ext
