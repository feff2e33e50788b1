"""scripts/steer_round_check.py: the round-selection scenes stay off the held-out shapes; bad input in one line."""

from __future__ import annotations

import math

import pytest

from _scripts import ROOT, load_script, run_script
from snakeop.dynamics.passage import Arc, PassageParams, load_passage
from snakeop.dynamics.scene import build_scene

def test_the_turn_scenes_turn_right_and_reverse_without_the_held_out_shapes():
    mod = load_script("steer_round_check.py")
    turns = mod.turn_scenes()
    every = mod.scenes(low_kappa=True, turns=True)
    assert len(turns) == 8 and len(every) == 12 + 12 + 8
    assert len({p.seed for p in every}) == len(every)  # one seed per scene, none shared
    held_out = [math.degrees(a.angle_rad) for f in ("s_bend", "bend_60", "bend_135")
                for a in load_passage(ROOT / "src/snakeop/assets/passages" / f"{f}.toml").pieces
                if isinstance(a, Arc)]
    assert sorted(held_out) == pytest.approx([-135.0, -135.0, 60.0, 60.0])
    for p in turns:
        assert isinstance(p, PassageParams)
        arcs = [math.degrees(a.angle_rad) for a in p.pieces if isinstance(a, Arc)]
        assert all(min(abs(a - h) for h in held_out) >= 10.0 - 1e-9 for a in arcs)
        if len(arcs) == 1:
            assert arcs[0] < 0  # a right-hand turn: the campaign's elbows turn left
        else:
            assert arcs[0] * arcs[1] < 0  # an S-bend reverses
        build_scene(p)  # every scene builds
    assert sum(len([a for a in p.pieces if isinstance(a, Arc)]) == 2 and p.pieces[1].angle_rad > 0
               for p in turns) == 2  # S-bends starting left and starting right, at both κ


def test_the_block_turns_are_the_turns_walled_with_blocks_on_their_own_seeds():
    mod = load_script("steer_round_check.py")
    turns, blocks = mod.turn_scenes(), mod.block_turn_scenes()
    every = mod.scenes(low_kappa=True, turns=True, block_turns=True)
    assert len(blocks) == 8 and len(every) == 12 + 12 + 8 + 8
    assert len({p.seed for p in every}) == len(every)
    for t, b in zip(turns, blocks):
        assert b.pieces == t.pieces and b.clearance == t.clearance and b.friction == t.friction
        assert (t.wall, b.wall, b.loose_fraction) == ("continuous", "blocks", 0.3)
    build_scene(blocks[0])
    sets = [mod.check_set(p) for p in every]
    assert [sets.count(k) for k in mod.SET_KEYS] == [12, 12, 8, 8]
    assert {mod.check_set(p) for p in blocks} == {"block_turns"} and {mod.check_set(p) for p in turns} == {"turns"}


@pytest.mark.parametrize("args, needle", [
    (["--checkpoints", "/nonexistent/ck", "--out", "OUT"], "no checkpoint at /nonexistent/ck"),
    (["--checkpoints", "CK", "--out", "/nonexistent/dir/o.json"], "/nonexistent/dir/o.json: its folder does not exist"),
    (["--checkpoints", "CK", "--out", "OUT", "--workers", "0"], "--workers must be >= 1, got 0"),
])
def test_refuses_in_one_line_before_running(args, needle, tmp_path):
    from snakeop.operator.policies import asset_checkpoint

    args = [str(asset_checkpoint("gano_w48_ocp_steer")) if a == "CK" else str(tmp_path / "o.json") if a == "OUT" else a
            for a in args]
    r = run_script("steer_round_check.py", *args)
    assert r.returncode == 1 and needle in r.stderr and r.stderr.strip().count("\n") == 0, r.stderr
    assert not (tmp_path / "o.json").exists()


def test_check_counts_each_asked_set_from_its_scenes_own_rows():
    """`check` on a stand-in pool: each set's count is that set's successes, and a set not
    asked for has no key (the elbows always run)."""
    mod = load_script("steer_round_check.py")

    class Pool:
        def map_unordered(self, fn, tasks):  # noqa: ARG002 - the stand-in runs no traversal
            for t in reversed(tasks):  # out of order, as a pool returns them
                p = t["scene"]
                yield {"set": mod.check_set(p), "seed": p.seed, "outcome": "success" if p.seed % 3 else "jam"}

    res = mod.check(Pool(), "fixed", low_kappa=False, turns=True, block_turns=True)
    seeds = {"elbows": range(900, 912), "turns": range(940, 948), "block_turns": range(950, 958)}
    for name, rng in seeds.items():
        k_success, k_n = mod.SET_KEYS[name]
        assert (res[k_success], res[k_n]) == (sum(1 for s in rng if s % 3), len(rng))
    assert "low_kappa_n" not in res and "low_kappa_successes" not in res
    assert [r["seed"] for r in res["trials"]] == sorted(r["seed"] for r in res["trials"])
