import copy

import numpy as np
import pytest
from _replay import replay_check

import snakeop.experiments.targets as targets_mod
from snakeop.dynamics.scene import build_scene
from snakeop.core.spec import SnakeSpec, SpecError
import math

from snakeop.dynamics.passage import Arc
from snakeop.dynamics.rig import Rig
from snakeop.experiments.campaign import HELDOUT_FIXTURES
from snakeop.experiments.scenarios import fixture_passage
from snakeop.experiments.targets import (
    CENTRELINE, TargetsConfig, centreline_passage, episode_context, generate_targets, sample_episode_scene,
    scale_config, sensor_condition, sensor_disturbances,
)
from snakeop.mpc_baselines.field_basis import FieldBasis
from snakeop.mpc_baselines.teacher import TeacherConfig
from snakeop.operator.dataset import DatasetReader


def _cfg(n):
    return TargetsConfig(n_episodes=n, solves_per_episode=1, follow_prob=1.0, window_stride_ticks=40,
                         warmup_s=(1.0, 1.2), fixtures=("straight", "rubble"),
                         teacher_config=TeacherConfig(horizon_s=1.0, skip_s=0.25, population=4, iterations=1))


def test_episode_scenes_are_seeded_and_feasible():
    spec = SnakeSpec()
    a = [sample_episode_scene(_cfg(4), k, spec) for k in range(4)]
    b = [sample_episode_scene(_cfg(4), k, spec) for k in range(4)]
    assert a == b
    assert len({p.seed for p, _ in a}) == 4
    for p, _ in a:
        build_scene(p, spec)
        assert 1.1 <= p.clearance <= 1.8


def test_generate_is_resumable_and_labels_are_checked(tmp_path, monkeypatch):
    # record every solve's state, scene and label, to replay them independently below
    solves = []
    real_solve = targets_mod.ShootingTeacher.solve

    def recording_solve(self, state, **kw):
        res = real_solve(self, state, **kw)
        solves.append((self.scene, copy.deepcopy(state), res.coefs.copy(), res.check))
        return res

    monkeypatch.setattr(targets_mod.ShootingTeacher, "solve", recording_solve)
    out = tmp_path / "ds"
    r1 = generate_targets(str(out), _cfg(1), workers=1)
    assert r1["episodes_run"] == 1 and r1["new_samples"] >= 1
    r2 = generate_targets(str(out), _cfg(2), workers=1)  # extends: only episode 1 runs
    assert r2["episodes_done_before"] == 1 and r2["episodes_run"] == 1
    r3 = generate_targets(str(out), _cfg(2), workers=1)
    assert r3["episodes_run"] == 0 and r3["new_samples"] == 0
    rd = DatasetReader(str(out))
    a = rd.arrays(["target_u", "obs_q", "accepted", "check_progress_label_m", "check_progress_baseline_m",
                   "solver_status"], accepted_only=False)
    n = rd.n_samples
    assert n == r1["new_samples"] + r2["new_samples"]
    assert a["target_u"].shape == (n, 3, 32) and a["obs_q"].shape == (n, 20, 15)
    assert np.all(np.isfinite(a["target_u"]))
    # each solve's label, nominal and constant-amplitude baselines, replayed in a fresh rig
    # from the recorded state: the stored verdict and numbers are what MuJoCo says
    # (measured: within 0.5 mm over the 2 s check; both labels here are rejected, 9 and
    # 36 mm short of the best constant amplitude)
    assert len(solves) == 2
    tc = _cfg(1).teacher_config
    first = {}  # the first sample of each solve carries its label (later ones: following it)
    for i, u in enumerate(a["target_u"]):
        first.setdefault(u.tobytes(), i)
    assert len(first) == 2
    for scene, state, coefs, chk in solves:
        H = tc.check_factor * tc.horizon_s
        rep = replay_check(scene, state, coefs, H, tc.const_amp_grid)
        u = FieldBasis(n_coef=tc.n_coef).field(coefs, np.linspace(0, 1, 32)).astype(np.float32)
        i = first[u.tobytes()]
        assert a["accepted"][i] == (rep["label"] > max(rep["nominal"], rep["best_const"]))
        assert a["check_progress_label_m"][i] == pytest.approx(rep["label"], abs=3e-3)
        np.testing.assert_allclose(a["check_progress_baseline_m"][i], [rep["nominal"], rep["best_const"]], atol=3e-3)


def test_bad_config():
    with pytest.raises(SpecError, match="clearance_range"):
        TargetsConfig(clearance_range=(0.9, 1.2))
    with pytest.raises(SpecError, match="teacher"):
        TargetsConfig(teacher="oracle")


def _heldout_arcs_deg():
    """Every arc turn of the held-out passages, read from their shipped files."""
    out = []
    for name in HELDOUT_FIXTURES:
        out += [abs(math.degrees(p.angle_rad)) for p in fixture_passage(name, 1.5).pieces if isinstance(p, Arc)]
    return out


