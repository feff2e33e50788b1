"""Golden hashes of short traversals' logs, recorded before the per-tick speed work.

``traversal_logs.json`` holds one SHA-256 per log array (timing columns excluded: they
are wall clock) of a few short closed-loop traversals that go through every per-tick
path the speed work touched: the rig's apply/observe/truth and motor model, the loop's
logging, the gait pipeline (supervisor, corrected gait, impedance map, the projection's
box and closed-form path), with disturbances that write commands, physics and sensors; then the projection
benchmark's ticks (OSQP and the active-set method) and the per-tick components on
random inputs that reach their rare branches (`component_hashes`). The hashes were
recorded from the code of commit 76e012e, before the round-2 speed changes, so
``tests/test_bench_golden.py`` proves the logs are bit-identical after them.
The ``head_offset`` column (b_0, added to the loop's log later) is all zeros in these
cases, none of which steers; its hashes were added beside the others, which did not change.
Regenerate only when behaviour is meant to change (a new MuJoCo version, a new default):

    PYTHONPATH=src python tests/golden/traversal_logs.py --write
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
from pathlib import Path

import numpy as np

from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.control.projection import CommandProjector, ProjectionConfig
from snakeop.control.impedance_baseline import ImpedanceGains
from snakeop.control.nominal import open_space_nominal
from snakeop.control.registry import make_controller
from snakeop.control.supervisor import SafetySupervisor
from snakeop.core.spec import SnakeSpec
from snakeop.dynamics.actuator import MotorModel
from snakeop.dynamics.disturbances import ActuatorHeating, DisabledModule, LoadPush, Spikes, YawImpulse
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.serpenoid import CorrectedGait, ImpedanceMap, SerpenoidParams

GOLDEN = Path(__file__).with_suffix(".json")
TIMING_KEYS = ("step_time", "time_field", "time_inference", "time_projection")


def cases() -> dict[str, dict]:
    """Name -> scene, controller, disturbances, duration of each recorded traversal."""
    return {
        "straight_fixed": dict(scene=dict(fixture="straight", clearance=1.4, length_m=2.0),
                               controller="fixed", disturbances=(), time_limit_s=2.0),
        "rubble_impedance": dict(scene=dict(fixture="rubble", clearance=1.2, length_m=2.0),
                                 controller="impedance",
                                 disturbances=(YawImpulse(start_s=0.5, end_s=0.8),
                                               LoadPush(start_s=1.0, end_s=1.3)),
                                 time_limit_s=2.0),
        "elbow_gano": dict(scene=dict(fixture="elbow", clearance=1.2, length_m=2.0),
                           controller="gano",
                           disturbances=(ActuatorHeating(extra_heat_w=20.0),
                                         Spikes(channel="pressure", rate_hz=4.0),
                                         DisabledModule(start_s=1.0, link=4, mode="dead_sensor")),
                           time_limit_s=3.0),
        "tray_gano_locked": dict(scene=dict(fixture="tray", clearance=1.05, length_m=2.0),
                                 controller="gano",
                                 disturbances=(DisabledModule(start_s=0.5, link=6, mode="locked"),),
                                 time_limit_s=2.0),
    }


def log_hashes(case: dict) -> dict[str, str]:
    scene = build_scene(SceneParams(**case["scene"]))
    rig = Rig(scene, seed=3, disturbances=case["disturbances"])
    # the open-space default nominal the hashes were recorded with (the shipped tuned gait
    # is a separate choice of operating point, not a change of the code path)
    kw = {"nominal": open_space_nominal(scene.snake)}
    if case["controller"] == "impedance":  # the gains the hashes were recorded with (before their re-tuning)
        kw["gains"] = ImpedanceGains(g_k=2.0, g_a=0.8, load_threshold=0.2, tau_s=0.4)
    ctrl = make_controller(case["controller"], scene.snake, **kw)
    tr = run_traversal(rig, ctrl, config=LoopConfig(time_limit_s=case["time_limit_s"]), seed=3)
    out = {k: hashlib.sha256(np.ascontiguousarray(v).tobytes()).hexdigest()
           for k, v in sorted(tr.log.items()) if k not in TIMING_KEYS}
    out["_energy_j"] = repr(tr.meta["energy_j"])
    out["_n_ticks"] = str(len(tr.log["t"]))
    return out


def projection_hashes(solver: str, n_ticks: int = 1500) -> dict[str, str]:
    """Hashes of the commands, sources and iteration counts of the projection benchmark's ticks.

    The ticks come from ``benchmarks/projection.py`` (a random walk in which the clearance
    binds on about a third of the ticks, so OSQP and the active-set method really run).
    """
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
    try:
        import projection as bench_projection  # the benchmark script's tick generator
    finally:
        sys.path.pop(0)
    spec = SnakeSpec()
    pr = CommandProjector(spec, config=ProjectionConfig(solver=solver))
    res = [pr.project(**tk) for tk in bench_projection.make_ticks(spec, n_ticks, 0)]
    h = lambda b: hashlib.sha256(b).hexdigest()  # noqa: E731
    return {"q_cmd": h(np.stack([r.q_cmd for r in res]).tobytes()),
            "source": h(" ".join(r.source for r in res).encode()),
            "slack": h(np.stack([r.slack for r in res]).tobytes()),
            "lateral_m": h(np.stack([np.full(spec.n_links + 1, np.nan) if r.lateral_m is None else r.lateral_m
                                     for r in res]).tobytes()),
            "half_width_m": h(np.array([np.nan if r.half_width_m is None else r.half_width_m
                                        for r in res]).tobytes()),
            "iterations": h(np.array([r.iterations for r in res], dtype=np.int64).tobytes()),
            "_n_solved": str(sum(r.source != "closed_form" for r in res))}


def component_hashes(n_ticks: int = 1500) -> dict[str, str]:
    """The per-tick components on random inputs that reach their rare branches.

    The gait beyond its saturation knee, NaN and inf corrections and amplitude scales;
    impedance corrections and stiffness scales with NaN/inf; the supervisor with
    currents and pressures over its thresholds and NaN joints/strips; the projection's
    box with zero stiffness and repaired (non-finite) inputs; the motor model warming.
    """
    rng = np.random.default_rng(11)
    spec = SnakeSpec()
    n, ns, dt = spec.n_joints, len(spec.strip_names), spec.control_period_s

    def noisy(size, scale, p_bad=0.03):
        x = rng.normal(0.0, scale, size)
        bad = rng.random(size) < p_bad
        x[bad] = rng.choice([np.nan, np.inf, -np.inf], int(bad.sum()))
        return x

    nominal = SerpenoidParams.from_spec(spec)
    gaits = (CorrectedGait(spec, nominal),  # stays inside sat's knee
             CorrectedGait(spec, dataclasses.replace(nominal, amplitude_rad=0.85)))  # often beyond it
    imp = ImpedanceMap(spec)
    sup = SafetySupervisor(spec)
    motor = MotorModel(spec.actuator, n)
    proj = CommandProjector(spec, config=ProjectionConfig(solver="osqp"))  # the solver these were recorded with
    rows: dict[str, list] = {k: [] for k in ("gait", "impedance", "supervisor", "projection", "motor")}
    for t in range(n_ticks):
        bias = 0.4 if (t // 200) % 2 else 0.0  # alternate spells beyond and inside the knee
        scale = None if t % 3 else noisy(n, 0.5) + 0.5
        for gait in gaits:
            q = gait.step(dt, noisy(n, 0.3) + bias, noisy(n, 0.5), amp_scale=scale)
            rows["gait"] += [q, gait.qd_ff, gait.saturating]
        k, c = imp.gains(noisy(n, 1.0), None if t % 2 else noisy(n, 2.0))
        rows["impedance"] += [k, c]
        k0, c0 = imp.gains(float(rng.normal()), float(rng.normal()))
        rows["impedance"].append(np.array([k0, c0]))
        act = sup.step(t * dt, current_norm=np.abs(noisy(n, 0.7)), pressure_norm=np.abs(noisy(ns, 0.6)),
                       progress=float(rng.uniform(-0.2, 1.0)))
        rows["supervisor"] += [act.amp_scale, act.stiffness_scale, np.array([act.active])]
        stiff = np.abs(noisy(n, 20.0, 0.02))
        stiff[rng.random(n) < 0.1] = 0.0
        r = proj.project(q_des=noisy(n, 0.6, 0.01), q=noisy(n, 0.5, 0.01), qd=noisy(n, 1.0, 0.01),
                         q_prev=q, stiffness=stiff, damping=np.abs(noisy(n, 0.1, 0.01)),
                         w_est=float(rng.uniform(0.05, 0.3)) if t % 4 else None)
        rows["projection"] += [r.q_cmd, r.box_lo, r.box_hi, r.torque_lo, r.torque_hi, r.slack,
                               np.array([r.repaired, r.iterations])]
        tau, qd = rng.normal(0.0, 2.0, n), rng.normal(0.0, 2.0, n)
        motor.extra_heat_w[:] = 10.0 if (t // 100) % 2 else 0.0
        lim = motor.torque_limit()
        power, i = motor.electrical_power(tau, qd)
        motor.advance(i, dt)
        rows["motor"] += [lim, power, i, motor.current(tau, qd), motor.temp_c, motor.resistance_ohm(),
                          motor.torque_per_amp()]
    h = lambda arrs: hashlib.sha256(b"".join(np.asarray(a, dtype=float).tobytes() for a in arrs)).hexdigest()  # noqa: E731
    return {k: h(v) for k, v in rows.items()}


def all_hashes() -> dict[str, dict[str, str]]:
    got = {name: log_hashes(c) for name, c in cases().items()}
    got.update({f"projection_{s}": projection_hashes(s) for s in ("osqp", "active_set")})
    got["components"] = component_hashes()
    return got


def main() -> int:
    got = all_hashes()
    if "--write" in sys.argv:
        GOLDEN.write_text(json.dumps(got, indent=1, sort_keys=True) + "\n")
        return 0
    want = json.loads(GOLDEN.read_text())
    bad = [(n, k) for n in want for k in want[n] if got[n].get(k) != want[n][k]]
    print("OK" if not bad else f"differ: {bad}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
