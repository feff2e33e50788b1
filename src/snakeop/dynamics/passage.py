"""Passages: a centreline of straights and arcs, a width profile, a wall kind and a liner.

A passage is what a scene's walls follow. Its centreline is a chain of pieces, each
starting where the last one ended, tangent to it: `Straight` (a length) and `Arc` (a
signed turn angle, positive to the left, and a centreline radius). Its width is a
clearance profile κ(s) (width ÷ body diameter), constant or linear between breakpoints.
Its walls are one of ``WALL_KINDS``:

* ``continuous``: two walls, inner faces at ± half-width (the straight pipe and elbow);
* ``blocks``: discontinuous side blocks of random length, gaps and small yaw, faces set
  back (never inward) by up to 1 % of a diameter; ``loose_fraction`` of them are loose
  bodies on the floor (the rubble slot);
* ``tray``: rails set back 0.15 body diameters behind side posts every
  ``support_pitch_m`` along the centreline; κ is the width between the posts (the tray);
* ``open``: no walls (open ground, physics validation only).

The arc length s of every `PassageParams` quantity (``clearance`` breakpoints,
``exit_m``) is the head's centreline progress, from the head's start (what the rig
reports as ``head_s``). The builder places an entry straight behind the pieces that holds
the straight snake (its body length plus a 6 cm lead-in) and a ``run_out_m`` straight after
them; consecutive straights merge. The four paper fixtures are presets
(`snakeop.dynamics.scene.SceneParams.to_passage`) that build the same MJCF as before.

A passage file (TOML; `load_passage`, `save_passage`) lists the same fields::

    name = "s_bend"              # optional: the scene's model name is snakeop_<name>
    wall = "continuous"          # continuous | blocks | tray | open
    friction = 0.45              # liner friction, walls and floor
    clearance = 1.4              # constant κ, or [[s_m, κ], ...]: linear between, constant beyond
    exit_m = 1.6                 # optional: head progress to the exit (default: the pieces' length)
    run_out_m = 0.4              # optional: straight after the last piece (m)
    # optional: seed, loose_fraction, support_pitch_m, payload_kg, payload_link, payload_offset_m

    [[piece]]
    straight_m = 0.3
    [[piece]]
    arc_deg = 90                 # or arc_rad; + turns left, - turns right
    radius_m = 0.5
    [[piece]]
    arc_deg = -90
    radius_m = 0.5

Unknown keys, a missing key, a piece that is neither a straight nor an arc, and
out-of-range values are `SpecError` naming the file and the key. The builder does not
check that distant parts of one passage keep clear of each other (a tight spiral can
overlap itself).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from snakeop.core.config import read_toml
from snakeop.core.errors import SpecError, check_choice, check_int, check_range

__all__ = ["WALL_KINDS", "Straight", "Arc", "PassageParams", "PassagePath", "load_passage", "save_passage",
           "parse_passage", "passage_toml"]

WALL_KINDS = ("continuous", "blocks", "tray", "open")

# default arc resolution: a chord every 1.875° (48 per quarter turn), finer where a chord's
# sagitta on the centreline would pass 0.5 mm
_ARC_STEP_RAD = math.pi / 96
_ARC_SAGITTA_M = 5e-4


@dataclass(frozen=True)
class Straight:
    """A straight piece of centreline, ``length_m`` long."""

    length_m: float

    def __post_init__(self) -> None:
        check_range("straight_m", self.length_m, 0.0, 50.0, lo_open=True)

    def to_dict(self) -> dict[str, Any]:
        return {"straight_m": self.length_m}


@dataclass(frozen=True)
class Arc:
    """A circular arc of centreline: turn ``angle_rad`` (+ left, - right) at ``radius_m``.

    ``segments`` fixes the number of chords of its polyline (None: automatic, a chord per
    1.875° or finer so that the sagitta stays under 0.5 mm).
    """

    angle_rad: float
    radius_m: float
    segments: int | None = None

    def __post_init__(self) -> None:
        check_range("arc_rad", self.angle_rad, -2.0 * math.pi, 2.0 * math.pi)
        if self.angle_rad == 0.0:
            raise SpecError("arc_rad=0.0 is not a turn: use a straight piece")
        check_range("radius_m", self.radius_m, 0.05, 50.0)
        if self.segments is not None:
            check_int("segments", self.segments, 1, 100_000)

    @property
    def length_m(self) -> float:
        return abs(self.angle_rad) * self.radius_m

    def n_chords(self) -> int:
        if self.segments is not None:
            return self.segments
        step = min(_ARC_STEP_RAD, 2.0 * math.acos(max(-1.0, 1.0 - _ARC_SAGITTA_M / self.radius_m)))
        return max(1, math.ceil(abs(self.angle_rad) / step - 1e-9))

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"arc_rad": self.angle_rad, "radius_m": self.radius_m}
        if self.segments is not None:
            d["segments"] = self.segments
        return d


Piece = Straight | Arc


@dataclass(frozen=True)
class PassageParams:
    """Parameters of one passage. `snakeop.dynamics.scene.build_scene` is a pure function of these.

    Attributes:
        pieces: the centreline ahead of the head's start, in order.
        clearance: κ = width ÷ body diameter: a number, or breakpoints ((s_m, κ), ...) with
            increasing s (head progress), linear between them and constant beyond.
        wall: one of ``WALL_KINDS``.
        friction: the liner's friction coefficient, on walls and floor.
        exit_m: head progress to the exit; None: the pieces' total length.
        run_out_m: straight centreline after the last piece (m, ≥ 0).
        name: the scene's model name is ``snakeop_<name>``.
        seed: seeds the block layout and which blocks are loose.
        loose_fraction: share of ``blocks`` that are loose bodies.
        support_pitch_m: post spacing of the ``tray``.
        payload_kg, payload_link, payload_offset_m: extra mass on one link, offset sideways.
        isotropic_floor: make floor friction isotropic (physics validation only).
    """

    pieces: tuple[Piece, ...]
    clearance: float | tuple[tuple[float, float], ...] = 1.4
    wall: str = "continuous"
    friction: float = 0.45
    exit_m: float | None = None
    run_out_m: float = 0.4
    name: str = "passage"
    seed: int = 0
    loose_fraction: float = 0.3
    support_pitch_m: float = 0.16
    payload_kg: float = 0.0
    payload_link: int = 8
    payload_offset_m: float = 0.0
    isotropic_floor: bool = False

    def __post_init__(self) -> None:
        pieces = tuple(self.pieces)
        if not pieces:
            raise SpecError("pieces: a passage needs at least one piece")
        for i, p in enumerate(pieces):
            if not isinstance(p, (Straight, Arc)):
                raise SpecError(f"piece[{i}] must be a Straight or an Arc, got {type(p).__name__}")
        object.__setattr__(self, "pieces", pieces)
        profile = _clearance_profile(self.clearance)
        object.__setattr__(self, "clearance", profile if isinstance(self.clearance, (list, tuple)) else profile[0][1])
        check_choice("wall", self.wall, WALL_KINDS)
        check_range("friction", self.friction, 0.0, 2.0, lo_open=True)
        check_range("run_out_m", self.run_out_m, 0.0, 50.0)
        if self.exit_m is not None:
            check_range("exit_m", self.exit_m, 0.05, self.length_m + self.run_out_m)
        if not isinstance(self.name, str) or not self.name.replace("_", "").replace("-", "").isalnum():
            raise SpecError(f"name must be letters, digits, '_' or '-', got {self.name!r}")
        check_int("seed", self.seed, 0, 2**63 - 1)
        check_range("loose_fraction", self.loose_fraction, 0.0, 1.0)
        check_range("support_pitch_m", self.support_pitch_m, 0.05, 1.0)
        check_range("payload_kg", self.payload_kg, 0.0, 5.0)
        check_int("payload_link", self.payload_link, 0, 10_000)
        check_range("payload_offset_m", self.payload_offset_m, -0.1, 0.1)
        if not isinstance(self.isotropic_floor, bool):
            raise SpecError(f"isotropic_floor must be true or false, got {self.isotropic_floor!r}")

    # ---- derived quantities ----------------------------------------------------
    @property
    def length_m(self) -> float:
        """Total centreline length of the pieces (m)."""
        return float(sum(p.length_m for p in self.pieces))

    @property
    def exit_distance_m(self) -> float:
        return self.length_m if self.exit_m is None else float(self.exit_m)

    @property
    def profile(self) -> tuple[tuple[float, float], ...]:
        """The clearance as breakpoints ((s_m, κ), ...), one for a constant κ."""
        return self.clearance if isinstance(self.clearance, tuple) else ((0.0, self.clearance),)

    def clearance_at(self, s_m: float | np.ndarray) -> float | np.ndarray:
        """κ at head progress ``s_m`` (linear between breakpoints, constant beyond)."""
        ss, kk = zip(*self.profile)
        out = np.interp(s_m, ss, kk)
        return float(out) if np.ndim(out) == 0 else out

    def width_m(self, snake: Any) -> float:
        """The narrowest width (m) of a snake of ``snake.diameter_m``: what `Scene.width_m` reports."""
        return self.clearance_min * snake.diameter_m

    @property
    def clearance_min(self) -> float:
        return min(k for _, k in self.profile)

    # what consumers of `Scene.params` read from either parameter class
    @property
    def fixture(self) -> str:
        return self.name

    @property
    def walls(self) -> bool:
        return self.wall != "open"

    @property
    def bend_radius_m(self) -> float:
        """The tightest arc radius (nan for a passage without arcs)."""
        r = [p.radius_m for p in self.pieces if isinstance(p, Arc)]
        return min(r) if r else math.nan

    def with_(self, **kw: Any) -> "PassageParams":
        return replace(self, **kw)

    # ---- dict / TOML -------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Plain data (JSON/TOML-able); `parse_passage` reads it back."""
        d: dict[str, Any] = {
            "name": self.name, "wall": self.wall, "friction": self.friction,
            "clearance": self.clearance if not isinstance(self.clearance, tuple)
            else [list(b) for b in self.clearance],
        }
        if self.exit_m is not None:
            d["exit_m"] = self.exit_m
        d.update(run_out_m=self.run_out_m, seed=self.seed, loose_fraction=self.loose_fraction,
                 support_pitch_m=self.support_pitch_m, payload_kg=self.payload_kg, payload_link=self.payload_link,
                 payload_offset_m=self.payload_offset_m, isotropic_floor=self.isotropic_floor)
        d["piece"] = [p.to_dict() for p in self.pieces]
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "PassageParams":
        return parse_passage(d)


