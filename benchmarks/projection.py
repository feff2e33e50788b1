"""Latency of the OSQP command projection; prints ONE JSON object.

A random-walk closed loop of ``--ticks`` control ticks (after ``--warmup`` ticks):
the desired command is a serpenoid whose amplitude loosely follows what a random-walk
passage width allows (so the clearance binds on a fraction of ticks), with joint
noise and occasional spikes; the measured angles lag the command like an impedance
servo; the gains random-walk inside the spec's ranges; 5 % of ticks have no width
estimate. The inputs are generated first and replayed, so only ``project`` is timed
(``time.perf_counter_ns``, single thread, garbage collector paused while timing).

Reported (microseconds), for the deployed default (the exact active-set method, OSQP
as its fallback): p50, p99, max and mean over all ticks, the same over the ticks a
solver actually ran, its iteration (piece) percentiles, how ticks were solved, the
fallback count, and the largest deviation from the same QPs solved by OSQP to 1e-9;
then the same loop with the closed-form shortcut off (every tick through the solver),
and with OSQP alone (``solver="osqp"``). Goal: p99 <= 100 us.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/projection.py [--ticks 5000] [--warmup 500] [--seed 0] [--save]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import dataclasses
import gc
import platform
import time

import numpy as np
import osqp

from snakeop.experiments.bench import emit, machine_info
from snakeop.core.spec import SnakeSpec
from snakeop.control.projection import CommandProjector, ProjectionConfig, lateral_offsets

GOAL_P99_US = 100.0


def make_ticks(spec: SnakeSpec, n_ticks: int, seed: int) -> list[dict]:
    """Pre-generate the closed-loop inputs (the loop uses the unconstrained clip as its plant command)."""
    rng = np.random.default_rng(seed)
    n, dt = spec.n_joints, spec.control_period_s
    lim = spec.joint_limit_rad
    i = np.arange(n)
    omega, lag = spec.gait.omega_rad_s, spec.gait.phase_lag_rad
    k_lo, k_hi = spec.actuator.stiffness_range_nm_per_rad
    c_lo, c_hi = spec.actuator.damping_range_nms_per_rad
    kappa = 3.0  # passage width / diameter, random-walks in [1.4, 4.5]
    amp = spec.gait.amplitude_rad
    k = np.full(n, spec.actuator.stiffness_nm_per_rad)
    c = np.full(n, spec.actuator.damping_nms_per_rad)
    q = np.zeros(n)
    q_cmd = np.zeros(n)
    jac0 = lateral_offsets(np.zeros(n), spec.link_length_m)[1]
    ticks = []
    for t in range(n_ticks):
        kappa = float(np.clip(kappa + rng.normal(0, 0.03), 1.4, 4.5))
        w = kappa * spec.diameter_m
        # The "controller" aims for the amplitude whose (linearised) envelope fits the
        # passage, with a +-25 % error, so the clearance binds on a fraction of ticks.
        shape = np.sin(omega * t * dt + lag * i)
        half = np.abs(jac0 @ shape).max()
        fit = (w - spec.diameter_m) / (2 * max(half, 1e-6))
        amp = float(np.clip(0.8 * amp + 0.2 * fit * rng.uniform(0.75, 1.25), 0.05, 0.9))
        q_des = np.clip(amp * shape + rng.normal(0, 0.01, n), -1.5, 1.5)
        if rng.random() < 0.02:
            q_des[rng.integers(n)] += rng.normal(0, 0.4)  # spike
        k = np.clip(k + rng.normal(0, 0.2, n), k_lo, k_hi)
        c = np.clip(c + rng.normal(0, 0.004, n), c_lo, c_hi)
        q_old = q
        q = np.clip(q + 0.5 * (q_cmd - q) + rng.normal(0, 0.003, n), -lim - 0.05, lim + 0.05)
        qd = (q - q_old) / dt
        ticks.append(dict(q_des=q_des, q=q, qd=qd, q_prev=q_cmd, stiffness=k, damping=c,
                          w_est=None if rng.random() < 0.05 else w))  # fmt: skip
        rate = spec.actuator.speed_limit_rad_s * dt
        q_cmd = np.clip(np.clip(q_des, q_cmd - rate, q_cmd + rate), -lim, lim)
    return ticks


def run(spec: SnakeSpec, cfg: ProjectionConfig, ticks: list[dict], warmup: int,
        reference: list[np.ndarray] | None = None, clock=time.perf_counter_ns) -> dict:  # fmt: skip
    """Time ``project`` over the ticks after ``warmup`` with ``clock`` (a ``*_ns`` clock)."""
    pr = CommandProjector(spec, config=cfg)
    for tk in ticks[:warmup]:
        pr.project(**tk)
    pr.reset()
    timed = ticks[warmup:]
    dts = np.empty(len(timed))
    sources, iters, cmds = [], [], []
    gc.collect()
    gc.disable()
    try:
        for j, tk in enumerate(timed):
            t0 = clock()
            res = pr.project(**tk)
            dts[j] = clock() - t0
            sources.append(res.source)
            iters.append(res.iterations)
            cmds.append(res.q_cmd)
    finally:
        gc.enable()
    us = dts / 1e3
    src = np.asarray(sources)
    it = np.asarray(iters)
    ran = src != "closed_form"  # a solver ran (the active-set method, OSQP, or OSQP's fallback)

    def stats(a: np.ndarray) -> dict:
        if a.size == 0:
            return {}
        return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max()),
                "mean": float(a.mean()), "n": int(a.size)}  # fmt: skip

    err = {}
    if reference is not None:
        e = np.array([np.abs(a - b).max() for a, b in zip(cmds, reference)])
        err = {"max_abs_err_vs_tight_rad": float(e.max()), "p99_abs_err_vs_tight_rad": float(np.percentile(e, 99))}
    return {
        **{k: v for k, v in stats(us).items() if k != "n"},
        **err,
        "n_fallbacks": int(pr.n_fallbacks),
        "sources": {s: int((src == s).sum()) for s in ("closed_form", "osqp", "active_set", "fallback")},
        "solver_ticks_us": stats(us[ran]),
        "closed_form_ticks_us": stats(us[~ran]),
        "solver_iterations": {"p50": float(np.percentile(it[ran], 50)), "p99": float(np.percentile(it[ran], 99)),
                            "max": int(it[ran].max())} if ran.any() else {},  # fmt: skip
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=5000)
    ap.add_argument("--warmup", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--save", action="store_true", help="also write docs/bench/projection.json")
    args = ap.parse_args()
    machine = machine_info()
    spec = SnakeSpec()
    ticks = make_ticks(spec, args.ticks + args.warmup, args.seed)
    cfg = ProjectionConfig()  # the deployed default: the exact active-set method, OSQP as its fallback
    osqp_cfg = dataclasses.replace(cfg, solver="osqp")
    # Accuracy reference: OSQP solved to 1e-9 (untimed).
    tight = CommandProjector(spec, config=dataclasses.replace(osqp_cfg, eps_abs=1e-9, eps_rel=1e-9,
                                                              max_iter=100_000))
    for tk in ticks[: args.warmup]:
        tight.project(**tk)
    tight.reset()
    reference = [tight.project(**tk).q_cmd for tk in ticks[args.warmup :]]
    main_run = run(spec, cfg, ticks, args.warmup, reference)
    off = run(spec, dataclasses.replace(cfg, closed_form_shortcut=False), ticks, args.warmup, reference)
    admm = run(spec, osqp_cfg, ticks, args.warmup, reference)
    # The same two on this thread's CPU time: other jobs on a shared machine pre-empt the
    # loop, which wall-clock percentiles include (the clock call itself adds ~1 us).
    cpu = {k: run(spec, c, ticks, args.warmup, None, clock=time.thread_time_ns)
           for k, c in (("active_set", cfg), ("osqp", osqp_cfg))}
    cpu = {k: {s: v[s] for s in ("p50", "p99", "max", "mean")} | {"solver_ticks_us": v["solver_ticks_us"]}
           for k, v in cpu.items()}
    out = {
        "benchmark": "projection",
        "unit": "us",
        "ticks": args.ticks,
        "warmup": args.warmup,
        "seed": args.seed,
        "solver": cfg.solver,
        **main_run,
        "goal_p99_us": GOAL_P99_US,
        "meets_goal": bool(main_run["p99"] <= GOAL_P99_US),
        "shortcut_off": off,
        "osqp": {**admm, "meets_goal": bool(admm["p99"] <= GOAL_P99_US)},
        "thread_cpu_time": cpu,
        "config": cfg.to_dict(),
        "osqp_version": osqp.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "load_avg_1min": os.getloadavg()[0],
        "threads": 1,
    }
    emit("projection", out, machine=machine, save=args.save)


if __name__ == "__main__":
    main()
