"""What the CasADi OCP stage adds to the labels at scale, stage by stage, on the same states.

Issue 11's point 1 keeps the design card's pipeline (the OCP on the Pinocchio model
proposes, MuJoCo polishes and checks) and asks what each stage contributes. Here the
labels-at-scale path itself (`snakeop.experiments.targets.generate_episode` with the
`scale_config` preset: its scenes, behaviour, warm-up, solve times and label following)
visits the states, and every solve state is labelled four ways:

* ``grid``: the preset's MuJoCo grid teacher alone (`GRID_TEACHER`), the default label
  path's label. It is the label the episode follows, so the states are those of
  ``snakeop targets --preset scale`` with the same seed, draw for draw;
* ``ocp``: the OCP alone (`PROPOSER_OCP`: one-stage single shooting), warm-started along
  the episode;
* ``ocp+polish``: `OCPTeacher.polish`, MuJoCo's line search from the nominal to the OCP's
  field, with the grid teacher's near-optimal tolerance;
* ``grid+ocp``: `ProposedGridTeacher`, the OCP's field (at ``PROPOSAL_STEPS`` of its size)
  scored in the grid's pool, chosen by the same rule.

Each label is checked by `check_label` with the preset's rule on the same 4 s continuation
none of the searches scored. `summarise_stages` reports per stage the accepted share, the
share beating both the nominal and the best constant amplitude by 1 cm, the mean margin,
the field's variation along the body (the lag coordinates' premise, results §18), where
the two-stage label came from, and the cost per label; per scene kind as well.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from snakeop.core.provenance import code_version, package_versions, write_json_atomic
from snakeop.core.spec import SnakeSpec
from snakeop.experiments.parallel import make_backend
from snakeop.experiments.targets import S_GRID, TargetsConfig, generate_episode, scale_config
from snakeop.mpc_baselines.field_basis import FieldBasis, PlantState
from snakeop.mpc_baselines.proposed import PROPOSAL_STEPS, PROPOSER_OCP, ProposedGridTeacher
from snakeop.mpc_baselines.teacher import LabelCheck, TeacherResult, check_label

__all__ = ["STAGES", "MARGIN_M", "StageComparison", "run_ocp_stage", "summarise_stages",
           "field_spread"]

#: The label stages compared per state (module docstring).
STAGES = ("grid", "ocp", "ocp+polish", "grid+ocp")
#: Issue 11's strict reading: beat both the nominal and the best constant amplitude by this (m).
MARGIN_M = 0.01


def field_spread(basis: FieldBasis, coefs: np.ndarray) -> list[float]:
    """Per channel (ΔA rad, Δφ rad, Δk), max − min of the field over the dataset's body grid."""
    u = basis.field(np.asarray(coefs, dtype=float), np.asarray(S_GRID))
    return [float(x) for x in u.max(axis=-1) - u.min(axis=-1)]