def _clearance_profile(c: Any) -> tuple[tuple[float, float], ...]:
    if isinstance(c, (list, tuple)):
        if not c:
            raise SpecError("clearance: give a number or at least one [s_m, κ] breakpoint")
        out = []
        for i, b in enumerate(c):
            if not isinstance(b, (list, tuple)) or len(b) != 2:
                raise SpecError(f"clearance[{i}] must be a pair [s_m, κ], got {b!r}")
            s = check_range(f"clearance[{i}] s_m", b[0], -50.0, 50.0)
            k = check_range(f"clearance[{i}] κ", b[1], 1.0, 20.0, lo_open=True)
            if out and s <= out[-1][0]:
                raise SpecError(f"clearance[{i}] s_m={s!r} must be greater than the previous breakpoint's")
            out.append((s, k))
        return tuple(out)
    return ((0.0, check_range("clearance", c, 1.0, 20.0, lo_open=True)),)


# ---------------------------------------------------------------------------------
# the centreline as geometry
# ---------------------------------------------------------------------------------


def _cos_sin(angle: float) -> tuple[float, float]:
    """cos and sin, exact at multiples of a quarter turn (so axis-aligned passages stay exact)."""
    q = angle / (0.5 * math.pi)
    k = round(q)
    if abs(q - k) < 1e-12:
        return ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))[k % 4]
    return math.cos(angle), math.sin(angle)


