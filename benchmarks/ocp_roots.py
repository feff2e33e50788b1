"""Which root of each implicit step the two shooting rollouts land on, on seeded fields.

    OMP_NUM_THREADS=1 python benchmarks/ocp_roots.py [--fields 8] [--save]   # docs/bench/ocp_roots.json

On the κ 1.4 straight state of `benchmarks/targets.py` (captured at 3 s), the one-stage
shooting objective J(c) of the nominal (c = 0) and of seeded fields c ~ U(−0.3, 0.3)
(rng 0), evaluated by both rollouts (`OCPConfig.rollout`) from cold: the CasADi graph
(undamped Newton from the previous step's root) and the numeric rollout (damped Newton
with its trust region). Per field: both objectives and their worst step residuals; the
summary counts the fields on which they agree (|ΔJ| < 1e-8) and, where they do not, which
is lower. A step equation with a second, far root (a thin wall passed through) shows as a
disagreement with one objective far above the other. Also the time of one objective and
gradient evaluation by each rollout at fields next to the nominal (median and p90 of 20).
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


def run(n_fields: int, n_timing: int = 20) -> dict:
    label, scene, state = state_set(2)[1]
    teachers = {r: OCPTeacher(scene, config=TeacherConfig(horizon_s=4.0),
                              ocp=OCPConfig(method="single_shooting", anneal=((0.01, 5e-4),), rollout=r),
                              **around(state)) for r in ("graph", "numeric")}
    eps, smooth = teachers["graph"].ocp.anneal[-1]
    rng = np.random.default_rng(0)
    nc = teachers["graph"].model.nc
    rows = []
    for i in range(n_fields):
        c = np.zeros(nc) if i == 0 else rng.uniform(-0.3, 0.3, nc)
        row = {"field": i}
        for r, T in teachers.items():
            if T._shooter is not None:
                T._shooter._warm = None  # cold: no roots of an earlier field
            P, _, _ = T.parameters(state, c[:T.model.n_field].reshape(3, -1), eps=eps, smooth=smooth)
            f, rmax = (float(v) for v in T._shoot_eval(c, P, grad=False)[:2])
            row[r] = {"objective": f, "max_residual": rmax}
        row["agree"] = abs(row["graph"]["objective"] - row["numeric"]["objective"]) < 1e-8
        rows.append(row)
    off = [r for r in rows if not r["agree"]]
    # the cost of one objective-and-gradient evaluation at the nominal, after a first one
    # (for the numeric rollout: from the previous evaluation's roots, as inside a solve)
    eval_ms = {}
    for r, T in teachers.items():
        P, _, _ = T.parameters(state, np.zeros((3, T.basis.n_coef)), eps=eps, smooth=smooth)
        T._shoot_eval(np.zeros(nc), P, grad=True)
        ts = []
        for k in range(n_timing):
            t0 = time.perf_counter()
            T._shoot_eval(np.full(nc, 1e-4 * (k + 1)), P, grad=True)
            ts.append(time.perf_counter() - t0)
        eval_ms[r] = {"median": 1e3 * float(np.median(ts)), "p90": 1e3 * float(np.percentile(ts, 90))}
    return {"state": label, "n_fields": n_fields, "n_agree": len(rows) - len(off),
            "n_numeric_lower": sum(r["numeric"]["objective"] < r["graph"]["objective"] for r in off),
            "eval_with_gradient_ms": eval_ms, "rows": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--fields", type=int, default=8)
    ap.add_argument("--save", action="store_true", help="also write docs/bench/ocp_roots.json")
    a = ap.parse_args()
    if a.fields < 1:
        raise SystemExit("error: --fields must be >= 1")
    machine = machine_info()
    emit("ocp_roots", run(a.fields), machine=machine, save=a.save)


if __name__ == "__main__":
    main()
