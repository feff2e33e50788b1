"""The CasADi OCP's two methods on the same states: solve time, convergence, objective, MuJoCo check.

    python benchmarks/ocp.py [--n 10] [--save]      # docs/bench/ocp.json

Methods (`OCPConfig.method`), each with generated C code and the default objective:

* ``transcription``: direct transcription, exact-Hessian IPOPT (the default);
* ``single_shooting``: single shooting in the field's coefficients, L-BFGS-B, the same two
  annealing stages, the numeric rollout (`snakeop.mpc_baselines.shooting`: damped Newton
  warm-started from the last rollout's roots, the adjoint gradient);
* ``single_shooting_1stage``: the same with only the sharp annealing stage;
* ``single_shooting_1stage_graph``: the same with the CasADi graph's rollout (rootfinders in
  one graph, CasADi's derivatives), the round-8 implementation;
* ``single_shooting_1stage_it100``: ``single_shooting_1stage`` with 100 L-BFGS-B iterations
  a stage instead of 60.

States: `benchmarks/targets.py`'s seeded set (straight κ 1.2/1.4/1.8, elbow 1.4, tray 1.4;
the fixed gait run for 3 or 5 s); one teacher per scene and method, so a scene's second
state is warm-started from its first (``warm_start``). Per method: median and p90 of the
solve time (MuJoCo check excluded), the converged share, the objective of its label on
one common function (the single-shooting objective at the sharp annealing stage, so the
methods are compared on the same model and terms; lower is better) and the MuJoCo check
(accepted share, median margin in m). Single thread: OMP_NUM_THREADS=1.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))
from targets import around, state_set  # noqa: E402

from snakeop.experiments.bench import emit, machine_info  # noqa: E402
from snakeop.mpc_baselines.ocp import OCPConfig, OCPTeacher  # noqa: E402
from snakeop.mpc_baselines.teacher import TeacherConfig  # noqa: E402

METHODS = {
    "transcription": OCPConfig(),
    "single_shooting": OCPConfig(method="single_shooting"),
    "single_shooting_1stage": OCPConfig(method="single_shooting", anneal=((0.01, 5e-4),)),
    "single_shooting_1stage_graph": OCPConfig(method="single_shooting", anneal=((0.01, 5e-4),), rollout="graph"),
    "single_shooting_1stage_it100": OCPConfig(method="single_shooting", anneal=((0.01, 5e-4),), max_iter=100),
}
#: the common objective every label is scored on: the graph's rollout at the sharp stage
JUDGE = OCPConfig(method="single_shooting", rollout="graph")


def run(n: int, methods: list[str]) -> dict:
    states = state_set(n)
    cfg = TeacherConfig(horizon_s=4.0)
    judges: dict = {}  # one single-shooting teacher per scene: the common objective
    rows: dict = {m: [] for m in methods}
    for name in methods:
        teachers: dict = {}
        for label, sc, st in states:
            first = id(sc) not in teachers
            if first:
                teachers[id(sc)] = OCPTeacher(sc, config=cfg, ocp=METHODS[name], **around(st))
            if id(sc) not in judges:
                judges[id(sc)] = OCPTeacher(sc, config=cfg, ocp=JUDGE, **around(st))
            T, J = teachers[id(sc)], judges[id(sc)]
            r = T.solve(st)
            eps, smooth = J.ocp.anneal[-1]
            P, _, _ = J.parameters(st, r.coefs, eps=eps, smooth=smooth)
            f_common = float(J._shoot_eval(r.coefs.ravel(), P, grad=False)[0])
            row = {"state": label, "warm_start": not first, "status": r.status, "converged": r.converged,
                   "solve_s": r.extra["solve_only_s"], "iterations": r.iterations, "n_evals": r.n_evals,
                   "objective": f_common, "accepted": r.check.accepted, "margin_m": r.check.margin_m,
                   "model_speed_m_s": r.speed_m_s, "build_s": T.build_time_s if first else None}
            rows[name].append(row)
            print(f"{name} {label}: {r.status} {row['solve_s']:.2f} s f={f_common:.4f} "
                  f"accepted={r.check.accepted}", file=sys.stderr, flush=True)
    out: dict = {"n_states": n, "teacher_config": {"horizon_s": cfg.horizon_s}, "methods": {}}
    ref = {r["state"]: r["objective"] for r in rows.get("transcription", [])}
    for name, rr in rows.items():
        t = np.array([r["solve_s"] for r in rr])
        summ = {"median_solve_s": float(np.median(t)), "p90_solve_s": float(np.percentile(t, 90)),
                "median_solve_warm_s": float(np.median([r["solve_s"] for r in rr if r["warm_start"]] or [np.nan])),
                "converged": float(np.mean([r["converged"] for r in rr])),
                "accepted": float(np.mean([r["accepted"] for r in rr])),
                "median_margin_m": float(np.median([r["margin_m"] for r in rr])),
                "mean_objective": float(np.mean([r["objective"] for r in rr])),
                "median_build_s": float(np.median([r["build_s"] for r in rr if r["build_s"] is not None]))}
        if ref and name != "transcription":
            d = np.array([r["objective"] - ref[r["state"]] for r in rr])
            summ["objective_minus_transcription"] = {"mean": float(d.mean()), "max": float(d.max()),
                                                     "share_not_worse_1e-3": float(np.mean(d <= 1e-3))}
        out["methods"][name] = {**summ, "rows": rr}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=10)
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--save", action="store_true", help="also write docs/bench/ocp.json")
    a = ap.parse_args()
    methods = [m for m in a.methods.split(",") if m]
    bad = [m for m in methods if m not in METHODS]
    if bad or a.n < 1:
        print(f"error: unknown methods {bad} (known: {', '.join(METHODS)}) or --n < 1", file=sys.stderr)
        raise SystemExit(2)
    machine = machine_info()
    t0 = time.perf_counter()
    out = run(a.n, methods)
    out["wall_s"] = time.perf_counter() - t0
    emit("ocp", out, machine=machine, save=a.save)


if __name__ == "__main__":
    main()
