"""Benchmarks shared by ``benchmarks/*.py`` and ``snakeop bench`` (each returns one JSON-able dict).

Kept results: every benchmark script takes ``--save``; it calls `machine_info` when it
starts (so the load average is the one the run began under) and `emit` at the end, which
prints the one JSON object and, with ``save=True``, writes it with the machine
description to ``docs/bench/<name>.json``. ``docs/results.md`` cites those files (see
``tests/test_bench_docs.py`` for the convention).
"""

from __future__ import annotations

import datetime as _dt
import importlib.metadata
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from snakeop.control.fixed import OpenLoopSerpenoid
from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.core.spec import SnakeSpec
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.experiments.validation import energy_balance

__all__ = ["bench_sim", "bench_sim_levers", "machine_info", "emit", "bench_dir", "MACHINE_KEYS"]

#: The keys of the machine description every saved benchmark carries.
MACHINE_KEYS = ("cpu_model", "cpu_count", "loadavg_at_start", "python", "versions", "git_commit", "date_utc")


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _git_commit(root: Path) -> str:
    """HEAD of the checkout the benchmark ran from, ``-dirty`` when tracked files outside ``docs/`` differ.

    ``docs/`` is left out: the kept results and the pages citing them are written after
    the run they describe, and do not change what a benchmark measures.
    """
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no", "--",
                                ".", ":(exclude)docs"],
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return head + ("-dirty" if dirty else "")


def _repo_root() -> Path:
    return Path(__file__).resolve().parents[3]  # src/snakeop/experiments/bench.py -> the checkout


def bench_dir() -> Path:
    """Where saved results go: ``docs/bench`` of this source checkout."""
    return _repo_root() / "docs" / "bench"


