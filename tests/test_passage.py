"""General passages: presets reproduce the fixtures, walls lie where the centreline says,
progress follows arcs, passage files round-trip and fail on a bad key."""

import json
import math
from pathlib import Path

import mujoco
import numpy as np
import pytest

from snakeop.cli import main
from snakeop.control.fixed import OpenLoopSerpenoid
from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.core.spec import SnakeSpec, SpecError
from snakeop.dynamics.passage import (Arc, PassageParams, Straight, load_passage, parse_passage, passage_toml,
                                      save_passage)
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene, mjcf_hash

GOLDEN = Path(__file__).parent / "golden" / "scene_mjcf.json"
LEAD_IN_M = 0.06  # the documented lead-in ahead of the straight snake's head at the start

S_BEND = PassageParams(pieces=(Straight(0.2), Arc(math.radians(60), 0.5), Arc(math.radians(-135), 0.4),
                               Straight(0.3)), clearance=1.4, name="s_bend")
NARROWING = PassageParams(pieces=(Straight(1.6),), clearance=((0.2, 1.8), (1.2, 1.3)), name="narrowing")
NARROWING_BEND = PassageParams(pieces=(Straight(0.1), Arc(math.radians(-135), 0.6), Straight(0.2)),
                               clearance=((0.0, 1.3), (1.0, 1.8)), name="widening_bend")


# ---------------------------------------------------------------------------------- presets


def test_presets_build_the_fixtures_mjcf_byte_for_byte():
    """Hashes recorded from the fixture code before the passage builder (tests/golden/scene_mjcf.py)."""
    golden = json.loads(GOLDEN.read_text())
    if golden["mujoco"] != mujoco.__version__:
        pytest.skip(f"goldens recorded with MuJoCo {golden['mujoco']}, this is {mujoco.__version__}: "
                    "regenerate them at the commit named in tests/golden/scene_mjcf.py")
    assert len(golden["scenes"]) > 200
    fixtures = set()
    for row in golden["scenes"]:
        try:
            got = mjcf_hash(build_scene(SceneParams(**row["params"])).xml)
        except SpecError:
            got = "SpecError"
        assert got == row["mjcf_hash"], row["params"]
        fixtures.add(row["params"]["fixture"])
    assert fixtures == {"straight", "elbow", "rubble", "tray"}


def test_a_preset_built_as_a_passage_is_the_same_scene():
    spec = SnakeSpec()
    sp = SceneParams(fixture="elbow", clearance=1.2, bend_radius_m=0.6, length_m=1.5, friction=0.32)
    scene = build_scene(sp.to_passage(spec), spec)
    assert scene.xml == build_scene(sp, spec).xml
    assert scene.params.walls and scene.params.bend_radius_m == 0.6 and scene.params.fixture == "elbow"
    assert scene.centreline.s_exit - scene.centreline.s_start_head == pytest.approx(1.5, abs=1e-12)


# ---------------------------------------------------------------------------------- walls where the centreline says


def _reference_centreline(params: PassageParams, s_head0: float):
    """Exact pose along the passage, written out here from the piece definitions (independent
    of the builder): entry straight of s_head0 along +x from the origin, then the pieces."""
    spans, x, y, h, s = [], 0.0, 0.0, 0.0, 0.0
    for p in (Straight(s_head0), *params.pieces, Straight(params.run_out_m)):
        if isinstance(p, Straight):
            spans.append((s, s + p.length_m, x, y, h, 0.0, 0.0))
            x, y, s = x + p.length_m * math.cos(h), y + p.length_m * math.sin(h), s + p.length_m
        else:
            sign = math.copysign(1.0, p.angle_rad)
            cx, cy = x - sign * p.radius_m * math.sin(h), y + sign * p.radius_m * math.cos(h)
            spans.append((s, s + p.length_m, cx, cy, h, sign, p.radius_m))
            h += p.angle_rad
            x, y = cx + sign * p.radius_m * math.sin(h), cy - sign * p.radius_m * math.cos(h)
            s += p.length_m

    def pose(s_abs: float):
        for s0, s1, a, b, h0, sign, R in spans:
            if s_abs <= s1:
                break
        if R == 0.0:
            return a + (s_abs - s0) * math.cos(h0), b + (s_abs - s0) * math.sin(h0), h0
        h = h0 + sign * (s_abs - s0) / R
        return a + sign * R * math.sin(h), b - sign * R * math.cos(h), h

    return pose, s


