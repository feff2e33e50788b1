"""Benchmark the snake dynamics: CasADi SX vs Pinocchio vs generated C; prints ONE JSON object.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/dynamics.py``

Per-call times (µs) include the Python call overhead; ``*_mapped_us`` divide a single call
of ``fn.map(B)`` over B states (DM inputs) by B, i.e. the evaluation cost without Python
in the loop. The casadi Python wrapper costs ~60 µs per call, which dominates per-call times.
Generated C is built with the system gcc (-O2), cached under ~/.cache/snakeop/casadi.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402
import pinocchio as pin  # noqa: E402

from snakeop.experiments.bench import emit, machine_info  # noqa: E402
from snakeop.dynamics import casadi_dynamics as cd  # noqa: E402
from snakeop.dynamics import contact as ct  # noqa: E402
from snakeop.dynamics.pinocchio_model import build_pinocchio_model  # noqa: E402
from snakeop.dynamics.scene import SceneParams, build_scene  # noqa: E402
from snakeop.core.spec import SnakeSpec  # noqa: E402

BATCH = 2000


def _time_us(fn, *args, repeat: int = 2000) -> float:
    for _ in range(50):
        fn(*args)
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(repeat // 5):
            fn(*args)
        best = min(best, (time.perf_counter() - t0) / (repeat // 5))
    return best * 1e6


def _mapped_us(fn: ca.Function, args: list[np.ndarray]) -> float:
    fm = fn.map(BATCH)
    args = [ca.DM(x) for x in args]  # time the evaluation, not numpy -> DM conversion
    fm(*args)
    t0 = time.perf_counter()
    for _ in range(5):
        fm(*args)
    return (time.perf_counter() - t0) / 5 / BATCH * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--save", action="store_true", help="also write docs/bench/dynamics.json")
    save = ap.parse_args().save
    machine = machine_info()
    spec = SnakeSpec()
    n = 3 + spec.n_joints
    rng = np.random.default_rng(0)
    q, v, a = rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.normal(size=n)
    Q, V, A = (rng.uniform(-1, 1, (n, BATCH)) for _ in range(3))

    t0 = time.perf_counter()
    f_rnea = cd.rnea_fn(spec)
    f_M = cd.mass_matrix_fn(spec)
    build_s = time.perf_counter() - t0
    qs, vs, as_ = (ca.SX.sym(x, n) for x in "qva")
    x = ca.vertcat(qs, vs, as_)
    f_jac = ca.Function("rnea_jac", [qs, vs, as_], [ca.jacobian(f_rnea(qs, vs, as_), x)])

    model, _ = build_pinocchio_model(spec)
    data = model.createData()

    scene = build_scene(SceneParams(fixture="elbow", clearance=1.2), spec)
    q_c = np.zeros(n)
    q_c[0] = spec.body_length_m + 0.06 - spec.radius_m
    pts = cd.point_states(q_c, np.zeros(n), cd.capsule_points(spec, per_link=1), spec)[0]
    walls = ct.select_walls(scene.walls, pts, margin_m=0.1)
    f_contact = ca.Function("contact_tau", [qs, vs], [ct.snake_contact_tau(qs, vs, spec, mu_floor=0.45,
                                                                          walls=walls)])

    out: dict = {
        "machine": platform.processor() or platform.machine(),
        "casadi": ca.__version__,
        "pinocchio": pin.__version__,
        "nq": n,
        "build_rnea_and_M_s": round(build_s, 3),
        "rnea_n_nodes": f_rnea.n_nodes(),
        "rnea_n_instructions": f_rnea.n_instructions(),
        "mass_matrix_n_nodes": f_M.n_nodes(),
        "rnea_jacobian_n_nodes": f_jac.n_nodes(),
        "contact_tau_n_nodes": f_contact.n_nodes(),
        "contact_walls_selected": int(len(walls)),
        "contact_points": len(cd.capsule_points(spec)),
        "casadi_rnea_us": _time_us(f_rnea, q, v, a),
        "casadi_rnea_mapped_us": _mapped_us(f_rnea, [Q, V, A]),
        "pinocchio_rnea_us": _time_us(pin.rnea, model, data, q, v, a),
        "pinocchio_crba_us": _time_us(pin.crba, model, data, q),
        "casadi_mass_matrix_us": _time_us(f_M, q),
        "casadi_rnea_jacobian_us": _time_us(f_jac, q, v, a),
        "casadi_rnea_jacobian_mapped_us": _mapped_us(f_jac, [Q, V, A]),
        "numpy_rnea_batched_us_per_state": _time_us(cd.rnea, Q.T, V.T, A.T, spec, repeat=20) / BATCH,
        "casadi_contact_tau_us": _time_us(f_contact, q_c, v),
    }
    if shutil.which("gcc"):
        key = cd.spec_hash(spec)
        c_rnea = cd.compile_function(f_rnea, key=key)
        c_jac = cd.compile_function(f_jac, key=key)
        c_contact = cd.compile_function(f_contact, key=key)  # the walls are in the serialisation
        out.update(
            codegen_rnea_us=_time_us(c_rnea, q, v, a),
            codegen_rnea_mapped_us=_mapped_us(c_rnea, [Q, V, A]),
            codegen_rnea_jacobian_us=_time_us(c_jac, q, v, a),
            codegen_rnea_jacobian_mapped_us=_mapped_us(c_jac, [Q, V, A]),
            codegen_contact_tau_us=_time_us(c_contact, q_c, v),
            codegen_max_abs_diff=float(np.abs(np.array(c_rnea(q, v, a)) - np.array(f_rnea(q, v, a))).max()),
        )
    emit("dynamics", {k: (round(val, 3) if isinstance(val, float) else val) for k, val in out.items()},
         machine=machine, save=save)


if __name__ == "__main__":
    main()