class StageComparison:
    """A labelling teacher for `generate_episode` that runs every stage of `STAGES` per state.

    It returns the grid's label (so the episode follows the default path's labels) and
    appends one row per state to ``log`` (a list of the caller's, or a new one).
    """

    name = "stages"

    def __init__(self, cfg: TargetsConfig, scene, basis: FieldBasis, pipe, *,
                 log: list[dict[str, Any]] | None = None) -> None:
        self.config = cfg.teacher_config
        self.basis = basis
        self.two = ProposedGridTeacher(scene, config=cfg.teacher_config, basis=basis, bounds=pipe.bounds,
                                       ocp=cfg.ocp or PROPOSER_OCP, gait_template=pipe.gait,
                                       nominal_stiffness_nm_per_rad=pipe.impedance.k0)
        self.log = [] if log is None else log

    def _row(self, r: TeacherResult, check: LabelCheck, solve_s: float) -> dict[str, Any]:
        return {"coefs": np.asarray(r.coefs).tolist(), "spread": field_spread(self.basis, r.coefs),
                "solve_time_s": float(solve_s), "status": r.status, "source": r.extra.get("source"),
                "check": {"accepted": bool(check.accepted), "label_m": check.progress_label,
                          "nominal_m": check.progress_nominal, "best_const_m": check.progress_best_const}}

    def solve(self, state: PlantState) -> TeacherResult:
        cfg = self.config
        grid = self.two.chooser.solve(state)
        ocp = self.two.propose(state)
        t_ocp = float(ocp.extra["solve_only_s"])
        if np.all(np.isfinite(ocp.coefs)):
            ocp.check = check_label(self.two.proposer.evaluator, state, ocp.coefs, cfg)
            t_check = time.perf_counter()
            polished = self.two.proposer.polish(state, ocp, near_opt_tol_m_s=cfg.near_opt_tol_m_s)
            t_polish = time.perf_counter() - t_check
            ocp_row = {**self._row(ocp, ocp.check, t_ocp), "iterations": int(ocp.iterations)}
            polish_row = {**self._row(polished, polished.check, t_ocp + t_polish),
                          "lambda": polished.extra["polish"]["lambda"]}
        else:  # the smooth model cannot hold the state: neither OCP stage has a label
            ocp_row = polish_row = self._no_label(ocp, grid.check, t_ocp)
        both = self.two.solve(state, proposal=ocp)
        self.log.append({"grid": self._row(grid, grid.check, grid.solve_time_s), "ocp": ocp_row,
                         "ocp+polish": polish_row, "grid+ocp": self._row(both, both.check, both.solve_time_s)})
        return grid

    def _no_label(self, r: TeacherResult, ref: LabelCheck, solve_s: float) -> dict[str, Any]:
        """A stage without a label: scored as the nominal it leaves running, never accepted."""
        zero = np.zeros_like(np.asarray(r.coefs))
        return {"coefs": zero.tolist(), "spread": [0.0, 0.0, 0.0], "solve_time_s": float(solve_s), "status": r.status,
                "source": None, "no_label": True, "iterations": 0,
                "check": {"accepted": False, "label_m": ref.progress_nominal, "nominal_m": ref.progress_nominal,
                          "best_const_m": ref.progress_best_const}}


def _episode(task: dict[str, Any]) -> dict[str, Any]:
    t0 = time.perf_counter()
    rows: list[dict[str, Any]] = []
    res = generate_episode({**task, "teacher_factory": partial(StageComparison, log=rows)})
    out = {"episode": res["episode"], "scene": res["scene"], "sensor_condition": res["sensor_condition"],
           "kappa": float(res["samples"][0]["ctx_clearance"]) if res["samples"] else None,
           "fixture_kind": res["samples"][0]["ctx_fixture"].decode() if res["samples"] else None,
           "labels": rows, "wall_s": time.perf_counter() - t0}
    write_json_atomic(Path(task["out"]) / f"ep_{res['episode']:05d}.json", out)
    return out


def run_ocp_stage(out: str | Path, *, episodes: int, seed: int, workers: int = 2, cfg: TargetsConfig | None = None,
                  spec: SnakeSpec | None = None, progress: Any = None) -> dict[str, Any]:
    """Label ``episodes`` scenes of the scale preset (seed ``seed``) by every stage.

    One JSON per episode in ``out`` (a rerun skips the episodes written: resumable) and
    ``summary.json`` (`summarise_stages`, with the settings, code and package versions).
    """
    cfg = replace(cfg or scale_config(), n_episodes=int(episodes), seed=int(seed))
    spec = spec or SnakeSpec()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    done = {int(p.stem[3:]) for p in out.glob("ep_*.json")}
    tasks = [{"config": cfg, "episode": k, "spec": spec.to_dict(), "out": str(out)}
             for k in range(cfg.n_episodes) if k not in done]
    be = make_backend("local", workers=workers)
    try:
        for _ in be.map_unordered(_episode, tasks, progress=progress):
            pass
    finally:
        be.close()
    results = [json.loads(p.read_text()) for p in sorted(out.glob("ep_*.json"))
               if int(p.stem[3:]) < cfg.n_episodes]
    summary = summarise_stages(results)
    summary["fixtures"] = {k: summarise_stages([r for r in results if r["fixture_kind"] == k])["stages"]
                           for k in sorted({r["fixture_kind"] for r in results if r["fixture_kind"]})}
    summary.update(n_scenes=len(results), seed=int(seed), stages_compared=list(STAGES),
                   followed="grid", proposal_steps=list(PROPOSAL_STEPS),
                   config=cfg.to_dict() | {"ocp": asdict(cfg.ocp or PROPOSER_OCP)},
                   code_version=code_version(), packages=package_versions(),
                   wall_s_sum=float(sum(r["wall_s"] for r in results)))
    write_json_atomic(out / "summary.json", summary)
    return summary


