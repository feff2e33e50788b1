"""Per-call CPU cost of the closed loop's Python parts, each timed alone: prints one JSON object.

Where the per-tick Python goes, without the physics: the rig's `observe` and `truth`,
the loop's logging of one tick, the drive's motor model (torque limit, electrics,
heating, the observed current), and the gait pipeline's parts inside a GANO step
(`sanitise`, the progress proxy, `SafetySupervisor.step`, `CorrectedGait.step`,
`ImpedanceMap.gains`, `CommandProjector.project` on closed-form and on solver ticks, and
`lateral_offsets`, the clearance rows' offsets and Jacobian inside every such tick).
The rig parts are timed at a state 200 ticks into a nominal-gait run in the κ = 1.4
straight pipe; the pipeline parts replay the exact arguments each part received in a
GANO traversal of the κ = 1.2 elbow (shipped width-48 checkpoint, fast backend), and
the projection replays the projection benchmark's ticks. Each figure is the fastest of
``--repeats`` passes of process CPU time, in microseconds per call.

Runs against any checkout of the package on ``PYTHONPATH`` (e.g. the commit before a
change, with ``--save-as NAME`` to keep it beside the current one).

    OMP_NUM_THREADS=1 python benchmarks/tick_parts.py [--repeats 5] [--save] [--save-as tick_parts]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

import snakeop.control.loop as loop  # noqa: E402
from snakeop.control.fixed import OpenLoopSerpenoid  # noqa: E402
from snakeop.core.contract import SceneInfo  # noqa: E402
from snakeop.core.spec import SnakeSpec  # noqa: E402
from snakeop.control.projection import CommandProjector, _kinematics_tables, lateral_offsets  # noqa: E402
from snakeop.dynamics.rig import Rig  # noqa: E402
from snakeop.dynamics.scene import SceneParams, build_scene  # noqa: E402
from snakeop.experiments.bench import emit, machine_info  # noqa: E402
from snakeop.operator.policies import asset_checkpoint, gano  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import projection as projection_bench  # noqa: E402  (the projection benchmark's tick generator)


def _best_us(calls, repeats: int) -> float:
    """Fastest pass (process CPU time) over ``calls`` (a list of zero-argument callables), us per call."""
    best = float("inf")
    for _ in range(repeats):
        c0 = time.process_time()
        for f in calls:
            f()
        best = min(best, time.process_time() - c0)
    return round(best / len(calls) * 1e6, 2)


def rig_parts(repeats: int, n_calls: int = 3000) -> dict:
    scene = build_scene(SceneParams(fixture="straight", clearance=1.4, length_m=5.0))
    rig = Rig(scene, seed=0)
    sp = rig.spec
    drv = OpenLoopSerpenoid()
    drv.reset(SceneInfo(spec=sp))
    obs = rig.observe()
    for _ in range(200):
        cmd = drv.step(obs)
        rig.apply(cmd)
        obs = rig.observe()
    tr = rig.truth()
    log = loop._alloc(n_calls, sp.n_joints, sp.n_links, len(sp.strip_names), True)
    timing = {"field": 0.0, "inference": 0.0, "projection": 0.0}
    if hasattr(loop, "_recorder"):
        rec = loop._recorder(log, True)
        record = lambda: rec(5, tr, cmd, rig, obs, 1e-5, timing)  # noqa: E731
    else:  # the loop before its recorder (round 1)
        record = lambda: loop._record(log, 5, tr, cmd, rig, obs, 1e-5, timing)  # noqa: E731
    motor = rig.motor
    tau, dsl = rig.data.actuator_force, rig.joint_dadr

    def motor_tick():  # what one tick asks of the motor model, in the rig's order
        motor.torque_limit()
        qd = rig.data.qvel[dsl]
        _, i = motor.electrical_power(tau, qd)
        motor.advance(i, sp.control_period_s)
        motor.current(tau, qd)

    out = {}
    for name, f in (("observe", rig.observe), ("truth", rig.truth), ("loop_record", record),
                    ("motor_model_tick", motor_tick)):
        out[name] = _best_us([f] * n_calls, repeats)
    return out


def pipeline_parts(repeats: int, n_ticks: int = 1200) -> dict:
    scene = build_scene(SceneParams(fixture="elbow", clearance=1.2, length_m=3.0))
    rig = Rig(scene, seed=0)
    drv = OpenLoopSerpenoid()
    drv.reset(SceneInfo(spec=scene.snake))
    obs = [rig.observe()]
    for _ in range(n_ticks):
        rig.apply(drv.step(obs[-1]))
        obs.append(rig.observe())
    ckpt = str(asset_checkpoint("gano_w48"))
    ctrl = gano(scene.snake, checkpoint=ckpt, backend="fast")
    ctrl.reset(SceneInfo(spec=scene.snake))
    parts = {"sanitise": (ctrl, "sanitise"), "progress_proxy": (ctrl, "_progress_proxy"),
             "supervisor_step": (ctrl.supervisor, "step"), "gait_step": (ctrl.gait, "step"),
             "impedance_gains": (ctrl.impedance, "gains")}
    calls = {k: [] for k in parts}
    for key, (obj, attr) in parts.items():
        fn = getattr(obj, attr)

        def spy(*a, _fn=fn, _key=key, **kw):
            calls[_key].append((a, kw))
            return _fn(*a, **kw)

        setattr(obj, attr, spy)
    for o in obs:
        ctrl.step(o)
    fresh = gano(scene.snake, checkpoint=ckpt, backend="fast")  # replay on an untouched pipeline
    fresh.reset(SceneInfo(spec=scene.snake))
    out = {}
    for key, (obj, attr) in parts.items():
        target = {"sanitise": fresh, "progress_proxy": fresh, "supervisor_step": fresh.supervisor,
                  "gait_step": fresh.gait, "impedance_gains": fresh.impedance}[key]
        fn = getattr(target, attr)
        out[key] = _best_us([lambda a=a, kw=kw: fn(*a, **kw) for a, kw in calls[key]], repeats)
    # the projection, on the projection benchmark's ticks, split by how the tick was solved
    spec = SnakeSpec()
    ticks = projection_bench.make_ticks(spec, 2000, 0)
    pr = CommandProjector(spec)
    src = [pr.project(**tk).source for tk in ticks]
    for kind, sel in (("closed_form", [t for t, s in zip(ticks, src) if s == "closed_form"]),
                      ("solver", [t for t, s in zip(ticks, src) if s != "closed_form"])):
        pr2 = CommandProjector(spec)
        out[f"projection_{kind}_tick"] = _best_us([lambda t=t: pr2.project(**t) for t in sel], repeats)
    # inside every tick with a width estimate: the lateral offsets and their Jacobian
    tables = _kinematics_tables(spec.n_joints)
    out["projection_lateral_offsets"] = _best_us(
        [lambda q=t["q"]: lateral_offsets(q, spec.link_length_m, _mask=tables) for t in ticks], repeats)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5, help="passes per part; the fastest counts")
    ap.add_argument("--save", action="store_true", help="also write docs/bench/<save-as>.json")
    ap.add_argument("--save-as", default="tick_parts", help="file stem of the kept result (default tick_parts)")
    a = ap.parse_args()
    machine = machine_info()
    out = {"benchmark": "tick_parts", "unit": "us per call (process CPU time, fastest pass)", "repeats": a.repeats,
           "rig": rig_parts(a.repeats), "pipeline": pipeline_parts(a.repeats)}
    emit(a.save_as, out, machine=machine, save=a.save)


if __name__ == "__main__":
    main()