def _ray_to_walls(model: mujoco.MjModel, origin: np.ndarray, direction: np.ndarray) -> float:
    """Distance along a horizontal ray to the first wall box of the compiled model (slab method)."""
    best = math.inf
    for g in range(model.ngeom):
        if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_BOX or model.geom_contype[g] != 2:
            continue
        c = model.geom_pos[g, :2]
        w, _, _, z = model.geom_quat[g]
        yaw = 2.0 * math.atan2(z, w)
        R = np.array([[math.cos(yaw), math.sin(yaw)], [-math.sin(yaw), math.cos(yaw)]])  # world -> box
        o, d = R @ (origin - c), R @ direction
        half = model.geom_size[g, :2]
        t0, t1 = -math.inf, math.inf
        for k in range(2):
            if abs(d[k]) < 1e-15:
                if abs(o[k]) > half[k]:
                    break
                continue
            ta, tb = sorted(((-half[k] - o[k]) / d[k], (half[k] - o[k]) / d[k]))
            t0, t1 = max(t0, ta), min(t1, tb)
        else:
            if t0 <= t1 and t0 > 0:
                best = min(best, t0)
    return best


@pytest.mark.parametrize("params", [S_BEND, NARROWING, NARROWING_BEND], ids=lambda p: p.name)
def test_inner_wall_faces_lie_at_the_half_width(params):
    spec = SnakeSpec()
    scene = build_scene(params, spec)
    model = scene.compile()
    s_head0 = spec.body_length_m + LEAD_IN_M
    pose, s_end = _reference_centreline(params, s_head0)
    n_checked = 0
    for s in np.linspace(0.05, s_end - 0.05, 157):
        x, y, h = pose(s)
        nrm = np.array([-math.sin(h), math.cos(h)])
        kappa = np.interp(s - s_head0, [b for b, _ in params.profile], [k for _, k in params.profile])
        half_w = 0.5 * kappa * spec.diameter_m
        for side in (1.0, -1.0):
            dist = _ray_to_walls(model, np.array([x, y]), side * nrm)
            assert abs(dist - half_w) < 1e-3, (s, side, dist, half_w)
            n_checked += 1
    assert n_checked == 314
    # the reported width follows the profile; Scene.width_m is the narrowest
    assert scene.width_m == pytest.approx(min(k for _, k in params.profile) * spec.diameter_m)
    assert scene.width_at(params.profile[-1][0] + 1.0) == pytest.approx(params.profile[-1][1] * spec.diameter_m)


def test_narrowing_walls_meet_their_endpoints():
    """The narrowing stretch of NARROWING: κ 1.8 at head progress 0.2 m, 1.3 at 1.2 m."""
    spec = SnakeSpec()
    model = build_scene(NARROWING, spec).compile()
    s_head0 = spec.body_length_m + LEAD_IN_M
    for s_rel, kappa in ((0.2, 1.8), (0.7, 1.55), (1.2, 1.3), (1.5, 1.3)):
        up = _ray_to_walls(model, np.array([s_head0 + s_rel, 0.0]), np.array([0.0, 1.0]))
        assert up == pytest.approx(0.5 * kappa * spec.diameter_m, abs=2e-4)


# ---------------------------------------------------------------------------------- progress along arcs