@dataclass(frozen=True)
class _Span:
    """A resolved piece: its arc-length range, start pose and shape (radius 0: straight)."""

    s0: float
    s1: float
    x0: float
    y0: float
    h0: float
    angle_rad: float = 0.0
    radius_m: float = 0.0
    chords: int = 1

    @property
    def straight(self) -> bool:
        return self.radius_m == 0.0

    def local(self, ds: float, *, th: float | None = None, exact: bool = False) -> tuple[float, float, float]:
        """Pose at ``ds`` from the start (or at turn ``th`` of an arc) in the start frame:
        x, y, heading change."""
        if self.straight:
            return ds, 0.0, 0.0
        th = ds / self.radius_m if th is None else th
        c, s = _cos_sin(th) if exact else (math.cos(th), math.sin(th))
        turn = 1.0 if self.angle_rad > 0 else -1.0
        return self.radius_m * s, turn * (self.radius_m * (1 - c)), turn * th

    def end_local(self) -> tuple[float, float, float]:
        return self.local(self.s1 - self.s0, th=abs(self.angle_rad), exact=True)

    def world(self, lx: float, ly: float) -> tuple[float, float]:
        c, s = _cos_sin(self.h0)
        return self.x0 + (c * lx - s * ly), self.y0 + (s * lx + c * ly)

    def pose(self, s: float) -> tuple[float, float, float]:
        lx, ly, dh = self.local(s - self.s0)
        x, y = self.world(lx, ly)
        return x, y, self.h0 + dh


