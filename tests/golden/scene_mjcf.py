"""Golden MJCF hashes of the four paper fixtures, over a grid of `SceneParams`.

The hashes in ``scene_mjcf.json`` were recorded from the fixture code as it stood before
the general passage builder (commit 2d341ad), so ``tests/test_passage.py`` proves that
the presets build the same MJCF, byte for byte. Regenerate only when the MJCF is meant to
change (a new SnakeSpec default, a new MuJoCo version):

    PYTHONPATH=src python tests/golden/scene_mjcf.py --write
"""

from __future__ import annotations

import itertools
import json
import sys
from pathlib import Path

import mujoco

from snakeop.dynamics.scene import SceneParams, build_scene, mjcf_hash

GOLDEN = Path(__file__).with_suffix(".json")


def grid() -> list[dict]:
    """The parameter grid: every fixture over clearance, friction, length and its own knobs."""
    rows: list[dict] = []
    for fixture, clearance, friction, length_m in itertools.product(
            ("straight", "elbow", "rubble", "tray"), (1.05, 1.4, 1.8), (0.24, 0.56), (0.6, 1.0, 2.3)):
        base = dict(fixture=fixture, clearance=clearance, friction=friction, length_m=length_m)
        rows.append(base)
        if fixture == "elbow":
            rows += [dict(base, bend_radius_m=r) for r in (0.35, 0.8)]
        if fixture == "rubble":
            rows += [dict(base, seed=s, loose_fraction=f) for s, f in ((1, 0.0), (7, 0.5), (3, 1.0))]
        if fixture == "tray":
            rows += [dict(base, support_pitch_m=p) for p in (0.07, 0.3)]
    for fixture in ("straight", "elbow", "rubble", "tray"):
        rows += [
            dict(fixture=fixture, payload_kg=0.2, payload_link=3, payload_offset_m=0.01, seed=2),
            dict(fixture=fixture, isotropic_floor=True),
            dict(fixture=fixture, walls=False),
        ]
    return rows


def hashes() -> list[dict]:
    out = []
    for kw in grid():
        try:
            h = mjcf_hash(build_scene(SceneParams(**kw)).xml)
        except Exception as exc:  # noqa: BLE001 - an infeasible grid point is recorded as its error type
            h = type(exc).__name__
        out.append({"params": kw, "mjcf_hash": h})
    return out


if __name__ == "__main__":
    if "--write" not in sys.argv:
        sys.exit(__doc__)
    rows = ",\n".join("  " + json.dumps(r) for r in hashes())
    GOLDEN.write_text(f'{{"mujoco": {json.dumps(mujoco.__version__)},\n "scenes": [\n{rows}\n]}}\n')
    print(f"wrote {GOLDEN}")
