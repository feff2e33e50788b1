"""Campaign throughput: prints one JSON object.

Runs one fixed small campaign, the ``paper`` preset's settings (60 s time limit, 1 m
exit, its scenario space) cut to 6 scenarios × the controllers fixed and impedance
(12 traversals), three ways into fresh stores: inline (1 worker), a local process
pool of 2 workers, and Ray with 2 workers on a local instance (if ``ray`` imports).
Wall times include starting the pool (spawned workers import MuJoCo), not Ray's
``ray.init``, which is reported on its own.

Extrapolation to the full ``paper`` preset on this machine: 280 scenarios × the
controllers registered now, each trial taking the mean wall time per trial of the
2-worker run (so it assumes the 12-trial sample's mix of outcomes, hence of simulated
durations, is representative; learned controllers cost more per step than these two).
An upper bound assumes every trial runs to its 60 s limit at the 1-worker rate of wall
seconds per simulated second, divided by the 2-worker speed-up.

Ray's overhead per task is its 2-worker wall time minus the local pool's, divided by the
trials (``ray.init`` excluded, reported as ``init_s``).

The load average is read first and reported beside the speed-up: on a shared machine
other jobs take cores from the 2-worker run, so the script flags a start under load
(1-minute load average >= half the cores) as not measuring scaling.

Usage: ``python benchmarks/campaign.py [--no-ray] [--scenarios 6] [--save]``
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

from snakeop.experiments.campaign import preset, run_campaign  # noqa: E402
from snakeop.experiments.bench import emit, machine_info  # noqa: E402
from snakeop.analysis.store import ResultsStore  # noqa: E402
from snakeop.control.registry import CONTROLLERS  # noqa: E402

N_SCENARIOS = 6
CONTROLLERS_BENCH = ("fixed", "impedance")
PAPER_SCENARIOS = 280


def _run(tmp: Path, tag: str, n_scenarios: int = N_SCENARIOS, **kw) -> dict:
    cfg = preset("paper", name="bench", n_scenarios=n_scenarios, controllers=CONTROLLERS_BENCH,
                 store_path=str(tmp / f"{tag}.sqlite"), out_dir=str(tmp / tag), traces=False, **kw)
    t0 = time.perf_counter()
    res = run_campaign(cfg)
    wall = time.perf_counter() - t0
    with ResultsStore(cfg.store_path) as st:
        rows = st.rows()
    sim = sum(float(r["sim_duration_s"]) for r in rows)
    return {"wall_s": wall, "n_trials": res.n_new, "errors": len(res.errors), "sim_s": sim,
            "trial_wall_s_sum": sum(float(r["trial_wall_s"]) for r in rows),
            "outcomes": sorted({str(r["failure_mode"]) or "success" for r in rows})}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--no-ray", action="store_true", help="skip the Ray run")
    ap.add_argument("--scenarios", type=int, default=N_SCENARIOS, help="scenarios (× 2 controllers)")
    ap.add_argument("--save", action="store_true", help="also write docs/bench/campaign.json")
    args = ap.parse_args()
    use_ray = not args.no_ray
    machine = machine_info()
    load0 = os.getloadavg()[0]
    ncpu = os.cpu_count() or 1
    out: dict = {"benchmark": "campaign", "cpu_count": ncpu, "loadavg_1min_at_start": load0,
                 "loaded_at_start": bool(load0 >= 0.5 * ncpu),
                 "trials": args.scenarios * len(CONTROLLERS_BENCH),
                 "settings": f"paper preset, {args.scenarios} scenarios × (fixed, impedance), time limit 60 s, exit 1 m"}
    if out["loaded_at_start"]:
        out["note"] = (f"1-minute load average {load0:.2f} on {ncpu} cores at start: other jobs share the cores, "
                       "so the 2-worker speed-up understates scaling")
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        one = _run(tmp, "w1", args.scenarios, workers=1)
        two = _run(tmp, "w2", args.scenarios, workers=2)
        out["local_1_worker"] = one
        out["local_2_workers"] = two
        out["speedup_local_2_vs_1"] = one["wall_s"] / two["wall_s"]
        out["loadavg_1min_after_local_runs"] = os.getloadavg()[0]
        if use_ray:
            try:
                from snakeop.experiments.parallel import RayBackend

                t0 = time.perf_counter()
                be = RayBackend(None, workers=2, init_kwargs={"include_dashboard": False, "log_to_driver": False})
                init_s = time.perf_counter() - t0
                try:
                    cfg = preset("paper", name="bench", n_scenarios=args.scenarios, controllers=CONTROLLERS_BENCH,
                                 store_path=str(tmp / "ray.sqlite"), out_dir=str(tmp / "ray"), traces=False,
                                 backend="ray", workers=2)
                    t0 = time.perf_counter()
                    res = run_campaign(cfg, backend=be)
                    wall = time.perf_counter() - t0
                finally:
                    be.close()
                out["ray_2_workers"] = {"wall_s": wall, "init_s": init_s, "n_trials": res.n_new,
                                        "errors": len(res.errors)}
                out["speedup_ray_2_vs_local_1"] = one["wall_s"] / wall
                # Ray's cost per task beyond the local pool's, both with 2 workers, after
                # ray.init (reported as init_s): the extra wall time over the trials run
                out["ray_overhead_per_task_s"] = (wall - two["wall_s"]) / max(res.n_new, 1)
            except ImportError as exc:
                out["ray_2_workers"] = f"skipped: {exc}"
    n_ctrl = len(CONTROLLERS())
    n_paper = PAPER_SCENARIOS * n_ctrl
    per_trial_2 = two["wall_s"] / max(two["n_trials"], 1)
    wall_per_sim_1 = one["trial_wall_s_sum"] / max(one["sim_s"], 1e-9)
    out["paper_extrapolation"] = {
        "controllers": CONTROLLERS(),
        "trials": n_paper,
        "estimate_h_2_workers": n_paper * per_trial_2 / 3600,
        "upper_bound_h_2_workers": n_paper * 60.0 * wall_per_sim_1 / out["speedup_local_2_vs_1"] / 3600,
        "wall_s_per_simulated_s_1_worker": wall_per_sim_1,
        "assumption": "estimate: the 12-trial sample's mean wall time per trial at 2 workers; upper bound: every "
                      "trial runs its full 60 s at the 1-worker rate, divided by the 2-worker speed-up",
    }
    emit("campaign", out, machine=machine, save=args.save)


if __name__ == "__main__":
    main()
