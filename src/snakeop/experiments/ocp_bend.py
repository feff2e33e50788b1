"""The curvature channel in the CasADi OCP, stage by stage, against the MuJoCo grid teacher.

Issue 13's point 4 asks for teacher labels whose OCP and MuJoCo stages optimise the
curvature channel together with ΔA, Δφ and Δk. Along steering traversals (`Traversal`:
the privileged rule drives, or a student on-policy) every capture is labelled three ways,
from the same `PlantState`:

* ``ocp``: `OCPTeacher` with ``OCPConfig(bend=True)``: the bend gain g on the rule's bend
  and the (3 × n_coef) field, optimised on the smooth Pinocchio/CasADi model with the
  calibrated contact law (warm-started along the traversal from the previous solve);
* ``ocp+polish``: `OCPTeacher.polish`, the MuJoCo line search from the rule to the OCP's
  proposal (what the MuJoCo stage adds to the OCP);
* ``grid``: `BendTeacher`, MuJoCo alone over gains × constant (ΔA, Δφ, Δk) (the
  teacher without the OCP stage).

Every label is checked on the same continuation the searches did not score (twice the
search horizon, from the state, no skip), so the summary compares the three by the same
numbers: progress of the label against the rule's bend on the nominal wave and no bend,
the accepted share by the bend teacher's rule (label >= both) and by issue 11's margin
(label >= both + 1 cm), solve time per label, the OCP's converged share, and how often
the OCP's gain agrees with the grid's (both above the rule's, both at or below).
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from snakeop.core.errors import check_positive
from snakeop.core.provenance import code_version, package_versions, write_json_atomic
from snakeop.dynamics.passage import PassageParams
from snakeop.dynamics.scene import SceneParams
from snakeop.experiments.bend_teacher import BendTeacher, BendTeacherConfig, Traversal, run_per_scene
from snakeop.experiments.steer_dagger import scene_kind
from snakeop.mpc_baselines.ocp import OCPConfig, OCPTeacher
from snakeop.mpc_baselines.teacher import TeacherConfig, TeacherResult

__all__ = ["STAGES", "compare_traversal", "run_ocp_bend", "summarise_stages"]

#: The label stages compared per capture (module docstring).
STAGES = ("ocp", "ocp+polish", "grid")
#: Issue 11's acceptance margin over both references (m).
MARGIN_M = 0.01


def _row_from_result(r: TeacherResult) -> dict[str, Any]:
    c = r.check
    return {"gain": r.gain, "coefs": np.asarray(r.coefs).tolist(), "status": r.status,
            "solve_time_s": r.solve_time_s, "iterations": r.iterations,
            "check": {"label_m": c.progress_label, "rule_m": c.progress_rule, "no_bend_m": c.progress_no_bend,
                      "best_const_m": c.progress_best_const, "horizon_s": c.horizon_s},
            **({"lambda": r.extra["polish"]["lambda"]} if "polish" in r.extra else {})}


def compare_traversal(params: SceneParams | PassageParams, *, ocp: OCPConfig = OCPConfig(bend=True),
                      bend: BendTeacherConfig = BendTeacherConfig(), every_s: float = 6.0, warmup_s: float = 3.0,
                      time_limit_s: float = 45.0, driver: str | Path | None = None) -> dict[str, Any]:
    """Drive one scene (`Traversal`) and label each capture by every stage of `STAGES`.

    The OCP teacher scores over the bend teacher's horizon and check (``bend.horizon_s``,
    ``skip_s``, ``check_factor``); its own transcription horizon is ``ocp.horizon_s``.
    """
    check_positive("every_s", every_s)
    if not ocp.bend:
        raise ValueError("compare_traversal needs an OCP with the curvature channel (OCPConfig(bend=True))")
    trav = Traversal(params, driver=driver)
    pipe = trav.pipe
    tc = TeacherConfig(horizon_s=bend.horizon_s, skip_s=bend.skip_s, check_factor=bend.check_factor)
    t0 = time.perf_counter()
    ocp_teacher = OCPTeacher(trav.scene, config=tc, ocp=ocp, gait_template=pipe.gait,
                             nominal_stiffness_nm_per_rad=pipe.impedance.k0)
    build_s = time.perf_counter() - t0
    grid = BendTeacher(trav.scene, config=bend, bounds=pipe.bounds)
    rows = []
    for state, unit in trav.captures(every_s=every_s, warmup_s=warmup_s, time_limit_s=time_limit_s):
        r = ocp_teacher.solve(state, unit_offsets_rad=unit)
        rp = ocp_teacher.polish(state, r, unit_offsets_rad=unit)
        g = grid.solve(state, unit)
        rows.append({"t_s": trav.rig.t, "head_s": float(trav.rig.truth()["head_s"]),
                     "bends": bool(np.max(np.abs(unit)) > 1e-3), "unit_max_rad": float(np.max(np.abs(unit))),
                     "ocp": _row_from_result(r), "ocp+polish": _row_from_result(rp),
                     "grid": {"gain": g.gain, "delta_amp_rad": g.delta_amp_rad, "delta_phase_rad": g.delta_phase_rad,
                              "delta_impedance": g.delta_impedance, "solve_time_s": g.solve_time_s,
                              "check": {"label_m": g.check["label_m"], "rule_m": g.check["rule_m"],
                                        "no_bend_m": g.check["no_bend_m"], "horizon_s": g.check["horizon_s"]}}})
    return {"scene": params.to_dict(), "fixture": scene_kind(params), "driver": trav.driver_name,
            "ocp_build_s": build_s, "labels": rows, "final_head_s": float(trav.rig.truth()["head_s"]),
            "t_s": trav.rig.t}


def _task(task: dict[str, Any]) -> dict[str, Any]:
    res = compare_traversal(task["scene"], ocp=OCPConfig.from_dict(task["ocp"]),
                            bend=BendTeacherConfig.from_dict(task["bend"]), every_s=task["every_s"],
                            warmup_s=task["warmup_s"], time_limit_s=task["time_limit_s"], driver=task["driver"])
    write_json_atomic(Path(task["out"]), res)
    return res


def run_ocp_bend(out: str | Path, scenes: Sequence[SceneParams | PassageParams], *,
                 ocp: OCPConfig = OCPConfig(bend=True), bend: BendTeacherConfig = BendTeacherConfig(),
                 every_s: float = 6.0, warmup_s: float = 3.0, time_limit_s: float = 45.0, workers: int = 2,
                 driver: str | Path | None = None, progress: Any = None) -> dict[str, Any]:
    """`compare_traversal` over ``scenes`` (one JSON per scene in ``out``, resumable: a scene
    whose JSON exists is not re-run) and `summarise_stages` of all of them (``summary.json``,
    with the settings, the code and package versions)."""
    if not ocp.bend:
        raise ValueError("run_ocp_bend needs an OCP with the curvature channel (OCPConfig(bend=True))")
    drv = None if driver is None else str(driver)
    results = run_per_scene(Path(out), scenes, _task,
                            {"ocp": dataclasses.asdict(ocp), "bend": bend.to_dict(), "every_s": float(every_s),
                             "warmup_s": float(warmup_s), "time_limit_s": float(time_limit_s), "driver": drv},
                            workers=workers, progress=progress)
    summary = summarise_stages(results)
    summary["fixtures"] = {k: summarise_stages([r for r in results if r["fixture"] == k])["stages"]
                           for k in sorted({r["fixture"] for r in results})}
    summary.update(n_scenes=len(results), ocp=dataclasses.asdict(ocp),
                   bend=bend.to_dict(), every_s=every_s, warmup_s=warmup_s, time_limit_s=time_limit_s,
                   driver=drv and Path(drv).name, code_version=code_version(), packages=package_versions())
    write_json_atomic(Path(out) / "summary.json", summary)
    return summary


def summarise_stages(results: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Per stage, over the bend states and the straight ones, by the same check numbers.

    ``accepted``: label >= max(rule, no bend) (the bend teacher's rule); ``accepted_1cm``:
    label >= max(rule, no bend) + 1 cm; ``gain_agrees_with_grid`` (bend states): the
    stage's gain and the grid's are on the same side of the rule's (> 1, or <= 1).
    """
    labs = [lab for r in results for lab in r["labels"]]
    out: dict[str, Any] = {"n_labels": len(labs), "stages": {}}
    for key, sel in (("bend", [x for x in labs if x["bends"]]), ("straight", [x for x in labs if not x["bends"]])):
        if not sel:
            continue
        rows: dict[str, Any] = {}
        for st in STAGES:
            ch = [x[st]["check"] for x in sel]
            lab = np.array([c["label_m"] for c in ch])
            ref = np.array([max(c["rule_m"], c["no_bend_m"]) for c in ch])
            rule = np.array([c["rule_m"] for c in ch])
            gains = np.array([x[st]["gain"] for x in sel], dtype=float)
            row = {"n": len(sel), "accepted": float(np.mean(lab >= ref)),
                   "accepted_1cm": float(np.mean(lab >= ref + MARGIN_M)),
                   "mean_label_minus_rule_m": float(np.mean(lab - rule)),
                   "mean_label_m": float(lab.mean()), "mean_rule_m": float(rule.mean()),
                   "mean_no_bend_m": float(np.mean([c["no_bend_m"] for c in ch])),
                   "mean_gain": float(gains.mean()),
                   "median_solve_s": float(np.median([x[st]["solve_time_s"] for x in sel]))}
            if st != "grid":
                row["converged"] = float(np.mean([x[st]["status"] == "solved" for x in sel]))
            if key == "bend" and st != "grid":
                gg = np.array([x["grid"]["gain"] for x in sel], dtype=float)
                row["gain_agrees_with_grid"] = float(np.mean((gains > 1.0 + 1e-6) == (gg > 1.0 + 1e-6)))
            if st == "ocp+polish":
                row["mean_lambda"] = float(np.mean([x[st]["lambda"] for x in sel]))
            rows[st] = row
        out["stages"][key] = rows
    if labs:
        out["median_ocp_solve_s"] = float(np.median([x["ocp"]["solve_time_s"] for x in labs]))
        out["ocp_converged"] = float(np.mean([x["ocp"]["status"] == "solved" for x in labs]))
        finite = [x["ocp"]["gain"] for x in labs if x["ocp"]["gain"] is not None and math.isfinite(x["ocp"]["gain"])]
        out["ocp_gain_range"] = [float(min(finite)), float(max(finite))] if finite else None
    return out
