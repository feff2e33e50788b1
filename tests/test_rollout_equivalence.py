"""`FieldEvaluator`'s batched `mujoco.rollout` against a plain Python `mj_step` loop (issue 12).

The reference is an independent implementation of what the evaluator asks MuJoCo to do:
for each candidate model, a fresh `MjData`, the captured state set with `mj_setState`
(the same FULLPHYSICS spec), the captured solver warm start, then per physics step the
servo targets written to ``data.ctrl`` and one `mj_step`. The head's centreline
coordinate is read from the ``head_tip`` site after `mj_kinematics` (not from the
evaluator's root-joint formula) and projected with the scalar `project_point`.
"""

import mujoco
import numpy as np
import pytest
from _replay import settled_state
from mujoco import rollout

from snakeop.mpc_baselines.field_basis import FieldEvaluator

FULL = mujoco.mjtState.mjSTATE_FULLPHYSICS
HORIZON_S = 1.0
TOL = 1e-9
# Four candidate fields (3 channels x 3 Legendre coefficients): ΔA, Δφ and Δk all non-zero,
# Δk's constant terms distinct and negative (the tuned nominal stiffness is the top of the
# range, 25 N m/rad, so Δk > 0 saturates), so each model has its own gains.
COEFS = np.array([
    [[0.4, -0.2, 0.1], [0.3, 0.2, -0.1], [-0.8, 0.2, 0.0]],
    [[-0.3, 0.1, 0.2], [-0.5, -0.1, 0.2], [-0.3, -0.1, 0.1]],
    [[0.2, 0.3, -0.1], [0.6, 0.0, 0.1], [-0.15, 0.05, -0.05]],
    [[-0.5, -0.1, 0.0], [-0.2, 0.3, 0.0], [-0.05, -0.03, 0.02]],
])


def _python_loop(models, state, ctrl, *, warmstart=True):
    """(B, nstep, nstate) FULLPHYSICS states after every physics step, one `mj_step` per step."""
    B, nstep, _ = ctrl.shape
    out = np.empty((B, nstep, mujoco.mj_stateSize(models[0], FULL)))
    for b, m in enumerate(models):
        d = mujoco.MjData(m)
        mujoco.mj_setState(m, d, state.mj_state, FULL)
        if warmstart:
            d.qacc_warmstart[:] = state.warmstart
        for t in range(nstep):
            d.ctrl[:] = ctrl[b, t]
            mujoco.mj_step(m, d)
            mujoco.mj_getState(m, d, out[b, t], FULL)
    return out


def _head_s_from_site(scene, model, states):
    """(B, T) centreline coordinate of the ``head_tip`` site, from forward kinematics of each state."""
    d = mujoco.MjData(model)
    site = model.site("head_tip").id
    s = np.empty(states.shape[:2])
    for b in range(states.shape[0]):
        for t in range(states.shape[1]):
            mujoco.mj_setState(model, d, states[b, t], FULL)
            mujoco.mj_kinematics(model, d)
            s[b, t] = scene.centreline.project_point(*d.site_xpos[site, :2])[0]
    return s


@pytest.fixture(scope="module", params=[("straight", 1.6), ("rubble", 1.4)], ids=["straight", "rubble"])
def case(request):
    fixture, kappa = request.param
    scene, state = settled_state(fixture, kappa)
    ev = FieldEvaluator(scene, max_batch=len(COEFS))
    res = ev.evaluate(state, COEFS, horizon_s=HORIZON_S)  # also leaves each candidate's gains in ev.models
    n_ticks = int(round(HORIZON_S / scene.snake.control_period_s))
    ctrl = ev.controls(state, ev.joint_corrections(COEFS), n_ticks)
    models = ev.models[: len(COEFS)]
    loop = _python_loop(models, state, ctrl)
    return dict(fixture=fixture, scene=scene, state=state, ev=ev, res=res, ctrl=ctrl, models=models, loop=loop)


