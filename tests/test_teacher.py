"""The field basis, the MuJoCo field evaluator, the shooting teacher and its label check."""

from dataclasses import replace

import numpy as np
import pytest
from _replay import replay_check, settled_state

from snakeop.core.contract import SceneInfo
from snakeop.control.fixed import fixed_open_space
from snakeop.core.bounds import CorrectionBounds
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.mpc_baselines.field_basis import FieldBasis, FieldEvaluator, PlantState
from snakeop.experiments.targets import GRID_TEACHER
from snakeop.mpc_baselines.teacher import ShootingTeacher, TeacherConfig, bound_coefs, check_label, roughness_matrix


def test_roughness_matrix_is_the_exact_integral():
    basis = FieldBasis(n_coef=4)
    R = roughness_matrix(basis)
    c = np.array([0.3, -0.7, 0.2, 0.5])
    s = np.linspace(0, 1, 20001)
    u = basis.matrix(s) @ c
    du = np.gradient(u, s)
    assert c @ R @ c == pytest.approx(np.trapezoid(du**2, s), rel=1e-4)
    assert np.allclose(R[0], 0) and np.allclose(R[:, 0], 0)  # a constant field is not rough


def test_basis_fit_round_trip():
    basis = FieldBasis(n_coef=3)
    s = np.linspace(0, 1, 32)
    C = np.random.default_rng(0).normal(size=(3, 3))
    np.testing.assert_allclose(basis.fit(basis.field(C, s), s), C, atol=1e-12)


def _state_after(fixture, kappa, ticks=160):
    scene = build_scene(SceneParams(fixture=fixture, clearance=kappa, length_m=2.0))
    rig = Rig(scene, sensor_noise=False)
    ctrl = fixed_open_space(supervisor=False, projection=False)  # the open-space gait: it backs up in pipes
    ctrl.reset(SceneInfo(spec=scene.snake))
    obs = rig.observe()
    for _ in range(ticks):
        rig.apply(ctrl.step(obs))
        obs = rig.observe()
    return scene, rig, ctrl


def test_evaluator_reproduces_the_closed_loop():
    scene, rig, ctrl = _state_after("straight", 1.4)
    state = PlantState.capture(rig, ctrl.gait)
    ev = FieldEvaluator(scene, max_batch=2)
    r = ev.evaluate(state, np.zeros((1, 3, 3)), horizon_s=1.0)
    s0 = rig.truth()["head_s"]
    obs = rig.observe()
    for _ in range(80):  # the same gait, zero corrections, through the real loop
        rig.apply(ctrl.step(obs))
        obs = rig.observe()
    # not bit-exact: rollout's solver warm start differs from the loop's, and sliding
    # contacts amplify 1e-16 differences; 2e-4 m is 2 % of the progress over the second
    assert r["progress_m"][0] == pytest.approx(rig.truth()["head_s"] - s0, abs=2e-4)


def test_shooting_teacher_label_beats_nominal_and_constant_amplitude_in_a_pipe():
    scene, rig, ctrl = _state_after("straight", 1.4)
    state = PlantState.capture(rig, ctrl.gait)
    cfg = TeacherConfig(seed=1, **(LABEL_CFG | dict(horizon_s=2.0, skip_s=1.0, polish_passes=0)))
    res = ShootingTeacher(scene, config=cfg).solve(state)
    # 30 grid pairs, 2 restarts x 2 iterations x 8, 4 shrunk copies
    assert res.n_evals == 30 + cfg.n_restarts * cfg.population * cfg.iterations + 4
    assert np.all(np.isfinite(res.coefs)) and res.coefs.shape == (3, 3)
    assert 0.0 < res.objective <= res.speed_m_s  # the penalties only subtract
    chk = res.check
    assert chk.horizon_s == pytest.approx(4.0)
    assert chk.accepted
    # the same fields replayed independently over the check horizon
    rep = replay_check(scene, state, res.coefs, chk.horizon_s, cfg.const_amp_grid, motor=rig.motor)
    p_label, p_nominal, p_const = rep["label"], rep["nominal"], rep["const"]
    # the open-space gait backs up in this pipe (measured -4.0 cm in 4 s); the label does not
    assert p_nominal < -0.02
    # measured: label +3.5 cm, best constant amplitude +1.7 cm: margins of 7 and 1.8 cm
    assert p_label > p_nominal + 0.03
    assert p_label > max(p_const) + 0.005
    # and the check's own numbers are these (head tip vs link-0 estimate, solver warm
    # start: measured within 0.4 mm)
    assert chk.progress_label == pytest.approx(p_label, abs=2e-3)
    assert chk.progress_nominal == pytest.approx(p_nominal, abs=2e-3)
    assert chk.progress_best_const == pytest.approx(max(p_const), abs=2e-3)


