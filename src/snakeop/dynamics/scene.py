"""Scene parameters and the confined-space fixtures, as pure functions to `mujoco.MjSpec`.

A scene is a passage (`snakeop.dynamics.passage.PassageParams`: a centreline of
straights and arcs, a width profile, a wall kind, a liner) built from its parameters,
with the snake of a `SnakeSpec` placed in its entry straight. The four paper fixtures
(straight pipe, 90° elbow, rubble slot, cable tray; `SceneParams`) are presets of it
(`SceneParams.to_passage`), and build the same MJCF as before the general builder
(tests/golden/scene_mjcf.json). The
planar rig: the snake's head link carries x, y, z (vertical, so the floor carries the
weight) and yaw; each further link hangs from its predecessor by an actuated yaw
hinge. Contacts:

* snake ↔ floor: one explicit ``<pair>`` per link capsule with anisotropic friction
  (along the capsule: ``mu / anisotropy``; across it: ``mu``). MuJoCo's capsule–plane
  collider orients the contact frame along the capsule axis, so the two tangential
  coefficients act along and across the body (checked by a test).
* snake ↔ walls, snake ↔ loose blocks: default collisions with the wall/block geoms
  given a higher ``priority``, so the friction in effect is the liner's, not the skin's.
* snake ↔ snake: enabled (non-adjacent links can touch in a tight bend).

Every length is in metres; angles in radians (the compiler's ``degree`` is off).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from functools import cached_property
from typing import Any

import mujoco
import numpy as np

from snakeop.core.config import known_kwargs
from snakeop.core.provenance import short_hash
from snakeop.core.spec import SnakeSpec, SpecError
from snakeop.dynamics.passage import Arc, PassageParams, PassagePath, Straight

__all__ = [
    "FIXTURES",
    "CLEARANCE_LEVELS",
    "FRICTION_LEVELS",
    "SceneParams",
    "PassageParams",
    "Centreline",
    "Scene",
    "build_scene",
    "mjcf_hash",
]

FIXTURES = ("straight", "elbow", "rubble", "tray")
CLEARANCE_LEVELS = (1.05, 1.10, 1.20, 1.40, 1.60, 1.80)
FRICTION_LEVELS = (0.24, 0.32, 0.45, 0.56, 0.68)

# collision bitmasks
_SNAKE, _WALL, _FLOOR, _BLOCK = 1, 2, 4, 8
_WALL_HEIGHT_FACTOR = 1.6  # wall height in body diameters
_WALL_THICKNESS_M = 0.02
_LEAD_IN_M = 0.06  # centreline distance ahead of the head at the start
_RUN_OUT_M = 0.4  # straight centreline past the exit of the straight, rubble and tray fixtures
_ELBOW_CHORDS = 48  # the elbow's polygonal arc (its walls are one box per chord)


@dataclass(frozen=True)
class SceneParams:
    """Parameters of one scene. `build_scene` is a pure function of these and a spec.

    Attributes:
        fixture: one of ``FIXTURES``.
        clearance: κ = passage width ÷ body diameter (> 1). In the tray, κ is the
            narrowest width (between the supports); in the rubble slot, the nominal
            width between the block faces.
        friction: the liner's friction coefficient, on walls and floor.
        length_m: centreline distance the head must travel to pass the exit.
        bend_radius_m: elbow centreline radius (elbow only).
        payload_kg: extra mass carried by link ``payload_link``.
        payload_offset_m: lateral offset of the payload from the link axis.
        seed: seeds everything random in the scene (rubble layout, loose blocks).
        loose_fraction: share of rubble-slot blocks that are loose bodies.
        support_pitch_m: cable-tray support spacing.
        isotropic_floor: make floor friction isotropic (physics validation only).
        walls: False gives open ground (physics validation only).
    """

    fixture: str = "straight"
    clearance: float = 1.4
    friction: float = 0.45
    length_m: float = 1.0
    bend_radius_m: float = 0.5
    payload_kg: float = 0.0
    payload_link: int = 8
    payload_offset_m: float = 0.0
    seed: int = 0
    loose_fraction: float = 0.3
    support_pitch_m: float = 0.16
    isotropic_floor: bool = False
    walls: bool = True

    def __post_init__(self) -> None:
        if self.fixture not in FIXTURES:
            raise SpecError(f"unknown fixture {self.fixture!r}: valid fixtures are {', '.join(FIXTURES)}")
        _num("clearance", self.clearance, 1.0, 20.0, lo_open=True)
        _num("friction", self.friction, 0.0, 2.0, lo_open=True)
        _num("length_m", self.length_m, 0.1, 20.0)
        _num("bend_radius_m", self.bend_radius_m, 0.15, 5.0)
        _num("payload_kg", self.payload_kg, 0.0, 5.0)
        _num("payload_offset_m", self.payload_offset_m, -0.1, 0.1)
        _num("loose_fraction", self.loose_fraction, 0.0, 1.0)
        _num("support_pitch_m", self.support_pitch_m, 0.05, 1.0)
        if not isinstance(self.payload_link, int) or isinstance(self.payload_link, bool) or self.payload_link < 0:
            raise SpecError(f"payload_link must be a non-negative integer, got {self.payload_link!r}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise SpecError(f"seed must be a non-negative integer, got {self.seed!r}")

    def width_m(self, spec: SnakeSpec) -> float:
        return self.clearance * spec.diameter_m

    def with_(self, **kw: Any) -> "SceneParams":
        return replace(self, **kw)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SceneParams":
        return cls(**known_kwargs(cls, d))

    def to_passage(self, snake: SnakeSpec) -> PassageParams:
        """The fixture as a passage preset (the elbow's exit straight depends on the body length).

        Raises:
            SpecError: an elbow too tight for the links, or with its exit inside the bend.
        """
        common = dict(name=self.fixture, clearance=self.clearance, friction=self.friction, seed=self.seed,
                      loose_fraction=self.loose_fraction, support_pitch_m=self.support_pitch_m,
                      payload_kg=self.payload_kg, payload_link=self.payload_link,
                      payload_offset_m=self.payload_offset_m, isotropic_floor=self.isotropic_floor)
        wall = {"straight": "continuous", "elbow": "continuous", "rubble": "blocks", "tray": "tray"}[self.fixture]
        wall = wall if self.walls else "open"
        if self.fixture != "elbow":
            return PassageParams(pieces=(Straight(self.length_m),), exit_m=self.length_m, run_out_m=_RUN_OUT_M,
                                 wall=wall, **common)
        # a rigid link (segment of length l, radius r) must fit in the annulus: with its
        # ends on the outer wall, its middle must clear the inner wall
        half_w = 0.5 * self.width_m(snake)
        r, half_l = snake.radius_m, 0.5 * snake.link_length_m
        r_out, r_in = self.bend_radius_m + half_w, self.bend_radius_m - half_w
        mid = math.sqrt(max(0.0, (r_out - r) ** 2 - half_l**2))
        if r_in <= r or mid < r_in + r:
            raise SpecError(
                f"bend_radius_m={self.bend_radius_m} is outside its valid range for clearance "
                f"{self.clearance}: a {snake.link_length_m} m link of diameter {snake.diameter_m} m "
                f"does not fit the bend (needs bend_radius_m >= {_min_bend_radius(snake, half_w):.3f})"
            )
        arc_m = 0.5 * math.pi * self.bend_radius_m
        if self.length_m < arc_m + 0.05:
            raise SpecError(
                f"length_m={self.length_m} is outside its valid range for the elbow: the exit must lie past "
                f"the bend (length_m ≥ {arc_m + 0.05:.3f} for bend_radius_m={self.bend_radius_m})"
            )
        exit_len = max(0.0, self.length_m - _LEAD_IN_M - arc_m) + snake.body_length_m + 0.3
        return PassageParams(pieces=(Arc(0.5 * math.pi, self.bend_radius_m, segments=_ELBOW_CHORDS),
                                     Straight(exit_len)),
                             exit_m=self.length_m, run_out_m=0.0, wall=wall, **common)


def _num(name: str, v: Any, lo: float, hi: float, *, lo_open: bool = False) -> None:
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
        raise SpecError(f"{name} must be a finite number, got {v!r}")
    if (v <= lo if lo_open else v < lo) or v > hi:
        raise SpecError(f"{name}={v!r} is outside its valid range {'(' if lo_open else '['}{lo}, {hi}]")


@dataclass(frozen=True)
class Centreline:
    """The passage centreline as a dense polyline with arc length (metres).

    ``project`` maps world (x, y) points to arc length s, lateral offset (left
    positive) and the local tangent heading. ``s`` holds the vertices' arc lengths: the
    exact ones of the passage (an arc's, not its chords'), so that progress along a bend
    is its true length; within a chord, s is linear in the chord parameter.
    """

    points: np.ndarray  # (N, 2)
    s: np.ndarray  # (N,)
    s_start_head: float
    s_exit: float

    @staticmethod
    def from_points(points: np.ndarray, s_start_head: float, s_exit: float,
                    s: np.ndarray | None = None) -> "Centreline":
        """From vertices (N, 2) and their arc lengths ``s`` (default: the chords' cumulative length)."""
        if s is None:
            seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
            s = np.concatenate([[0.0], np.cumsum(seg)])
        return Centreline(points, np.asarray(s, dtype=float), s_start_head, s_exit)

    @cached_property
    def _segments(self) -> tuple[np.ndarray, ...]:
        """Segment starts, directions, squared lengths and arc lengths as contiguous columns (computed once)."""
        a, d = self.points[:-1], np.diff(self.points, axis=0)
        dx, dy = np.ascontiguousarray(d[:, 0]), np.ascontiguousarray(d[:, 1])
        return (np.ascontiguousarray(a[:, 0]), np.ascontiguousarray(a[:, 1]), dx, dy, dx * dx + dy * dy,
                np.diff(self.s))

    def project_point(self, x: float, y: float) -> tuple[float, float, float]:
        """`project` for one point, without array overhead (used every control tick)."""
        ax, ay, dx, dy, L2, ds = self._segments
        rx, ry = x - ax, y - ay
        t = np.minimum(np.maximum((rx * dx + ry * dy) / L2, 0.0), 1.0)  # = np.clip, cheaper per call
        ex, ey = rx - t * dx, ry - t * dy
        k = int(np.argmin(ex * ex + ey * ey))
        L = math.sqrt(L2[k])
        tx, ty = dx[k] / L, dy[k] / L
        return float(self.s[k] + t[k] * ds[k]), float(tx * ey[k] - ty * ex[k]), math.atan2(ty, tx)

    def project(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Arc length, signed lateral offset and tangent heading of points ``xy`` (..., 2)."""
        xy = np.asarray(xy, dtype=float)
        flat = xy.reshape(-1, 2)
        a = self.points[:-1]
        d = np.diff(self.points, axis=0)
        L2 = np.einsum("ij,ij->i", d, d)
        rel = flat[:, None, :] - a[None]
        t = np.clip(np.einsum("nij,ij->ni", rel, d) / L2, 0.0, 1.0)
        proj = a[None] + t[..., None] * d[None]
        dist2 = np.sum((flat[:, None, :] - proj) ** 2, axis=-1)
        k = np.argmin(dist2, axis=1)
        n = np.arange(flat.shape[0])
        seg_len = np.sqrt(L2[k])
        s = self.s[k] + t[n, k] * np.diff(self.s)[k]
        tan = d[k] / seg_len[:, None]
        r = flat - proj[n, k]
        lat = tan[:, 0] * r[:, 1] - tan[:, 1] * r[:, 0]
        head = np.arctan2(tan[:, 1], tan[:, 0])
        shp = xy.shape[:-1]
        return s.reshape(shp), lat.reshape(shp), head.reshape(shp)

    def point_at(self, s: float) -> tuple[np.ndarray, float]:
        """World (x, y) and tangent heading at arc length s."""
        s = float(np.clip(s, 0.0, self.s[-1]))
        k = int(np.clip(np.searchsorted(self.s, s) - 1, 0, len(self.s) - 2))
        d = self.points[k + 1] - self.points[k]
        t = (s - self.s[k]) / (self.s[k + 1] - self.s[k])
        return self.points[k] + t * d, math.atan2(d[1], d[0])


@dataclass(frozen=True)
class Scene:
    """A built scene: the `MjSpec`, its parameters and the privileged geometry.

    ``walls`` lists every wall and support as oriented boxes (cx, cy, heading, half
    length, half thickness) for the teacher's signed distances; ``loose`` marks which
    rubble blocks are free bodies. Ground truth only: never handed to a controller.
    ``params`` is what the scene was built from (`SceneParams` or `PassageParams`);
    ``passage`` the passage it was built as (a fixture's preset).
    """

    spec: mujoco.MjSpec
    params: SceneParams | PassageParams
    snake: SnakeSpec
    centreline: Centreline
    walls: np.ndarray  # (M, 5)
    loose: np.ndarray  # (M,) bool
    xml: str = field(repr=False, default="")
    passage: PassageParams | None = field(repr=False, default=None)

    @property
    def width_m(self) -> float:
        """The passage width (m); the narrowest one where the width changes along it."""
        return self.params.width_m(self.snake)

    def width_at(self, head_s_m: float | np.ndarray) -> float | np.ndarray:
        """The passage width (m) at head progress ``head_s_m`` (the rig's ``head_s``)."""
        assert self.passage is not None
        return self.passage.clearance_at(head_s_m) * self.snake.diameter_m

    def compile(self) -> mujoco.MjModel:
        """Compile the saved MJCF (not the live `MjSpec`), so that every simulation is
        exactly what the MJCF stored beside its result reproduces: MJCF text keeps about
        six significant digits, and contact dynamics would amplify the difference."""
        return mujoco.MjModel.from_xml_string(self.xml)


def mjcf_hash(xml: str) -> str:
    """16-hex-digit SHA-256 of the MJCF text (the key results store beside themselves)."""
    return short_hash(xml, 16)


# ---------------------------------------------------------------------------------
# the snake
# ---------------------------------------------------------------------------------


def _add_snake(spec: mujoco.MjSpec, snake: SnakeSpec, params: PassageParams, x0: float, y0: float, yaw0: float) -> None:
    r, ell = snake.radius_m, snake.link_length_m
    act = snake.actuator
    ixx, iyy, izz = snake.link_inertia_kgm2
    parent = spec.worldbody
    for k in range(snake.n_links):
        if k == 0:
            body = parent.add_body(name="link0", pos=[x0, y0, r], quat=_yaw_quat(yaw0))
            body.add_joint(name="root_x", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[1, 0, 0])
            body.add_joint(name="root_y", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 1, 0])
            body.add_joint(name="root_z", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1])
            body.add_joint(name="root_yaw", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1])
        else:
            body = parent.add_body(name=f"link{k}", pos=[-ell, 0, 0])
            body.add_joint(
                name=f"joint{k - 1}",
                type=mujoco.mjtJoint.mjJNT_HINGE,
                axis=[0, 0, 1],
                range=[-snake.joint_limit_rad, snake.joint_limit_rad],
                limited=mujoco.mjtLimited.mjLIMITED_TRUE,
                # a hard stop: MuJoCo's default soft limit (time constant 20 ms) lets a
                # full-torque swing of the head link run 0.13 rad past the stop; at 2 physics
                # steps (the stiffest stable choice) the overshoot is 0.04 rad
                solref_limit=[2.0 * snake.physics_dt_s, 1.0],
                armature=act.joint_armature_kgm2,
                frictionloss=act.joint_friction_nm,
            )
        # body frame origin at the link's front joint; the link extends along -x.
        body.mass = snake.link_mass_kg
        body.ipos = [-0.5 * ell, 0, 0]
        body.inertia = [ixx, iyy, izz]
        body.explicitinertial = True
        body.add_geom(
            name=f"capsule{k}",
            type=mujoco.mjtGeom.mjGEOM_CAPSULE,
            fromto=[0, 0, 0, -ell, 0, 0],
            size=[r, 0, 0],
            contype=_SNAKE,
            conaffinity=_SNAKE | _WALL | _BLOCK,
            condim=3,
            friction=[0.1, 0.005, 0.0001],
            priority=0,
            rgba=[0.85, 0.45, 0.1, 1] if k else [0.9, 0.2, 0.1, 1],
            group=1,
        )
        body.add_site(name=f"imu{k}", pos=[-0.5 * ell, 0, 0], size=[0.005, 0, 0])
        if k in snake.instrumented_links:
            half_len = 0.5 * snake.sensors.pressure_strip_length_m
            for side in snake.sensors.pressure_strip_sides:
                sgn = 1.0 if side == "left" else -1.0
                body.add_site(
                    name=f"strip{k}_{side}",
                    type=mujoco.mjtGeom.mjGEOM_BOX,
                    pos=[-0.5 * ell, sgn * 0.9 * r, 0],
                    size=[half_len, 0.45 * r, 0.6 * r],
                    rgba=[0.1, 0.6, 0.9, 0.3],
                )
        if k == params.payload_link and params.payload_kg > 0:
            body.add_geom(
                name="payload",
                type=mujoco.mjtGeom.mjGEOM_SPHERE,
                size=[0.4 * r, 0, 0],
                pos=[-0.5 * ell, params.payload_offset_m, 0],
                mass=params.payload_kg,
                contype=0,
                conaffinity=0,
                rgba=[0.3, 0.3, 0.3, 1],
            )
        parent = body
    # the head carries a site at its tip for progress/endpoint measurement
    spec.body("link0").add_site(name="head_tip", pos=[r, 0, 0], size=[0.004, 0, 0])

    # impedance servos: tau = k (q* - q) - c qdot, gains rewritten each control step
    for j in range(snake.n_joints):
        a = spec.add_actuator(
            name=f"servo{j}",
            target=f"joint{j}",
            trntype=mujoco.mjtTrn.mjTRN_JOINT,
        )
        a.gaintype = mujoco.mjtGain.mjGAIN_FIXED
        a.biastype = mujoco.mjtBias.mjBIAS_AFFINE
        a.gainprm[0] = act.stiffness_nm_per_rad
        a.biasprm[0] = 0.0
        a.biasprm[1] = -act.stiffness_nm_per_rad
        a.biasprm[2] = -act.damping_nms_per_rad
        a.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        a.ctrlrange = [-snake.joint_limit_rad, snake.joint_limit_rad]
        a.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        a.forcerange = [-act.peak_torque_nm, act.peak_torque_nm]

    # floor pairs: anisotropic friction along/across each capsule
    mu = params.friction
    along = mu if params.isotropic_floor else mu / snake.friction_anisotropy
    for k in range(snake.n_links):
        spec.add_pair(
            name=f"floor{k}",
            geomname1="floor",
            geomname2=f"capsule{k}",
            condim=3,
            friction=[along, mu, 0.0001, 0.0001, 0.0001],
        )

    # sensors a controller may read (encoders, current come from qpos / actuator force)
    for k in range(snake.n_links):
        spec.add_sensor(name=f"acc{k}", type=mujoco.mjtSensor.mjSENS_ACCELEROMETER,
                        objtype=mujoco.mjtObj.mjOBJ_SITE, objname=f"imu{k}")
    for name in snake.strip_names:
        spec.add_sensor(name=name, type=mujoco.mjtSensor.mjSENS_TOUCH,
                        objtype=mujoco.mjtObj.mjOBJ_SITE, objname=name)


def _yaw_quat(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


# ---------------------------------------------------------------------------------
# fixtures
# ---------------------------------------------------------------------------------


def _wall_box(spec: mujoco.MjSpec, name: str, cx: float, cy: float, heading: float, half_len: float,
              half_thick: float, height: float, mu: float, rgba: list[float], walls: list) -> None:
    spec.worldbody.add_geom(
        name=name,
        type=mujoco.mjtGeom.mjGEOM_BOX,
        pos=[cx, cy, 0.5 * height],
        quat=_yaw_quat(heading),
        size=[half_len, half_thick, 0.5 * height],
        contype=_WALL,
        conaffinity=0,
        condim=3,
        friction=[mu, 0.005, 0.0001],
        priority=1,
        rgba=rgba,
    )
    walls.append((cx, cy, heading, half_len, half_thick))


def _side_walls_along(spec, pts: np.ndarray, ss: np.ndarray, offset, friction: float, height: float,
                      walls: list, tag: str, rgba: list[float]) -> None:
    """Two walls (left, right) along a polyline, inner faces at ±offset(s) from it.

    Where the offset is the same at both ends of a segment, the box lies along it (the
    fixtures' construction); where it changes, the box's inner face runs between the two
    offset points, so a linear width profile is followed exactly.
    """
    ht = 0.5 * _WALL_THICKNESS_M
    for i in range(len(pts) - 1):
        a, b = pts[i], pts[i + 1]
        d = b - a
        L = float(np.linalg.norm(d))
        if L < 1e-9:
            continue
        h = math.atan2(d[1], d[0])
        nrm = np.array([-d[1], d[0]]) / L
        mid = 0.5 * (a + b)
        oa, ob = offset(float(ss[i])), offset(float(ss[i + 1]))
        for sgn, side in ((1, "L"), (-1, "R")):
            if oa == ob:
                # a short overlap hides the seams of polygonal arcs
                c = mid + sgn * nrm * (oa + ht)
                _wall_box(spec, f"{tag}{side}{i}", c[0], c[1], h, 0.5 * L + 0.6 * ht, ht, height,
                          friction, rgba, walls)
            else:
                fa, fb = a + sgn * oa * nrm, b + sgn * ob * nrm
                e = fb - fa
                Le = float(np.linalg.norm(e))
                out = sgn * np.array([-e[1], e[0]]) / Le
                c = 0.5 * (fa + fb) + ht * out
                _wall_box(spec, f"{tag}{side}{i}", c[0], c[1], math.atan2(e[1], e[0]), 0.5 * Le + 0.6 * ht, ht,
                          height, friction, rgba, walls)


def _side_pose(path: PassagePath, s_mid: float, half_len: float, sgn: int,
               extras: tuple[float, ...]) -> tuple[float, float, float, float]:
    """Pose (cx, cy, heading) and half length of a box on side ``sgn`` (+1 left) whose inner
    face spans centreline arc length [s_mid ± half_len], set ``sum(extras)`` behind the wall
    line (centreline ± half-width) and never inside it.

    On a straight stretch of constant width this is the fixtures' own arithmetic (so the
    presets' MJCF is unchanged); elsewhere the face is the chord of the wall line, moved
    out by the chord's bulge (inner side of a bend, a narrowing stretch).
    """
    sp = path.span_at(s_mid)
    s0, s1 = s_mid - half_len, s_mid + half_len
    first, last = sp is path.spans[0], sp is path.spans[-1]
    if sp.straight and (first or s0 >= sp.s0) and (last or s1 <= sp.s1) and path.width_constant_on(s0, s1):
        ly = path.half_width(s_mid)
        for e in extras:
            ly = ly + e
        cx, cy = sp.world(s_mid - sp.s0, sgn * ly)
        return cx, cy, sp.h0, half_len

    def wall_point(s: float) -> np.ndarray:
        x, y, h = path.pose(s)
        return np.array([x, y]) + sgn * path.half_width(s) * np.array([-math.sin(h), math.cos(h)])

    a, b = wall_point(s0), wall_point(s1)
    d = b - a
    L = float(np.linalg.norm(d))
    out = sgn * np.array([-d[1], d[0]]) / L
    bulge = max(0.0, max(float(np.dot(wall_point(s) - a, out)) for s in np.linspace(s0, s1, 9)))
    c = 0.5 * (a + b) + (bulge + sum(extras)) * out
    return float(c[0]), float(c[1]), math.atan2(d[1], d[0]), 0.5 * L


def _min_bend_radius(snake: SnakeSpec, half_w: float) -> float:
    r, half_l = snake.radius_m, 0.5 * snake.link_length_m
    lo, hi = half_w + r, 20.0
    for _ in range(60):
        R = 0.5 * (lo + hi)
        ok = math.sqrt(max(0.0, (R + half_w - r) ** 2 - half_l**2)) >= R - half_w + r
        lo, hi = (lo, R) if ok else (R, hi)
    return hi


def _check_arcs_fit(path: PassagePath, snake: SnakeSpec) -> None:
    """Every arc must let a rigid link through at its narrowest width (as the elbow's check)."""
    r, half_l = snake.radius_m, 0.5 * snake.link_length_m
    arcs = [sp for sp in path.spans if not sp.straight]
    for i, sp in enumerate(arcs):
        ss = np.concatenate([[sp.s0, sp.s1], path.breakpoints_in(sp.s0, sp.s1)])
        half_w = float(np.min(path.half_width(ss)))
        R = sp.radius_m
        mid = math.sqrt(max(0.0, (R + half_w - r) ** 2 - half_l**2))
        if R - half_w <= r or mid < R - half_w + r:
            raise SpecError(
                f"radius_m={R} of arc {i + 1} is outside its valid range for its width {2 * half_w:.4f} m: "
                f"a {snake.link_length_m} m link of diameter {snake.diameter_m} m does not fit the bend "
                f"(needs radius_m >= {_min_bend_radius(snake, half_w):.3f})"
            )


def build_scene(params: SceneParams | PassageParams, snake: SnakeSpec | None = None) -> Scene:
    """Build the `MjSpec` of a scene: a pure function of ``params`` and ``snake``.

    Args:
        params: a paper fixture (`SceneParams`, built as its passage preset) or any passage.
        snake: the robot (default `SnakeSpec()`).

    Raises:
        SpecError: the scene cannot be built (e.g. a bend too tight for the links).
    """
    snake = snake or SnakeSpec()
    if not isinstance(params, (SceneParams, PassageParams)):
        raise SpecError(f"build_scene needs SceneParams or PassageParams, got {type(params).__name__}")
    if params.payload_link >= snake.n_links:
        raise SpecError(f"payload_link={params.payload_link} is outside its valid range [0, {snake.n_links - 1}]")
    passage = params.to_passage(snake) if isinstance(params, SceneParams) else params
    height = _WALL_HEIGHT_FACTOR * snake.diameter_m
    rng = np.random.default_rng(passage.seed)
    s_head0 = snake.body_length_m + _LEAD_IN_M
    path = PassagePath(passage, s_head0, snake.diameter_m)
    if passage.walls:
        _check_arcs_fit(path, snake)
    pts, ss = path.polyline()
    centre = Centreline.from_points(pts, s_head0, path.s_exit, s=ss)

    spec = mujoco.MjSpec()
    spec.modelname = f"snakeop_{passage.name}"
    spec.compiler.degree = False
    spec.compiler.autolimits = True
    opt = spec.option
    opt.timestep = snake.physics_dt_s
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    opt.iterations = 40
    opt.ls_iterations = 20
    opt.tolerance = 1e-8
    # Sparse constraint Jacobian: the same solve (trajectories agree to ~1e-15 m), but
    # ~1.3-1.5x faster on this chain than the dense one MuJoCo picks for nv < 60 (the
    # Newton solver's Hessian assembly dominates the step; docs/performance.md).
    opt.jacobian = mujoco.mjtJacobian.mjJAC_SPARSE
    spec.stat.extent = 2.0
    spec.visual.global_.offwidth = 640
    spec.visual.global_.offheight = 480
    tc, dr = snake.contact_timeconst_s, snake.contact_dampratio
    mu = passage.friction

    spec.worldbody.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[0, 0, 0.05],
        contype=_FLOOR,
        conaffinity=0,
        condim=3,
        friction=[mu, 0.005, 0.0001],
        priority=1,
        rgba=[0.8, 0.8, 0.75, 1],
    )
    spec.worldbody.add_light(pos=[0, 0, 3], dir=[0, 0, -1])

    walls: list = []
    loose: list = []
    wall_rgba = [0.55, 0.7, 0.8, 0.9]
    ht = 0.5 * _WALL_THICKNESS_M
    if passage.wall == "continuous":
        _side_walls_along(spec, pts, ss, path.half_width, mu, height, walls, "wall", wall_rgba)
        loose = [False] * len(walls)
    elif passage.wall == "tray":
        setback = 0.15 * snake.diameter_m
        _side_walls_along(spec, pts, ss, lambda s: path.half_width(s) + setback, mu, height, walls, "rail",
                          wall_rgba)
        loose = [False] * len(walls)
        x = 0.5 * passage.support_pitch_m
        i = 0
        post_half = 0.5 * (setback + 2 * ht)
        while x < path.s_end:
            for sgn, side in ((1, "L"), (-1, "R")):
                cx, cy, h, hl = _side_pose(path, x, 0.012, sgn, (post_half,))
                _wall_box(spec, f"post{side}{i}", cx, cy, h, hl, post_half, height, mu, [0.4, 0.5, 0.6, 1], walls)
                loose.append(False)
            x += passage.support_pitch_m
            i += 1
    elif passage.wall == "blocks":
        x = 0.0
        i = 0
        while x < path.s_end:
            seg = float(rng.uniform(0.10, 0.22))
            for sgn, side in ((1, "L"), (-1, "R")):
                gap = float(rng.uniform(0.02, 0.07))
                L = max(0.04, seg - gap)
                jitter = float(rng.uniform(0.0, 0.01)) * snake.diameter_m  # faces set back, never inward
                cx, cy, h, hl = _side_pose(path, x + 0.5 * L, 0.5 * L, sgn, (ht, jitter))
                heading = h + float(rng.uniform(-0.03, 0.03))
                is_loose = bool(rng.random() < passage.loose_fraction) and x > 0.1
                if is_loose:
                    blk = spec.worldbody.add_body(name=f"block{side}{i}", pos=[cx, cy, 0.5 * height],
                                                  quat=_yaw_quat(heading))
                    blk.add_freejoint(name=f"block{side}{i}_free")
                    blk.add_geom(
                        name=f"blockgeom{side}{i}",
                        type=mujoco.mjtGeom.mjGEOM_BOX,
                        size=[hl, ht, 0.5 * height],
                        density=600.0,
                        contype=_BLOCK,
                        conaffinity=_FLOOR | _WALL | _BLOCK,
                        condim=3,
                        friction=[mu, 0.005, 0.0001],
                        priority=1,
                        rgba=[0.6, 0.5, 0.35, 1],
                    )
                    walls.append((cx, cy, heading, hl, ht))
                else:
                    _wall_box(spec, f"rock{side}{i}", cx, cy, heading, hl, ht, height, mu, [0.5, 0.45, 0.4, 1], walls)
                loose.append(is_loose)
            x += seg
            i += 1

    # snake: straight, head at s_head0, tail towards the entrance
    head_xy, head_yaw = centre.point_at(s_head0)
    tip = head_xy - snake.radius_m * np.array([math.cos(head_yaw), math.sin(head_yaw)])
    _add_snake(spec, snake, passage, float(tip[0]), float(tip[1]), head_yaw)

    # every contact uses the spec's contact time constant (solref) for stability
    for g in spec.geoms:
        g.solref = [tc, dr]
    for p in spec.pairs:
        p.solref = [tc, dr]

    xml = spec.to_xml()
    return Scene(
        spec=spec,
        params=params,
        snake=snake,
        centreline=centre,
        walls=np.asarray(walls, dtype=float).reshape(-1, 5),
        loose=np.asarray(loose, dtype=bool),
        xml=xml,
        passage=passage,
    )
