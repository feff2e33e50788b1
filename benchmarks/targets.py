"""Teacher benchmarks: OCP solve time / convergence, and label quality in MuJoCo.

    python benchmarks/targets.py --mode timing [--n 10]   # solve-time table (one JSON object)
    python benchmarks/targets.py --mode labels [--n 10]   # MuJoCo check: OCP vs shooting teacher

``timing``: per OCP variant (IPOPT L-BFGS / exact Hessian, with and without generated C
code, fatrop if it runs) the median and p90 solve time per sample (warm-started from the
previous sample, the MuJoCo check excluded), the convergence rate, samples per minute
per core, and the one-off build time; plus the shooting teacher's numbers.

``labels``: on a seeded set of states (straight κ 1.2/1.4/1.8, elbow 1.4, tray 1.4; the
fixed gait run for 3 or 5 s) both teachers solve with the same `TeacherConfig`, so the
MuJoCo check (nominal gait and best constant amplitude over the same horizon) is the
same; prints the fraction of accepted labels and the margins (m) per teacher.

Single thread (the machine is shared): OMP_NUM_THREADS=1.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from snakeop.experiments.bench import emit, machine_info  # noqa: E402
from snakeop.dynamics.scene import SceneParams, build_scene  # noqa: E402
from snakeop.mpc_baselines.ocp import OCPConfig, OCPTeacher, sample_plant_state  # noqa: E402
from snakeop.mpc_baselines.teacher import ShootingTeacher, TeacherConfig  # noqa: E402

SCENES = (("straight", 1.2), ("straight", 1.4), ("straight", 1.8), ("elbow", 1.4), ("tray", 1.4))


def state_set(n: int) -> list[tuple[str, object, object]]:
    """n seeded (name, scene, state) triples cycling over SCENES, captures at 3 s / 5 s."""
    out = []
    scenes = {}
    for i in range(n):
        fx, kap = SCENES[i % len(SCENES)]
        t_s = 3.0 if (i // len(SCENES)) % 2 == 0 else 5.0
        key = (fx, kap)
        if key not in scenes:
            scenes[key] = build_scene(SceneParams(fixture=fx, clearance=kap, length_m=1.5))
        sc = scenes[key]
        out.append((f"{fx}_k{kap}_t{t_s:g}", sc, sample_plant_state(sc, t_s=t_s, seed=i)))
    return out


def around(state) -> dict:
    """The OCP's gait template and nominal stiffness from the gait a state was captured with
    (`sample_plant_state`'s default: the tuned nominal)."""
    return {"gait_template": state.gait, "nominal_stiffness_nm_per_rad": state.nominal_stiffness_nm_per_rad}


def _stats(times: list[float], conv: list[bool]) -> dict:
    t = np.asarray(times)
    med = float(np.median(t)) if t.size else float("nan")
    return {"median_s": med, "p90_s": float(np.percentile(t, 90)) if t.size else float("nan"),
            "converged": float(np.mean(conv)) if conv else float("nan"),
            "samples_per_min_per_core": 60.0 / med if med > 0 else float("nan"), "n": int(t.size)}


def run_timing(n: int, variants: list[str]) -> dict:
    states = state_set(n)
    cfg = TeacherConfig(horizon_s=4.0)
    table = {
        "ipopt_lbfgs_codegen": dict(hessian="limited-memory", codegen=True),
        "ipopt_lbfgs_sx": dict(hessian="limited-memory", codegen=False),
        "ipopt_exact_sx": dict(hessian="exact", codegen=False),
        "ipopt_exact_codegen": dict(hessian="exact", codegen=True),
        "fatrop_exact_sx": dict(solver="fatrop", hessian="exact", codegen=False),
    }
    out: dict = {"n_states": n, "machine_note": "2 shared CPU cores, single thread"}
    for name in variants:
        if name == "shooting":
            times, conv = [], []
            teachers = {}
            for _, sc, st in states:
                T = teachers.setdefault(id(sc), ShootingTeacher(sc, config=cfg))
                r = T.solve(st, check=False)
                times.append(r.solve_time_s)
                conv.append(r.converged)
            out["shooting"] = _stats(times, conv)
            continue
        kw = table[name]
        try:
            teachers = {}
            times, conv, build = [], [], []
            status = {}
            for _, sc, st in states:
                if id(sc) not in teachers:
                    teachers[id(sc)] = OCPTeacher(sc, config=cfg, ocp=OCPConfig(**kw), **around(st))
                    build.append(teachers[id(sc)].build_time_s)
                r = teachers[id(sc)].solve(st, check=False)
                times.append(r.solve_time_s)
                conv.append(r.converged)
                status[r.status] = status.get(r.status, 0) + 1
            out[name] = {**_stats(times, conv), "build_s_first": build[0], "build_s_median": float(np.median(build)),
                         "status_counts": status}
        except Exception as exc:  # report a variant that does not run, keep the others
            out[name] = {"error": f"{type(exc).__name__}: {str(exc)[:300]}"}
        print(json.dumps({name: out[name]}), file=sys.stderr, flush=True)
    return out


def run_labels(n: int, ocp_kw: dict, *, shooting: bool = True) -> dict:
    states = state_set(n)
    cfg = TeacherConfig(horizon_s=4.0)
    rows = []
    ocps, shoots = {}, {}
    for name, sc, st in states:
        o = ocps.setdefault(id(sc), OCPTeacher(sc, config=cfg, ocp=OCPConfig(**ocp_kw), **around(st)))
        ro = o.solve(st)
        rs = shoots.setdefault(id(sc), ShootingTeacher(sc, config=cfg)).solve(st) if shooting else None
        row = {"state": name,
               "ocp": {"status": ro.status, "accepted": ro.check.accepted, "margin_m": ro.check.margin_m,
                       "progress_m": ro.check.progress_label, "model_speed_m_s": ro.speed_m_s,
                       "time_s": ro.solve_time_s, "solve_only_s": ro.extra.get("solve_only_s"),
                       "iterations": ro.iterations, "coefs": np.round(ro.coefs, 3).tolist()},
               "shooting": {"status": rs.status, "accepted": rs.check.accepted, "margin_m": rs.check.margin_m,
                            "progress_m": rs.check.progress_label, "time_s": rs.solve_time_s} if rs else None,
               "nominal_m": ro.check.progress_nominal, "best_const_m": ro.check.progress_best_const,
               "check_horizon_s": ro.check.horizon_s}
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)

    def summ(key):
        acc = [r[key]["accepted"] for r in rows]
        mar = [r[key]["margin_m"] for r in rows]
        return {"accepted_fraction": float(np.mean(acc)), "median_margin_m": float(np.median(mar)),
                "mean_margin_m": float(np.mean(mar)), "median_time_s": float(np.median([r[key]["time_s"] for r in rows]))}

    return {"n_states": n, "ocp_config": ocp_kw, "ocp": summ("ocp"), "shooting": summ("shooting") if shooting else None,
            "ocp_converged": float(np.mean([r["ocp"]["status"] == "solved" for r in rows])), "rows": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--mode", choices=("timing", "labels"), default="timing")
    ap.add_argument("--n", type=int, default=10)
    ap.add_argument("--variants", default="ipopt_lbfgs_codegen,ipopt_lbfgs_sx,ipopt_exact_sx,fatrop_exact_sx,shooting")
    ap.add_argument("--ocp", default="{}", help="OCPConfig overrides as JSON (labels mode)")
    ap.add_argument("--no-shooting", action="store_true", help="labels mode: OCP only")
    ap.add_argument("--save", action="store_true", help="also write docs/bench/targets_<mode>.json")
    a = ap.parse_args()
    machine = machine_info()
    t0 = time.perf_counter()
    if a.mode == "timing":
        out = run_timing(a.n, [v for v in a.variants.split(",") if v])
    else:
        out = run_labels(a.n, json.loads(a.ocp), shooting=not a.no_shooting)
    out["wall_s"] = time.perf_counter() - t0
    emit(f"targets_{a.mode}", out, machine=machine, save=a.save)


if __name__ == "__main__":
    main()