def machine_info() -> dict:
    """Describe the machine and software now (call at the start of a benchmark).

    Returns cpu model, logical cores, the 1/5/15-minute load average at this moment,
    the Python version, the installed versions of mujoco, torch, osqp, numpy,
    the git commit of the source checkout and the UTC date.
    """
    versions = {}
    for dist in ("mujoco", "torch", "osqp", "numpy"):
        try:  # package metadata: no import, so no import-time side effects in the benchmark
            versions[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            versions[dist] = None
    return {
        "cpu_model": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "loadavg_at_start": [round(x, 2) for x in os.getloadavg()],
        "python": platform.python_version(),
        "versions": versions,
        "git_commit": _git_commit(_repo_root()),
        "date_utc": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }


def emit(name: str, result: dict, *, machine: dict, save: bool, indent: int | None = None,
         out_dir: Path | None = None) -> Path | None:
    """Print ``result`` (with ``machine`` under ``"machine"``) as one JSON object; keep it if ``save``.

    Args:
        name: benchmark name, the file stem (``docs/bench/<name>.json``).
        result: the benchmark's JSON-able figures.
        machine: `machine_info()` taken when the benchmark started.
        save: also write the object to ``out_dir / f"{name}.json"``.
        out_dir: defaults to `bench_dir()`.

    Returns:
        The written path, or None when not saving.
    """
    if not name.isidentifier():
        raise ValueError(f"benchmark name {name!r} must be an identifier (it names a file)")
    obj = {**result, "machine": machine}
    text = json.dumps(obj, indent=indent)
    print(text)
    if not save:
        return None
    d = Path(out_dir) if out_dir is not None else bench_dir()
    d.mkdir(parents=True, exist_ok=True)
    path = d / f"{name}.json"
    path.write_text(json.dumps(obj, indent=1) + "\n", encoding="utf-8")
    print(f"saved {path}", file=sys.stderr)
    return path


def _tick_profile(d, rig, make_controller, cfg, bare_s: float, repeats: int) -> dict:
    """Per control tick (microseconds): where the closed loop's time goes.

    Physics parts come from MuJoCo's own timers of the bare replay ``d`` (constraint
    solve, collision, the rest of the step). ``repeats`` more closed-loop runs are made
    with the rig's ``apply``/``observe``/``truth`` wrapped in timers (on the instance,
    restored after) and the fastest counts; ``apply`` beyond the bare physics is the
    plant's Python actuation, the controller step comes from the loop's own log, and
    the remainder of the tick is the loop's logging and referee. All parts come from
    one run, so they add up to its tick.
    """
    import mujoco

    T = mujoco.mjtTimer
    step = d.timer[T.mjTIMER_STEP].duration
    solve = d.timer[T.mjTIMER_CONSTRAINT].duration
    coll = d.timer[T.mjTIMER_POS_COLLISION].duration
    spent = {"apply": 0.0, "observe": 0.0, "truth": 0.0}
    clock = time.perf_counter
    best: tuple | None = None

    def timed(name, fn):
        def call(*a, **kw):
            t0 = clock()
            r = fn(*a, **kw)
            spent[name] += clock() - t0
            return r
        return call

    for name in spent:
        setattr(rig, name, timed(name, getattr(rig, name)))
    try:
        for _ in range(repeats):
            for name in spent:
                spent[name] = 0.0
            t0 = clock()
            tr = run_traversal(rig, make_controller(), config=cfg)
            wall = clock() - t0
            if best is None or wall < best[0]:
                best = (wall, dict(spent), tr)
    finally:
        for name in spent:
            delattr(rig, name)
    wall, spent, tr = best
    n = tr.log["t"].shape[0]
    us = 1e6 / n
    bare = bare_s * us
    ctrl_us = float(np.sum(tr.log["step_time"])) * us
    apply_py = spent["apply"] * us - bare
    rest = wall * us - spent["apply"] * us - (spent["observe"] + spent["truth"]) * us - ctrl_us
    return {
        "tick_us": round(wall * us, 1),
        "physics_us": round(bare, 1),
        "physics_constraint_solve_us": round(bare * solve / step, 1),
        "physics_collision_us": round(bare * coll / step, 1),
        "physics_other_us": round(bare * (step - solve - coll) / step, 1),
        "rig_apply_python_us": round(apply_py, 1),
        "rig_observe_us": round(spent["observe"] * us, 1),
        "rig_truth_us": round(spent["truth"] * us, 1),
        "controller_us": round(ctrl_us, 1),
        "loop_logging_referee_us": round(rest, 1),
    }


def bench_sim(*, duration_s: float = 20.0, fixtures: tuple[str, ...] = ("straight", "elbow", "rubble", "tray"),
              clearance: float = 1.4, repeats: int = 3) -> dict:
    """Closed-loop real-time factor per fixture, and its cost over bare physics.

    For each fixture: run the 80 Hz Python loop with the nominal gait for
    ``duration_s`` of simulated time (no early stop), then replay the same command
    sequence through bare ``mj_step`` calls (one C call of ``substeps`` steps per tick,
    nothing else) on the same model. Reports real-time factors and their ratio.
    Single process; MuJoCo is single-threaded here. Each of the two is run ``repeats``
    times and the fastest run counts (the runs are deterministic, so the spread is
    other jobs taking the core: on a shared machine the minimum is the cost).
    """
    import mujoco


    out: dict = {"benchmark": "sim", "duration_s": duration_s, "clearance": clearance,
                 "python": platform.python_version(), "mujoco": mujoco.__version__, "cpu_count": os.cpu_count(),
                 "repeats": repeats, "fixtures": {}}
    cfg = LoopConfig(time_limit_s=duration_s, jam_window_s=duration_s * 2, jam_eps_m=1e-9)
    for fx in fixtures:
        scene = build_scene(SceneParams(fixture=fx, clearance=clearance, length_m=5.0))
        rig = Rig(scene, seed=0)
        # warm-up: one short run so imports and caches do not count
        run_traversal(rig, OpenLoopSerpenoid(), config=LoopConfig(time_limit_s=0.5, jam_window_s=1.0))
        loop_s = loop_cpu = math.inf
        for _ in range(repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            tr = run_traversal(rig, OpenLoopSerpenoid(), config=cfg)
            loop_s = min(loop_s, time.perf_counter() - t0)
            loop_cpu = min(loop_cpu, time.process_time() - c0)
        sim_s = float(tr.log["t"][-1])
        ctrl = tr.log["q_cmd"]
        rig.reset(seed=0)  # restores the nominal gains in the model
        m = rig.model
        n = rig.spec.substeps
        ncon = nefc = iters = 0
        bare_s = bare_cpu = math.inf
        for _ in range(repeats):
            d = mujoco.MjData(m)
            t0, c0 = time.perf_counter(), time.process_time()
            for k in range(ctrl.shape[0]):
                d.ctrl[:] = ctrl[k]
                mujoco.mj_step(m, d, nstep=n)
            bare_s = min(bare_s, time.perf_counter() - t0)
            bare_cpu = min(bare_cpu, time.process_time() - c0)
        # untimed: contact statistics along the same replay
        d2 = mujoco.MjData(m)
        for k in range(ctrl.shape[0]):
            d2.ctrl[:] = ctrl[k]
            mujoco.mj_step(m, d2, nstep=n)
            ncon += d2.ncon
            nefc += d2.nefc
            iters += int(d2.solver_niter[: max(d2.nisland, 1)].max())
        n_ticks = ctrl.shape[0]
        out["fixtures"][fx] = {
            "sim_s": sim_s,
            "loop_wall_s": round(loop_s, 4),
            "bare_wall_s": round(bare_s, 4),
            "real_time_factor": round(sim_s / loop_s, 2),
            "bare_real_time_factor": round(sim_s / bare_s, 2),
            "loop_over_bare": round(loop_s / bare_s, 3),
            # the same on this process's CPU time: what one core gives when other jobs
            # pre-empt it (wall-clock figures above include the time it was taken away)
            "loop_cpu_s": round(loop_cpu, 4),
            "bare_cpu_s": round(bare_cpu, 4),
            "real_time_factor_cpu": round(sim_s / loop_cpu, 2),
            "bare_real_time_factor_cpu": round(sim_s / bare_cpu, 2),
            "loop_over_bare_cpu": round(loop_cpu / bare_cpu, 3),
            "profile": {**_tick_profile(d, rig, OpenLoopSerpenoid, cfg, bare_s, repeats),
                        "mean_contacts": round(ncon / n_ticks, 1), "mean_constraint_rows": round(nefc / n_ticks, 1),
                        "mean_solver_iterations": round(iters / n_ticks, 2), "nv": int(m.nv), "ngeom": int(m.ngeom)},
        }
    rtf = [v["real_time_factor"] for v in out["fixtures"].values()]
    ratio = [v["loop_over_bare"] for v in out["fixtures"].values()]
    out["min_real_time_factor"] = float(np.min(rtf))
    out["max_loop_over_bare"] = float(np.max(ratio))
    out["min_real_time_factor_cpu"] = float(np.min([v["real_time_factor_cpu"] for v in out["fixtures"].values()]))
    out["max_loop_over_bare_cpu"] = float(np.max([v["loop_over_bare_cpu"] for v in out["fixtures"].values()]))
    out["goal"] = {"real_time_factor": ">= 20", "loop_over_bare": "<= 1.5"}
    return out


def bench_sim_levers(*, duration_s: float = 6.0, fixtures: tuple[str, ...] = ("straight", "elbow", "rubble"),
                     clearance: float = 1.4, repeats: int = 2) -> dict:
    """Solver and collision options measured on bare physics: speed and trajectory change.

    The commands of a closed-loop nominal-gait run (``duration_s``) are replayed through
    bare ``mj_step`` calls on the fixture's model as built (the reference) and with one
    option changed at a time. Per lever: process-CPU-time speed relative to the dense
    constraint Jacobian (the model before this project switched to sparse) and to the
    reference, and the largest distance of the head link's origin from the reference
    trajectory over the run (m). An option that changes the physics by more than
    round-off needs the physics validation to accept it; one that does not is free.
    """
    import mujoco

    S, J, C = mujoco.mjtSolver, mujoco.mjtJacobian, mujoco.mjtCone
    D, E = mujoco.mjtDisableBit, mujoco.mjtEnableBit
    levers: dict[str, dict] = {
        "as_built": {},
        "dense_jacobian": {"jacobian": J.mjJAC_DENSE},
        "tolerance_1e-6": {"tolerance": 1e-6},
        "ls_iterations_5": {"ls_iterations": 5},
        "solver_cg": {"solver": S.mjSOL_CG},
        "solver_pgs": {"solver": S.mjSOL_PGS},
        "newton_iterations_3": {"iterations": 3},
        "newton_iterations_4": {"iterations": 4},
        "newton_iterations_6": {"iterations": 6},
        # a coarser step: 3 substeps per 12.5 ms tick (4.17 ms) instead of 4 (3.125 ms)
        "timestep_3_substeps": {"_substeps": 3},
        "pyramidal_cone": {"cone": C.mjCONE_PYRAMIDAL},
        "sensors_off": {"disableflags": D.mjDSBL_SENSOR},
        "islands_off": {"disableflags": D.mjDSBL_ISLAND},
        "warmstart_off": {"disableflags": D.mjDSBL_WARMSTART},
        "parent_filter_off": {"disableflags": D.mjDSBL_FILTERPARENT},
        "sleep": {"enableflags": E.mjENBL_SLEEP},
    }
    out: dict = {"benchmark": "sim_levers", "duration_s": duration_s, "clearance": clearance, "repeats": repeats,
                 "fixtures": {}}
    for fx in fixtures:
        scene = build_scene(SceneParams(fixture=fx, clearance=clearance, length_m=5.0))
        rig = Rig(scene, seed=0)
        tr = run_traversal(rig, OpenLoopSerpenoid(),
                           config=LoopConfig(time_limit_s=duration_s, jam_window_s=2 * duration_s, jam_eps_m=1e-9))
        ctrl = tr.log["q_cmd"]
        rig.reset(seed=0)
        m, n, xy = rig.model, rig.spec.substeps, rig.root_qadr[:2]
        rows, ref = {}, None
        for name, change in levers.items():
            change, nsub = _lever_options(change, rig.spec)
            saved = {k: getattr(m.opt, k) for k in change}
            for k, v in change.items():
                setattr(m.opt, k, (saved[k] | v) if k.endswith("flags") else v)
            try:
                cpu = math.inf
                for _ in range(repeats):
                    d = mujoco.MjData(m)
                    path = np.empty((ctrl.shape[0], 2))
                    c0 = time.process_time()
                    for k in range(ctrl.shape[0]):
                        d.ctrl[:] = ctrl[k]
                        mujoco.mj_step(m, d, nstep=nsub)
                        path[k] = d.qpos[xy]
                    cpu = min(cpu, time.process_time() - c0)
            finally:
                for k, v in saved.items():
                    setattr(m.opt, k, v)
            if ref is None:
                ref = path
            dev = float(np.nanmax(np.linalg.norm(path - ref, axis=1))) if np.isfinite(path).all() else float("inf")
            rows[name] = {"cpu_s": round(cpu, 4), "head_deviation_m": dev}
        for r in rows.values():
            r["speed_vs_dense"] = round(rows["dense_jacobian"]["cpu_s"] / r["cpu_s"], 3)
            r["speed_vs_as_built"] = round(rows["as_built"]["cpu_s"] / r["cpu_s"], 3)
        out["fixtures"][fx] = {"nv": int(m.nv), "levers": rows}
    # The physics validation's energy balance (tests/test_physics.py asks for a relative
    # residual < 5e-4) under each lever that changes the integration, as built first.
    spec = SnakeSpec()
    out["energy_balance_relative_error"] = {}
    for name in ("as_built", "newton_iterations_3", "newton_iterations_4", "newton_iterations_6", "tolerance_1e-6",
                 "timestep_3_substeps"):
        opts, nsub = _lever_options(levers[name], spec)
        sp = spec if nsub == spec.substeps else SnakeSpec(physics_dt_s=spec.control_period_s / nsub)
        opts.pop("timestep", None)  # the spec carries the step (and the rig its substeps)
        out["energy_balance_relative_error"][name] = energy_balance(duration_s=3.0, spec=sp,
                                                                    options=opts)["relative_error"]
    out["energy_balance_goal"] = 5e-4
    return out


def _lever_options(change: dict, spec: SnakeSpec) -> tuple[dict, int]:
    """A lever's ``mjOption`` fields and physics substeps per control tick.

    ``_substeps`` (default: the spec's) changes the step too: ``timestep`` becomes the
    control period over the substeps.
    """
    opts = dict(change)
    nsub = opts.pop("_substeps", spec.substeps)
    if nsub != spec.substeps:
        opts["timestep"] = spec.control_period_s / nsub
    return opts, nsub