def summarise_stages(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Per stage, over every labelled state of ``results`` (`_episode`'s rows), by the same check.

    ``accepted``: the preset's rule (`check_label`; a state where the smooth model cannot hold
    the body gives the OCP stages no label, ``no_label``: scored as the nominal, not accepted); ``beats_both_1cm``: the label beats the
    nominal and the best constant amplitude by `MARGIN_M`; ``margin_m``: label − the better of
    the two; ``label_minus_grid`` and ``better`` / ``worse_than_grid_1cm``: the stage's label
    against the grid's on the same state's continuation (paired); ``varies_along_body``: a channel's field spans more than 5 % of its bound over
    the body (ΔA 0.45 rad × 5 %, Δφ 1.2 rad × 5 %, Δk 0.6 × 5 %, the default bounds).
    For ``grid+ocp`` also the share of labels from the OCP's proposal and the accepted labels
    it adds and removes against ``grid``.
    """
    labs = [lab for r in results for lab in (r["labels"] or [])]
    out: dict[str, Any] = {"n_labels": len(labs), "stages": {}}
    if not labs:
        return out
    lim = np.array([0.45, 1.2, 0.6]) * 0.05
    grid_m = np.array([x["grid"]["check"]["label_m"] for x in labs])
    for st in STAGES:
        ch = [x[st]["check"] for x in labs]
        lab = np.array([c["label_m"] for c in ch])
        nom = np.array([c["nominal_m"] for c in ch])
        const = np.array([c["best_const_m"] for c in ch])
        spread = np.array([x[st]["spread"] for x in labs])
        zero = np.array([not np.any(np.asarray(x[st]["coefs"])) for x in labs])
        row = {"n": len(labs), "accepted": float(np.mean([c["accepted"] for c in ch])),
               "n_accepted": int(sum(c["accepted"] for c in ch)),
               "beats_both_1cm": float(np.mean(lab > np.maximum(nom, const) + MARGIN_M)),
               "mean_margin_m": float(np.mean(lab - np.maximum(nom, const))),
               "mean_label_minus_nominal_m": float(np.mean(lab - nom)),
               "mean_label_minus_grid_m": float(np.mean(lab - grid_m)),
               "better_than_grid_1cm": float(np.mean(lab > grid_m + MARGIN_M)),
               "worse_than_grid_1cm": float(np.mean(lab < grid_m - MARGIN_M)),
               "keeps_nominal": float(zero.mean()),
               "varies_along_body": float(np.mean(np.any(spread > lim, axis=1))),
               "mean_spread_dphi_rad": float(spread[:, 1].mean()),
               "median_solve_s": float(np.median([x[st]["solve_time_s"] for x in labs])),
               "mean_solve_s": float(np.mean([x[st]["solve_time_s"] for x in labs]))}
        if st in ("ocp", "ocp+polish"):
            row["ocp_converged"] = float(np.mean([x[st]["status"] == "solved" for x in labs]))
            row["no_label"] = float(np.mean([bool(x[st].get("no_label")) for x in labs]))
        if st == "ocp+polish":
            lam = [x[st]["lambda"] for x in labs if "lambda" in x[st]]
            row["mean_lambda"] = float(np.mean(lam)) if lam else None
        if st == "grid+ocp":
            src = [str(x[st]["source"]) for x in labs]
            g_acc = np.array([x["grid"]["check"]["accepted"] for x in labs])
            b_acc = np.array([x[st]["check"]["accepted"] for x in labs])
            row["from_proposal"] = float(np.mean([s.startswith("proposal") for s in src]))
            row["label_differs_from_grid"] = float(np.mean([not np.allclose(x[st]["coefs"], x["grid"]["coefs"])
                                                             for x in labs]))
            row["accepted_added"] = int(np.sum(b_acc & ~g_acc))
            row["accepted_lost"] = int(np.sum(g_acc & ~b_acc))
        out["stages"][st] = row
    return out
