"""The design card's two-stage teacher: the CasADi OCP proposes, the MuJoCo grid chooses and checks.

`ProposedGridTeacher` (``snakeop targets --teacher grid+ocp``) labels a `PlantState` in two
stages:

1. **proposal** (`OCPTeacher`): the optimal-control problem on the smooth Pinocchio model
   with the calibrated contact law, in the field basis, by default one annealing stage of
   single shooting with the numpy rollout (`PROPOSER_OCP`: a median 0.6 s a solve,
   `docs/bench/ocp.json`), warm-started along the episode from its previous solve. Its
   field, which may vary along the body, is scaled by each of ``steps``;
2. **choice and check** (`ShootingTeacher`, e.g. `GRID_TEACHER` of the labels-at-scale
   preset): the scaled proposals join the grid's constant (ΔA, Δφ) candidates in one pool
   scored in MuJoCo, the near-optimal smallest-norm rule picks the label, and `check_label`
   checks it on the continuation neither stage scored.

A state the smooth model cannot hold (a link more than 1 cm inside one of its wall boxes,
`InfeasibleState`) gives no proposal, and the grid labels alone. A proposal the smooth
model got wrong is simply outscored in MuJoCo: the label is never
worse, by the MuJoCo stage's own objective, than the grid alone would have chosen (the
pool only grows), and it is a proposal only where a proposal is at least near-optimal and
the smallest such correction. The result records both stages (``extra["ocp"]``: status,
iterations, objective and time of the proposal; ``extra["source"]``: which stage the
label came from), and its ``solve_time_s`` is the two stages' together.
"""

from __future__ import annotations

import time

import numpy as np

from snakeop.core.bounds import CorrectionBounds
from snakeop.dynamics.scene import Scene
from snakeop.mpc_baselines.field_basis import FieldBasis, PlantState
from snakeop.mpc_baselines.ocp import InfeasibleState, OCPConfig, OCPTeacher
from snakeop.mpc_baselines.teacher import ShootingTeacher, TeacherConfig, TeacherResult

__all__ = ["PROPOSER_OCP", "PROPOSAL_STEPS", "ProposedGridTeacher"]

#: The proposal stage's OCP: single shooting, the sharp contact smoothing only, 100
#: L-BFGS-B iterations (`benchmarks/ocp.py`'s ``single_shooting_1stage_it100``).
PROPOSER_OCP = OCPConfig(method="single_shooting", anneal=((0.01, 5e-4),), max_iter=100)
#: Fractions of the OCP's field added to the MuJoCo pool (0, the nominal, is the grid's).
PROPOSAL_STEPS = (0.5, 1.0)


class ProposedGridTeacher:
    """The OCP proposes a correction field, the MuJoCo grid teacher chooses among it and its own (module docstring).

    Args:
        scene: the scene (privileged: both stages see its walls).
        config: the MuJoCo stage's settings (grid, near-optimal tolerance, check).
        basis: the field basis (shared by both stages).
        bounds: the output bounds every candidate is kept inside.
        ocp: the proposal stage's OCP settings.
        steps: fractions of the OCP's field scored in MuJoCo (each in (0, 1]).
        gait_template, nominal_stiffness_nm_per_rad: as `OCPTeacher`'s.
    """

    name = "grid+ocp"

    def __init__(self, scene: Scene, *, config: TeacherConfig, basis: FieldBasis | None = None,
                 bounds: CorrectionBounds | None = None, ocp: OCPConfig = PROPOSER_OCP,
                 steps: tuple[float, ...] = PROPOSAL_STEPS, gait_template=None,
                 nominal_stiffness_nm_per_rad: float | None = None) -> None:
        if not steps or not all(0.0 < float(f) <= 1.0 for f in steps):
            raise ValueError(f"steps={steps!r} must be fractions in (0, 1]")
        if ocp.bend:
            raise ValueError("ProposedGridTeacher proposes ΔA/Δφ/Δk fields: use an OCPConfig without bend")
        self.config = config
        self.basis = basis or FieldBasis(n_coef=config.n_coef)
        self.steps = tuple(float(f) for f in steps)
        self.proposer = OCPTeacher(scene, config=config, basis=self.basis, ocp=ocp, gait_template=gait_template,
                                   nominal_stiffness_nm_per_rad=nominal_stiffness_nm_per_rad)
        self.chooser = ShootingTeacher(scene, config=config, basis=self.basis, bounds=bounds)
        self.bounds = self.chooser.bounds

    def propose(self, state: PlantState) -> TeacherResult:
        """The OCP's solve from ``state`` (unchecked; warm-started from this teacher's previous one).

        A state the smooth model cannot hold (`InfeasibleState`) gives no proposal: a result
        with NaN coefficients and the status "failed: infeasible ...", so the MuJoCo stage
        labels alone."""
        t0 = time.perf_counter()
        try:
            return self.proposer.solve(state, check=False)
        except InfeasibleState as exc:
            dt = time.perf_counter() - t0
            return TeacherResult(coefs=np.full((3, self.basis.n_coef), np.nan), objective=float("nan"),
                                 status=f"failed: {exc}", solve_time_s=dt, n_evals=0, iterations=0,
                                 speed_m_s=float("nan"), teacher=self.proposer.name, extra={"solve_only_s": dt})

    def solve(self, state: PlantState, *, check: bool = True, proposal: TeacherResult | None = None) -> TeacherResult:
        """The two-stage label (``proposal``: an OCP result for this state to reuse instead of solving)."""
        r = self.propose(state) if proposal is None else proposal
        t_ocp = float(r.extra.get("solve_only_s", r.solve_time_s))
        c = np.asarray(r.coefs, dtype=float)
        P = np.stack([f * c for f in self.steps]) if np.all(np.isfinite(c)) else None
        res = self.chooser.solve(state, check=check, proposals=P)
        res.teacher = self.name
        res.extra["ocp"] = {"status": r.status, "iterations": int(r.iterations), "objective": float(r.objective),
                            "solve_time_s": t_ocp, "coefs": c.tolist()}
        res.solve_time_s += t_ocp
        return res