def test_the_candidates_differ_in_gains_and_targets(case):
    k = np.array([m.actuator_gainprm[:, 0] for m in case["models"]])
    assert np.all(k == -np.array([m.actuator_biasprm[:, 1] for m in case["models"]]))
    assert len({tuple(row) for row in k}) == len(COEFS)  # four distinct stiffness profiles
    assert np.ptp(k[:, 0]) > 5.0  # N m/rad, well apart
    ctrl = case["ctrl"]
    assert ctrl.shape == (len(COEFS), int(round(HORIZON_S / case["scene"].snake.physics_dt_s)), case["models"][0].nu)
    assert min(np.abs(ctrl[i] - ctrl[j]).max() for i in range(4) for j in range(i)) > 0.01  # rad
    if case["fixture"] == "rubble":  # loose blocks: free joints before the snake's in qpos
        assert case["models"][0].nq > case["models"][0].nv > case["scene"].snake.n_joints + 3


def test_rollout_states_equal_the_python_loop(case):
    init = np.tile(case["state"].mj_state, (len(COEFS), 1))
    warm = np.tile(case["state"].warmstart, (len(COEFS), 1))
    traj, _ = rollout.rollout(case["models"], [mujoco.MjData(case["models"][0])], init, case["ctrl"],
                              initial_warmstart=warm)
    loop = case["loop"]
    assert traj.shape == loop.shape
    assert np.abs(traj - loop).max() <= TOL  # measured: 0.0 (bit-identical) in both fixtures
    # the evaluator's own rollout: its final joint positions are the loop's
    nq = case["models"][0].nq
    assert np.abs(case["res"]["qpos_final"] - loop[:, -1, 1:1 + nq]).max() <= TOL
    # and the loop moved: the horizon is real physics, not a no-op
    assert np.abs(loop[:, -1, 1:1 + nq] - case["state"].mj_state[1:1 + nq]).max() > 0.05


def test_head_progress_per_tick_equals_the_loop_site(case):
    ev, scene, state = case["ev"], case["scene"], case["state"]
    sub = scene.snake.substeps
    loop_ticks = case["loop"][:, sub - 1::sub]
    s_site = _head_s_from_site(scene, case["models"][0], loop_ticks)
    s_start = _head_s_from_site(scene, case["models"][0], state.mj_state[None, None, :])[0, 0]
    init = np.tile(state.mj_state, (len(COEFS), 1))
    traj, _ = rollout.rollout(case["models"], [mujoco.MjData(case["models"][0])], init, case["ctrl"],
                              initial_warmstart=np.tile(state.warmstart, (len(COEFS), 1)))
    s_eval = ev.head_progress(traj[:, sub - 1::sub])  # what `evaluate` scores, per control tick
    assert s_eval.shape == s_site.shape == (len(COEFS), int(round(HORIZON_S / scene.snake.control_period_s)))
    assert np.abs(s_eval - s_site).max() <= TOL
    assert np.abs(case["res"]["final_s"] - s_site[:, -1]).max() <= TOL
    assert np.abs(case["res"]["progress_m"] - (s_site[:, -1] - s_start)).max() <= TOL
    assert np.ptp(case["res"]["progress_m"]) > 1e-4  # m: the candidates do move the head differently


def test_two_threads_give_the_one_thread_result(case):
    state, models, ctrl = case["state"], case["models"], case["ctrl"]
    init = np.tile(state.mj_state, (len(COEFS), 1))
    warm = np.tile(state.warmstart, (len(COEFS), 1))
    one, _ = rollout.rollout(models, [mujoco.MjData(models[0])], init, ctrl, initial_warmstart=warm)
    two, _ = rollout.rollout(models, [mujoco.MjData(models[0]) for _ in range(2)], init, ctrl,
                             initial_warmstart=warm)
    np.testing.assert_array_equal(two, one)
    ev2 = FieldEvaluator(case["scene"], max_batch=len(COEFS), nthread=2)
    r2 = ev2.evaluate(state, COEFS, horizon_s=HORIZON_S)
    for key in ("progress_m", "final_s", "qpos_final"):
        np.testing.assert_array_equal(r2[key], case["res"][key])


def test_the_warm_start_is_what_makes_it_exact(case):
    """The check has teeth: without the captured ``qacc_warmstart`` the states differ."""
    cold = _python_loop(case["models"], case["state"], case["ctrl"], warmstart=False)
    # measured: 2.5e-5 (straight), 9e-7 (rubble) against the warm-started loop (= the rollout)
    assert np.abs(case["loop"] - cold).max() > 100 * TOL
