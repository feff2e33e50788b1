"""Batched ``mujoco.rollout`` against the Python ``mj_step`` loop for the teacher's candidates; prints ONE JSON object.

Per fixture (a 3 m scene at clearance ``--clearance``): the shipped fixed gait runs for
``--warmup-s`` (no sensor noise) and the plant state is captured (`PlantState.capture`).
The candidates are the grid teacher's batch (`GRID_TEACHER`): its 4 x 5 constant
(ΔA, Δφ) grid, built as `ShootingTeacher.solve` builds it, plus its two shrink copies
(fractions 0 and 0.5) of the grid's last point — 22 candidate fields over the 2 s
horizon. `FieldEvaluator` turns them into per-candidate models (own servo gains) and
servo-target sequences (`FieldEvaluator.controls`); the same inputs then go through

* ``rollout``: one ``mujoco.rollout.rollout`` call, one `MjData` (nthread=1: the
  calling thread, no pool) — what `FieldEvaluator.evaluate` does;
* ``python_loop``: per candidate ``mj_setState`` (FULLPHYSICS) and the captured warm
  start, then per physics step ``data.ctrl[:] = u`` and ``mj_step`` and ``mj_getState``
  into the same (B, nstep, nstate) array — what rollout does in C;
* ``python_loop_per_tick``: the same with one ``mj_step(nstep=substeps)`` per control
  tick (the targets are constant over a tick) and the state kept once a tick, as the
  closed-loop rig steps;
* ``evaluate``: the whole `FieldEvaluator.evaluate` call (gait pipeline, gains, rollout,
  scoring), for scale.

Each is run ``--repeats`` times and the fastest counts, on wall clock
(``perf_counter``) and on process CPU time (``process_time``): single thread, so CPU
time is the cost on one core when other jobs pre-empt it. The final states of the
three physics paths are compared (max abs difference; ``tests/test_rollout_equivalence.py``
asserts they agree to 1e-9).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/rollout.py [--repeats 3] [--save]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import math
import platform
import time

import mujoco
import numpy as np
from mujoco import rollout

from snakeop.control.fixed import fixed_serpenoid
from snakeop.core.bounds import CorrectionBounds
from snakeop.core.contract import SceneInfo
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.experiments.bench import emit, machine_info
from snakeop.experiments.targets import GRID_TEACHER
from snakeop.mpc_baselines.field_basis import FieldBasis, FieldEvaluator, PlantState
from snakeop.mpc_baselines.teacher import bound_coefs

FULL = mujoco.mjtState.mjSTATE_FULLPHYSICS
NOTE = ("shared 2-core development machine: both cores were also running a data-generation job (two worker "
        "processes), so wall-clock figures include pre-emption; process CPU time is the one-core cost")


def grid_batch(basis: FieldBasis, bounds: CorrectionBounds) -> np.ndarray:
    """(22, 3, n_coef): the grid teacher's constant (ΔA, Δφ) grid and two shrink copies."""
    cfg = GRID_TEACHER
    G = np.zeros((len(cfg.grid_amp) * len(cfg.grid_phase), 3, basis.n_coef))
    ba, bp = bounds.amp_rad / basis.scale[0], bounds.phase_rad / basis.scale[1]
    ga, gp = np.meshgrid(np.asarray(cfg.grid_amp) * ba, np.asarray(cfg.grid_phase) * bp, indexing="ij")
    G[:, 0, 0], G[:, 1, 0] = ga.ravel(), gp.ravel()
    G = bound_coefs(G, basis, bounds)
    S = bound_coefs(np.array([f * G[-1] for f in cfg.shrink_fractions]), basis, bounds)
    return np.concatenate([G, S])


def captured_state(fixture: str, clearance: float, warmup_s: float):
    scene = build_scene(SceneParams(fixture=fixture, clearance=clearance, length_m=3.0))
    rig = Rig(scene, sensor_noise=False)
    ctrl = fixed_serpenoid(supervisor=False, projection=False)
    ctrl.reset(SceneInfo(spec=scene.snake))
    obs = rig.observe()
    for _ in range(int(round(warmup_s / scene.snake.control_period_s))):
        rig.apply(ctrl.step(obs))
        obs = rig.observe()
    return scene, PlantState.capture(rig, ctrl.gait, nominal_stiffness_nm_per_rad=ctrl.impedance.k0)


def python_loop(models, data, state: PlantState, ctrl: np.ndarray, out: np.ndarray) -> None:
    """Per physics step: targets, one ``mj_step``, the FULLPHYSICS state into ``out`` (B, nstep, nstate)."""
    set_state, get_state, step = mujoco.mj_setState, mujoco.mj_getState, mujoco.mj_step
    for b, m in enumerate(models):
        set_state(m, data, state.mj_state, FULL)
        data.qacc_warmstart[:] = state.warmstart
        u, o, dctrl = ctrl[b], out[b], data.ctrl
        for t in range(u.shape[0]):
            dctrl[:] = u[t]
            step(m, data)
            get_state(m, data, o[t], FULL)


def python_loop_per_tick(models, data, state: PlantState, ctrl: np.ndarray, substeps: int, out: np.ndarray) -> None:
    """Per control tick: targets, one ``mj_step(nstep=substeps)``, the state into ``out`` (B, n_ticks, nstate)."""
    set_state, get_state, step = mujoco.mj_setState, mujoco.mj_getState, mujoco.mj_step
    for b, m in enumerate(models):
        set_state(m, data, state.mj_state, FULL)
        data.qacc_warmstart[:] = state.warmstart
        u, o, dctrl = ctrl[b, ::substeps], out[b], data.ctrl
        for k in range(u.shape[0]):
            dctrl[:] = u[k]
            step(m, data, nstep=substeps)
            get_state(m, data, o[k], FULL)