def test_centreline_passages_vary_the_width_and_stay_off_the_heldout_set():
    rng = np.random.default_rng(7)
    lo, hi = 1.05, 1.8
    held = _heldout_arcs_deg()
    assert min(held) == pytest.approx(60.0)  # the held-out passages turn 60°, 135° and an S-bend
    walls, n_arcs, spreads = set(), 0, []
    for i in range(400):
        p = centreline_passage(rng, (lo, hi), friction=0.45, seed=i)
        kap = [k for _, k in p.profile]
        assert len(kap) == 3 and all(lo <= k <= hi for k in kap)
        spreads.append(max(kap) - min(kap))
        # never the held-out narrowing's family: continuous walls narrowing by >= 0.3
        assert not (p.wall == "continuous" and kap[0] >= kap[1] >= kap[2] and kap[0] - kap[2] >= 0.3)
        arcs = [abs(math.degrees(x.angle_rad)) for x in p.pieces if isinstance(x, Arc)]
        assert all(10.0 <= a <= 30.0 for a in arcs) and max(arcs, default=0.0) < min(held) - 25.0
        n_arcs += bool(arcs)
        walls.add(p.wall)
        assert p.length_m >= 1.4 - 1e-3 and p.fixture == CENTRELINE  # pieces rounded to 0.1 mm
    assert walls == {"continuous", "blocks", "tray"}
    assert 150 < n_arcs < 250  # half of them carry one gentle arc
    assert np.median(spreads) > 0.2  # the width changes under the body
    # the held-out narrowing is of the family that is drawn again
    narrowing = fixture_passage("passage:narrowing")
    k = [v for _, v in narrowing.profile]
    assert k[0] - k[-1] >= 0.3 and narrowing.wall == "continuous"


def test_scale_preset_draws_every_fixture_kind_and_builds_them():
    spec = SnakeSpec()
    cfg = scale_config(n_episodes=1000, seed=3)
    kinds = {}
    for ep in range(60):
        params, phase0 = sample_episode_scene(cfg, ep, spec)
        kinds.setdefault(params.fixture, params)
    assert set(kinds) == {"straight", "elbow", "rubble", "tray", CENTRELINE}
    p = kinds[CENTRELINE]
    scene = build_scene(p, spec)
    ctx = episode_context(p, scene, 0.0)
    # a passage's context: its narrowest κ and tightest arc; the narrowest κ as the built
    # scene's width along the whole passage gives it
    assert ctx["ctx_fixture"] == CENTRELINE.encode()
    s = np.concatenate([np.linspace(0.0, p.length_m + 0.5, 400), [b for b, _ in p.profile]])  # the kinks too
    assert ctx["ctx_clearance"] == pytest.approx(float(np.min(scene.width_at(s))) / spec.diameter_m, abs=1e-9)
    assert ctx["ctx_clearance"] == min(k for _, k in p.profile)
    assert (math.isnan(ctx["ctx_bend_radius_m"]) if not any(isinstance(x, Arc) for x in p.pieces)
            else ctx["ctx_bend_radius_m"] == min(x.radius_m for x in p.pieces if isinstance(x, Arc)))


def test_scene_draws_of_older_configs_are_unchanged():
    # a config without the new kinds draws what it drew before they existed (the round-3
    # datasets resume against it): episode 0 of seed 20261215, the first labels-at-scale
    # run, pinned from the code before this change (its first 30 episodes were compared)
    spec = SnakeSpec()
    cfg = scale_config(n_episodes=300, seed=20261215, fixtures=("straight", "elbow", "rubble", "tray"), noisy_prob=0.0)
    assert "noisy_prob" not in cfg.manifest_config()
    p, phase0 = sample_episode_scene(cfg, 0, spec)
    assert (p.fixture, p.clearance, p.friction, p.bend_radius_m, p.payload_link, p.seed) == \
        ("elbow", 1.1282, 0.32, 0.7, 10, 1986201760)
    assert p.payload_kg == pytest.approx(0.21561495176327106, abs=1e-15)
    assert phase0 == pytest.approx(4.963760848168459, abs=1e-15)
    assert sensor_condition(cfg, 0) == "nominal"


def test_sensor_condition_share_and_its_disturbances():
    cfg = scale_config(n_episodes=4000, seed=11)
    noisy = np.array([sensor_condition(cfg, ep) == "noisy" for ep in range(4000)])
    assert abs(noisy.mean() - 0.25) < 4 * math.sqrt(0.25 * 0.75 / 4000)
    assert sensor_condition(cfg, 17) == sensor_condition(cfg, 17)
    assert "noisy_prob" in cfg.manifest_config()
    # the noisy rig drops 10 % of the pressure samples (NaN) and the nominal one none
    scene = build_scene(sample_episode_scene(TargetsConfig(fixtures=("straight",)), 0, SnakeSpec())[0])
    lost = {}
    for cond in ("nominal", "noisy"):
        rig = Rig(scene, seed=5, disturbances=sensor_disturbances(cond))
        rig.reset(seed=5)
        p = np.array([rig.observe().pressure for _ in range(400)])
        lost[cond] = float(np.mean(np.isnan(p)))
    assert lost["nominal"] == 0.0
    assert abs(lost["noisy"] - 0.1) < 0.02
    with pytest.raises(SpecError, match="noisy_prob"):
        TargetsConfig(noisy_prob=1.5)
    with pytest.raises(SpecError, match="fixtures"):
        TargetsConfig(fixtures=("straight", "maze"))