LABEL_CFG = dict(horizon_s=2.0, skip_s=0.5, population=8, iterations=2, n_restarts=2, near_opt_tol_m_s=2e-3,
                 shrink_fractions=(0.0, 0.25, 0.5, 0.75), grid_amp=(-1.0, -0.5, 0.0, 0.5, 1.0),
                 grid_phase=(-1.0, -0.5, 0.0, 1 / 3, 2 / 3, 1.0), restart_sigma=0.25, polish_passes=3)


def test_labels_are_a_function_of_the_scene_not_the_seed_and_stay_in_bounds():
    b = CorrectionBounds()
    lab = {}
    for kappa, seed in ((1.6, 1), (1.6, 2), (1.8, 1)):
        scene, state = settled_state("straight", kappa)
        lab[kappa, seed] = ShootingTeacher(scene, config=TeacherConfig(seed=seed, **LABEL_CFG), bounds=b).solve(
            state, check=False)
    d = lambda x, y: float(np.linalg.norm(lab[x].coefs - lab[y].coefs))
    seed_gap = d((1.6, 1), (1.6, 2))
    scene_gap = min(d((1.6, 1), (1.8, 1)), d((1.6, 2), (1.8, 1)))
    # measured: seed gap 0.10 (0.28 at κ 1.8), scene gaps 0.58-0.68 (coefficient norm, all
    # four seed pairs); the single-restart CEM (no grid, no smallest-norm choice) gave labels
    # 1.5-2.4 apart across seeds 1-3 from the open-space state of the test above
    assert seed_gap < 0.5 * scene_gap
    # the wider pipe wants more amplitude (measured ΔA_0 coefficient +0.7 at κ 1.8, +0.1 at 1.6)
    assert lab[1.8, 1].coefs[0, 0] > lab[1.6, 1].coefs[0, 0] + 0.3
    s = np.linspace(0, 1, 2001)  # an independent dense grid
    for r in lab.values():
        u = FieldBasis().field(r.coefs, s)
        assert np.all(np.abs(u) <= np.array(b.magnitudes)[:, None] * (1 + 1e-3))
        assert r.objective >= r.extra["best_objective"] - LABEL_CFG["near_opt_tol_m_s"]


def test_bound_coefs_scales_only_the_channels_outside():
    # u_A = 0.3 (c0 + c1 (2s - 1)) peaks at s = 1 with 0.3 * 3 = 0.9 rad, twice the 0.45 rad
    # bound: the channel is halved; Δφ = 0.8 rad < 1.2 rad is untouched
    c = np.zeros((3, 3))
    c[0, :2] = [1.0, 2.0]
    c[1, 0] = 1.0
    np.testing.assert_allclose(bound_coefs(c, FieldBasis(), CorrectionBounds()),
                               np.array([[0.5, 1.0, 0], [1.0, 0, 0], [0, 0, 0]]))