@pytest.mark.parametrize("params", [S_BEND, NARROWING_BEND], ids=lambda p: p.name)
def test_head_progress_is_the_arc_length_moved(params):
    spec = SnakeSpec()
    scene = build_scene(params, spec)
    rig = Rig(scene, sensor_noise=False)
    m, d = rig.model, rig.data
    s_head0 = spec.body_length_m + LEAD_IN_M
    pose, _ = _reference_centreline(params, s_head0)
    x_start = d.qpos[rig.root_qadr[:2]].copy()
    body0 = d.xpos[rig.link_body_ids[0], :2].copy()  # link0 frame origin (the head tip is r ahead of it)
    for dist in (0.0, 0.15, 0.31, 0.5, 0.77, 1.0, 1.4, 1.9):
        x, y, h = pose(s_head0 + dist)
        tip = np.array([x, y])
        origin = tip - spec.radius_m * np.array([math.cos(h), math.sin(h)])
        d.qpos[rig.root_qadr[:2]] = x_start + origin - body0
        d.qpos[rig.root_qadr[3]] = h  # the entry straight runs along +x: yaw 0 at the start
        mujoco.mj_kinematics(m, d)
        truth = rig.truth()
        np.testing.assert_allclose(truth["head_xy"], tip, atol=1e-9)
        assert truth["head_s"] == pytest.approx(dist, abs=1e-5)
        assert abs(truth["head_lat"]) < 1e-4  # the chord's sagitta: R (1 - cos(dθ/2)) < 0.1 mm
        assert abs(truth["head_heading_err"]) < 0.02  # half a chord's turn


def test_exit_distance_is_the_pieces_length_by_default():
    rig = Rig(build_scene(S_BEND))
    assert rig.exit_distance_m == pytest.approx(0.2 + 0.5 * math.pi / 3 + 0.4 * 0.75 * math.pi + 0.3, abs=1e-12)
    rig = Rig(build_scene(S_BEND.with_(exit_m=1.0)))
    assert rig.exit_distance_m == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("wall", ["blocks", "tray"])
def test_supports_follow_a_bend(wall):
    """Blocks and tray posts along the S-bend: no face inside the half-width (blocks may yaw 0.03 rad,
    so one corner of a block can reach 3 mm in, as in the straight rubble slot)."""
    spec = SnakeSpec()
    scene = build_scene(S_BEND.with_(wall=wall, loose_fraction=0.0, seed=4), spec)
    s_head0 = spec.body_length_m + LEAD_IN_M
    pose, s_end = _reference_centreline(S_BEND, s_head0)
    pts = np.array([pose(s)[:2] for s in np.linspace(0.0, s_end, 4000)])
    half_w = 0.5 * 1.4 * spec.diameter_m
    for cx, cy, h, hl, ht in scene.walls:
        c, s = math.cos(h), math.sin(h)
        corners = np.array([[cx, cy]]) + np.array([[a * hl * c - b * ht * s, a * hl * s + b * ht * c]
                                                   for a in (-1, 1) for b in (-1, 1)])
        dmin = min(np.min(np.linalg.norm(pts - p, axis=1)) for p in corners)
        assert dmin > half_w - (3.5e-3 if wall == "blocks" else 2e-4), (cx, cy)
    assert len(scene.walls) > 20


def test_a_controller_runs_through_a_passage():
    scene = build_scene(S_BEND.with_(clearance=1.2))
    tr = run_traversal(Rig(scene, seed=1), OpenLoopSerpenoid(amplitude_rad=0.2), config=LoopConfig(time_limit_s=3.0))
    for key in ("q", "head_xy", "tau", "wall_force", "pressure"):
        assert np.all(np.isfinite(tr.log[key])), key
    assert np.max(np.abs(tr.log["z"])) < 1e-3
    assert np.max(np.abs(tr.log["head_lat"])) < scene.width_m / 2 + 0.01
    assert tr.meta["name"] == "s_bend" and tr.meta["width_m"] == pytest.approx(1.2 * 0.06)
    json.dumps(tr.meta)  # the passage lands in the run's metadata as plain data


# ---------------------------------------------------------------------------------- files

S_BEND_TOML = """
name = "s_bend"
wall = "continuous"
friction = 0.32
clearance = 1.4
exit_m = 1.5

[[piece]]
straight_m = 0.2
[[piece]]
arc_deg = 60
radius_m = 0.5
[[piece]]
arc_deg = -135
radius_m = 0.4
[[piece]]
straight_m = 0.3
"""