def best_of(fn, repeats: int) -> tuple[float, float]:
    """Fastest wall-clock and fastest process-CPU seconds of ``repeats`` calls."""
    wall = cpu = math.inf
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall = min(wall, time.perf_counter() - t0)
        cpu = min(cpu, time.process_time() - c0)
    return wall, cpu


def bench_fixture(fixture: str, *, clearance: float, warmup_s: float, repeats: int) -> dict:
    scene, state = captured_state(fixture, clearance, warmup_s)
    sp = scene.snake
    cfg = GRID_TEACHER
    basis = FieldBasis(n_coef=cfg.n_coef)
    C = grid_batch(basis, CorrectionBounds())
    B = C.shape[0]
    ev = FieldEvaluator(scene, basis=basis, max_batch=B, nthread=1)
    ev.evaluate(state, C, horizon_s=cfg.horizon_s, skip_s=cfg.skip_s)  # sets each candidate's gains; warm-up
    n_ticks = int(round(cfg.horizon_s / sp.control_period_s))
    ctrl = ev.controls(state, ev.joint_corrections(C), n_ticks)
    models = ev.models[:B]
    nstate = mujoco.mj_stateSize(models[0], FULL)
    init = np.tile(state.mj_state, (B, 1))
    warm = np.tile(state.warmstart, (B, 1))
    data = mujoco.MjData(models[0])
    traj = np.empty((B, ctrl.shape[1], nstate))
    loop = np.empty_like(traj)
    tick = np.empty((B, n_ticks, nstate))

    paths = {
        "rollout": lambda: rollout.rollout(models, [data], init, ctrl, initial_warmstart=warm, state=traj),
        "python_loop": lambda: python_loop(models, data, state, ctrl, loop),
        "python_loop_per_tick": lambda: python_loop_per_tick(models, data, state, ctrl, sp.substeps, tick),
        "evaluate": lambda: ev.evaluate(state, C, horizon_s=cfg.horizon_s, skip_s=cfg.skip_s),
    }
    sim_s = B * n_ticks * sp.control_period_s
    out: dict = {"nq": int(models[0].nq), "nv": int(models[0].nv), "candidates": B, "horizon_s": cfg.horizon_s,
                 "physics_steps_per_candidate": int(ctrl.shape[1]), "simulated_s": sim_s}
    for name, fn in paths.items():
        wall, cpu = best_of(fn, repeats)
        out[name] = {"wall_s": round(wall, 4), "cpu_s": round(cpu, 4),
                     "candidate_rollouts_per_s": round(B / wall, 2),
                     "candidate_rollouts_per_cpu_s": round(B / cpu, 2),
                     "sim_s_per_wall_s": round(sim_s / wall, 2), "sim_s_per_cpu_s": round(sim_s / cpu, 2)}
    for name in ("python_loop", "python_loop_per_tick", "evaluate"):
        out[f"{name}_over_rollout_wall"] = round(out[name]["wall_s"] / out["rollout"]["wall_s"], 3)
        out[f"{name}_over_rollout_cpu"] = round(out[name]["cpu_s"] / out["rollout"]["cpu_s"], 3)
    # what the Python loop adds per physics step over rollout's C loop (CPU time; noisy: a difference)
    n_steps = B * ctrl.shape[1]
    out["python_loop_extra_cpu_us_per_step"] = round((out["python_loop"]["cpu_s"] - out["rollout"]["cpu_s"]) / n_steps * 1e6, 2)
    out["rollout_cpu_us_per_step"] = round(out["rollout"]["cpu_s"] / n_steps * 1e6, 2)
    sub = sp.substeps
    out["max_abs_state_diff_loop_vs_rollout"] = float(np.abs(loop - traj).max())
    out["max_abs_state_diff_per_tick_vs_rollout"] = float(np.abs(tick - traj[:, sub - 1::sub]).max())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fixtures", nargs="+", default=["straight", "rubble", "elbow", "tray"])
    ap.add_argument("--clearance", type=float, default=1.4)
    ap.add_argument("--warmup-s", type=float, default=3.0, help="fixed-gait time before the capture")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--note", default=NOTE, help="what else the machine was doing (kept in the JSON)")
    ap.add_argument("--save", action="store_true", help="also write docs/bench/rollout.json")
    args = ap.parse_args()
    if args.repeats < 1:
        ap.error("--repeats must be >= 1")
    machine = machine_info()
    fixtures = {fx: bench_fixture(fx, clearance=args.clearance, warmup_s=args.warmup_s, repeats=args.repeats)
                for fx in args.fixtures}
    out = {
        "benchmark": "rollout",
        "teacher": "GRID_TEACHER",
        "clearance": args.clearance,
        "warmup_s": args.warmup_s,
        "repeats": args.repeats,
        "threads": 1,
        "fixtures": fixtures,
        "min_python_loop_over_rollout_cpu": min(v["python_loop_over_rollout_cpu"] for v in fixtures.values()),
        "max_python_loop_over_rollout_cpu": max(v["python_loop_over_rollout_cpu"] for v in fixtures.values()),
        "note": args.note,
        "mujoco": mujoco.__version__,
        "python": platform.python_version(),
        "load_avg_1min_at_end": os.getloadavg()[0],
    }
    emit("rollout", out, machine=machine, save=args.save)


if __name__ == "__main__":
    main()