def test_grid_teacher_labels_are_seed_free_and_the_least_near_optimal_correction():
    scene, state = settled_state("straight", 1.6)
    b = CorrectionBounds()
    r1 = ShootingTeacher(scene, config=replace(GRID_TEACHER, seed=1), bounds=b).solve(state, check=False)
    r9 = ShootingTeacher(scene, config=replace(GRID_TEACHER, seed=9), bounds=b).solve(state, check=False)
    np.testing.assert_array_equal(r1.coefs, r9.coefs)  # no random draw at all
    assert r1.n_evals == 4 * 5 + 2 and r1.converged and r1.iterations == 0
    # the grid scored independently: constant (ΔA, Δφ) pairs in radians, built here from the
    # documented values, in a fresh evaluator
    basis = FieldBasis()
    pairs = [(a, p) for a in (-0.225, -0.1125, 0.0, 0.1125) for p in (-0.6, -0.3, 0.0, 0.3, 0.6)]
    C = np.zeros((len(pairs), 3, 3))
    C[:, 0, 0] = [a / basis.scale[0] for a, _ in pairs]
    C[:, 1, 0] = [p / basis.scale[1] for _, p in pairs]
    v = FieldEvaluator(scene, basis=basis, max_batch=len(pairs)).evaluate(state, C, horizon_s=2.0,
                                                                          skip_s=0.5)["speed_m_s"]
    tol = GRID_TEACHER.near_opt_tol_m_s
    # constant fields have no roughness and these amplitudes no margin penalty: objective = speed
    assert r1.extra["best_objective"] >= v.max() - 1e-9
    assert r1.speed_m_s >= v.max() - tol - 1e-9
    norm = np.linalg.norm(r1.coefs)
    smaller = np.linalg.norm(C.reshape(len(C), -1), axis=1) < norm - 1e-12
    assert np.all(v[smaller] < v.max() - tol)  # no smaller grid correction is near-optimal


class _FakeEvaluator:
    """Progress (m) by candidate row: label, nominal, then the constant amplitudes."""

    basis = FieldBasis()

    def __init__(self, progress):
        self.progress = np.asarray(progress, float)

    def evaluate(self, state, C, horizon_s, skip_s=0.0):
        assert len(C) == len(self.progress) and np.all(C[1] == 0)
        return {"progress_m": self.progress}


@pytest.mark.parametrize("label_nonzero, progress, accepted", [
    (True, [0.061, 0.05, 0.04, 0.03], True),    # beats the nominal by 1.1 cm, the constants too
    (True, [0.059, 0.05, 0.04, 0.03], False),   # beats the nominal by only 0.9 cm
    (True, [0.070, 0.05, 0.0705, 0.03], True),  # is (ties) the best constant amplitude: fine
    (True, [0.070, 0.05, 0.072, 0.03], False),  # a constant amplitude is 2 mm better
    (False, [0.05, 0.05, 0.059, 0.03], True),   # keep the nominal: no constant ΔA beats it by 1 cm
    (False, [0.05, 0.05, 0.061, 0.03], False),  # a constant ΔA is 1.1 cm better: "keep" is wrong
])
def test_check_accepts_by_the_stated_margin(label_nonzero, progress, accepted):
    cfg = TeacherConfig(const_amp_grid=(-0.5, 0.5), accept_margin_m=0.01)
    coefs = np.zeros((3, 3))
    if label_nonzero:
        coefs[1, 0] = 0.4
    chk = check_label(_FakeEvaluator(progress), None, coefs, cfg)
    assert chk.accepted is accepted
    assert chk.progress_best_const == max(progress[2:])
    # the first landing's strict rule (margin 0) never accepts a zero label
    strict = check_label(_FakeEvaluator(progress), None, coefs, TeacherConfig(const_amp_grid=(-0.5, 0.5)))
    assert strict.accepted is (label_nonzero and progress[0] > max(progress[1:]))


def test_grid_only_teacher_needs_a_grid():
    with pytest.raises(ValueError, match="needs a grid"):
        TeacherConfig(n_restarts=0)
    with pytest.raises(ValueError, match="accept_margin_m"):
        TeacherConfig(accept_margin_m=-0.01)