class PassagePath:
    """The resolved centreline of a passage: entry straight, the pieces, the run-out.

    Arc length s is measured from the entry (the head starts at ``s_head0``); every
    method takes this absolute s.
    """

    def __init__(self, params: PassageParams, s_head0: float, diameter_m: float):
        self.params = params
        self.s_head0 = s_head0
        self.diameter_m = diameter_m
        pieces: list[Straight | Arc] = [Straight(s_head0), *params.pieces]
        if params.run_out_m > 0:
            pieces.append(Straight(params.run_out_m))
        spans: list[_Span] = []
        x = y = h = s = 0.0
        for p in pieces:
            if isinstance(p, Straight) and spans and spans[-1].straight:
                last = spans.pop()  # merge collinear straights, summing lengths in order
                spans.append(replace(last, s1=last.s1 + p.length_m))
            elif isinstance(p, Straight):
                spans.append(_Span(s, s + p.length_m, x, y, h))
            else:
                spans.append(_Span(s, s + p.length_m, x, y, h, p.angle_rad, p.radius_m, p.n_chords()))
            sp = spans[-1]
            lx, ly, dh = sp.end_local()
            x, y = sp.world(lx, ly)
            h, s = sp.h0 + dh, sp.s1
        self.spans = tuple(spans)
        self.s_end = s
        self.s_exit = s_head0 + params.exit_distance_m
        # where the width's slope changes (none for a constant width)
        prof = params.profile
        self._bp = np.array([s_head0 + b for b, _ in prof] if len(prof) > 1 else [], dtype=float)

    def span_at(self, s: float) -> _Span:
        for sp in self.spans:
            if s <= sp.s1:
                return sp
        return self.spans[-1]

    def pose(self, s: float) -> tuple[float, float, float]:
        """Exact centreline point and tangent heading at arc length s."""
        sp = self.span_at(s)
        return sp.pose(s)

    def half_width(self, s: float | np.ndarray) -> float | np.ndarray:
        """Half-width (m) at absolute arc length s (as the fixtures computed it: ½ (κ d))."""
        return 0.5 * (self.params.clearance_at(np.asarray(s, dtype=float) - self.s_head0) * self.diameter_m)

    def breakpoints_in(self, s0: float, s1: float) -> np.ndarray:
        """Arc lengths strictly inside (s0, s1) where the width's slope changes."""
        return self._bp[(self._bp > s0) & (self._bp < s1)]

    def width_constant_on(self, s0: float, s1: float) -> bool:
        inside = self.breakpoints_in(s0, s1)
        hs = [self.half_width(s0), self.half_width(s1), *(self.half_width(b) for b in inside)]
        return all(h == hs[0] for h in hs)

    def polyline(self) -> tuple[np.ndarray, np.ndarray]:
        """Vertices (N, 2) and their exact arc lengths (N,): arcs as chords, a vertex at each
        clearance breakpoint (so linear wall faces between vertices follow the profile)."""
        pts: list[tuple[float, float]] = [(self.spans[0].x0, self.spans[0].y0)]
        ss: list[float] = [self.spans[0].s0]
        for sp in self.spans:
            verts: list[tuple[float, float, float]] = []  # (ds, local x, local y)
            if sp.straight:
                verts.append((sp.s1 - sp.s0, sp.s1 - sp.s0, 0.0))
            else:
                n, a = sp.chords, abs(sp.angle_rad)
                for j in range(1, n + 1):
                    th = a * j / n  # the elbow fixture's formula, kept for an identical MJCF
                    lx, ly, _ = sp.local(0.0, th=th)
                    verts.append((th * sp.radius_m if j < n else sp.s1 - sp.s0, lx, ly))
            for b in self._bp:
                if sp.s0 + 1e-9 < b < sp.s1 - 1e-9 and all(abs(sp.s0 + v[0] - b) > 1e-9 for v in verts):
                    lx, ly, _ = sp.local(b - sp.s0)
                    verts.append((b - sp.s0, lx, ly))
            for d, lx, ly in sorted(verts):
                pts.append(sp.world(lx, ly))
                ss.append(sp.s0 + d)
        return np.array(pts, dtype=float), np.array(ss, dtype=float)