def test_passage_file_round_trip(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(S_BEND_TOML)
    p = load_passage(f)
    assert p.pieces == (Straight(0.2), Arc(math.radians(60), 0.5), Arc(math.radians(-135), 0.4), Straight(0.3))
    assert (p.friction, p.clearance, p.exit_m, p.wall) == (0.32, 1.4, 1.5, "continuous")
    back = load_passage(save_passage(p, tmp_path / "back.toml"))
    assert back == p
    assert build_scene(back).xml == build_scene(p).xml
    q = NARROWING.with_(wall="tray", seed=5, payload_kg=0.1)
    assert load_passage(save_passage(q, tmp_path / "n.toml")) == q
    assert parse_passage(json.loads(json.dumps(q.to_dict()))) == q  # the dict in every run's metadata


@pytest.mark.parametrize(
    "edit, needle",
    [
        (lambda t: t.replace("friction", "fricton"), "fricton"),
        (lambda t: t.replace('wall = "continuous"', 'wall = "glass"'), "wall"),
        (lambda t: t.replace("clearance = 1.4", "clearance = 0.9"), "clearance"),
        (lambda t: t.replace("clearance = 1.4", "clearance = [[0.5, 1.8], [0.2, 1.3]]"), r"clearance\[1\]"),
        (lambda t: t.replace("clearance = 1.4", "clearance = [[0.5, 1.8, 2]]"), r"clearance\[0\]"),
        (lambda t: t.replace("radius_m = 0.5", ""), r"piece\[1\].*radius_m"),
        (lambda t: t.replace("radius_m = 0.5", "radius_m = -0.5"), r"piece\[1\].*radius_m"),
        (lambda t: t.replace("arc_deg = 60", "arc_deg = 60\nstraight_m = 1.0"), r"piece\[1\].*straight_m"),
        (lambda t: t.replace("arc_deg = 60", "angle = 60"), r"piece\[1\].*angle"),
        (lambda t: t.replace("straight_m = 0.3", "straight_m = 0.3\nradius_m = 1.0"), r"piece\[3\].*radius_m"),
        (lambda t: t.replace("straight_m = 0.2", "straight_m = \"far\""), r"piece\[0\].*straight_m"),
        (lambda t: t.replace("exit_m = 1.5", "exit_m = 40.0"), "exit_m"),
        (lambda t: t.replace("friction = 0.32", "friction = \"high\""), "friction"),
        (lambda t: t.split("[[piece]]")[0], "piece"),
        (lambda t: t + "\n[[piece]\n", "not valid TOML"),
    ],
)
def test_bad_passage_file_names_the_key(tmp_path, edit, needle):
    f = tmp_path / "bad.toml"
    f.write_text(edit(S_BEND_TOML))
    with pytest.raises(SpecError, match=needle) as err:
        load_passage(f)
    assert str(f) in str(err.value)


def test_an_arc_too_tight_for_the_links_is_a_clear_error():
    with pytest.raises(SpecError, match="radius_m"):
        build_scene(S_BEND.with_(pieces=(Arc(math.radians(90), 0.08), Straight(0.5)), clearance=1.1))
    with pytest.raises(SpecError, match="does not exist"):
        load_passage("no/such/passage.toml")


def test_cli_scene_and_run_take_a_passage(tmp_path, capsys):
    f = tmp_path / "s.toml"
    f.write_text(S_BEND_TOML)
    xml, png = tmp_path / "s.xml", tmp_path / "s.png"
    assert main(["scene", "--passage", str(f), "--out", str(xml), "--png", str(png)]) == 0
    assert xml.read_text() == build_scene(load_passage(f)).xml
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    out = tmp_path / "run"
    assert main(["run", "--passage", str(f), "--out", str(out), "--time-limit", "1", "--no-gif"]) == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["name"] == "s_bend" and meta["mjcf_hash"] == mjcf_hash(xml.read_text())
    capsys.readouterr()
    assert main(["scene", "--passage", str(f), "--clearance", "1.2", "--out", str(xml)]) == 2
    assert "--clearance" in capsys.readouterr().err
    f.write_text(S_BEND_TOML.replace("radius_m = 0.5", "radius = 0.5"))
    assert main(["run", "--passage", str(f), "--out", str(out)]) == 2
    assert "radius" in capsys.readouterr().err


@pytest.mark.parametrize("name", ["s_bend", "bend_135", "narrowing"])
def test_documented_passage_files_build(name):
    p = load_passage(Path(__file__).parents[1] / "docs" / "passages" / f"{name}.toml")
    scene = build_scene(p)
    assert p.name == name and scene.spec.modelname == f"snakeop_{name}"
    assert scene.compile().nu == 15