# ---------------------------------------------------------------------------------
# passage files
# ---------------------------------------------------------------------------------

_TOP_KEYS = ("name", "wall", "friction", "clearance", "exit_m", "run_out_m", "seed", "loose_fraction",
             "support_pitch_m", "payload_kg", "payload_link", "payload_offset_m", "isotropic_floor", "piece")
_PIECE_KEYS = ("straight_m", "arc_deg", "arc_rad", "radius_m", "segments")


def parse_passage(data: Mapping[str, Any], *, where: str = "passage") -> PassageParams:
    """A `PassageParams` from plain data laid out as a passage file (see the module docstring).

    Raises:
        SpecError: naming ``where`` and the offending key.
    """
    if not isinstance(data, Mapping):
        raise SpecError(f"{where}: expected a table of settings, got {type(data).__name__}")
    unknown = sorted(set(data) - set(_TOP_KEYS))
    if unknown:
        raise SpecError(f"{where}: unknown key(s) {', '.join(unknown)} (valid: {', '.join(_TOP_KEYS)})")
    if "piece" not in data:
        raise SpecError(f"{where}: missing key piece (at least one [[piece]] table)")
    raw = data["piece"]
    if not isinstance(raw, list) or not raw:
        raise SpecError(f"{where}: piece must be a list of [[piece]] tables, got {raw!r}")
    try:
        pieces = tuple(_parse_piece(p, i) for i, p in enumerate(raw))
        kw = {k: v for k, v in data.items() if k != "piece"}
        return PassageParams(pieces=pieces, **kw)
    except SpecError as exc:
        raise SpecError(f"{where}: {exc}") from None


def _parse_piece(p: Any, i: int) -> Piece:
    tag = f"piece[{i}]"
    if not isinstance(p, Mapping):
        raise SpecError(f"{tag} must be a table, got {p!r}")
    unknown = sorted(set(p) - set(_PIECE_KEYS))
    if unknown:
        raise SpecError(f"{tag}: unknown key(s) {', '.join(unknown)} (valid: {', '.join(_PIECE_KEYS)})")
    kinds = [k for k in ("straight_m", "arc_deg", "arc_rad") if k in p]
    if len(kinds) != 1:
        raise SpecError(f"{tag}: give exactly one of straight_m, arc_deg or arc_rad (got {', '.join(kinds) or 'none'})")
    try:
        if kinds[0] == "straight_m":
            extra = sorted(set(p) - {"straight_m"})
            if extra:
                raise SpecError(f"{', '.join(extra)} belongs to an arc, not a straight piece")
            return Straight(p["straight_m"])
        if "radius_m" not in p:
            raise SpecError("missing key radius_m (an arc's centreline radius)")
        ang = p[kinds[0]]
        if kinds[0] == "arc_deg":
            ang = math.radians(check_range("arc_deg", ang, -360.0, 360.0))
        return Arc(ang, p["radius_m"], p.get("segments"))
    except SpecError as exc:
        raise SpecError(f"{tag}: {exc}") from None


def load_passage(path: str | Path) -> PassageParams:
    """Read a passage TOML file (see the module docstring) into a validated `PassageParams`."""
    path = Path(path)
    return parse_passage(read_toml(path, "passage file"), where=f"passage file {path}")


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v) if isinstance(v, int) else repr(float(v))


def passage_toml(params: PassageParams) -> str:
    """The passage file text of ``params`` (angles in radians, so it reads back exactly)."""
    d = params.to_dict()
    lines = [f"{k} = {_toml_value(v)}" for k, v in d.items() if k != "piece"]
    for p in d["piece"]:
        lines += ["", "[[piece]]", *(f"{k} = {_toml_value(v)}" for k, v in p.items())]
    return "\n".join(lines) + "\n"


def save_passage(params: PassageParams, path: str | Path) -> Path:
    """Write ``params`` as a passage TOML file; `load_passage` reads back an equal `PassageParams`."""
    path = Path(path)
    path.write_text(passage_toml(params))
    return path
