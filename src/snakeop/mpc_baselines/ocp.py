"""The CasADi teacher: a direct-transcription optimal-control problem on the smooth model.

From a MuJoCo state (mapped by `from_mujoco_state`) and the gait's phase state, the
teacher optimises the correction field's coefficients c (3 × n_coef, `FieldBasis`) over
a horizon of H seconds (N knots, step h = H/N).

Transcription (accelerations as decision variables): the stage state is x_k = (q_k, v_k, c)
(c is carried as a constant state, c_{k+1} = c_k, so that every stage depends only on its
own (x_k, u_k) and the problem has the banded structure `fatrop` needs), the stage
control is u_k = a_k, and

    v_{k+1} = v_k + h a_k,  q_{k+1} = q_k + h (v_k + v_{k+1})/2   (gap, explicit; trapezoidal
                                                                  in q, implicit Euler in v)
    rnea(q_{k+1}, v_{k+1}, a_k) − τ_servo(q_{k+1}, v_{k+1}, t_{k+1}; c)
                                − τ_contact(q_{k+1}, v_{k+1}) = 0         (path, per stage)

so the dynamics are an inverse-dynamics residual, no mass-matrix inverse ("implicit_euler",
q_{k+1} = q_k + h v_{k+1}, is the other `OCPConfig.scheme`). ONE SX stage function is built
per robot and contact layout, C-generated with its Jacobian w.r.t. (x, u) (cached on disk,
keyed by the spec hash and the function's serialisation) and ``map``-ped over the
horizon; the ``nlpsol`` is built once per teacher and re-called with parameters (initial
state, gait state, walls near the body, contact smoothing, friction calibration). IPOPT
runs with L-BFGS, or with the exact Hessian of the Lagrangian assembled from per-stage
blocks (`OCPTeacher._hess_lag`; SX virtual machine: its generated C is too large to
compile); fatrop runs on the same problem (structure detection "auto").

Initial guess: the smooth model simulated forward (Newton per step, KINSOL line search as
a fallback) with the best of {previous solution, nominal gait, short-wave guess}.

Gait model (Eq. 3 with the rate limiters of `CorrectedGait` frozen as smooth ramps):
θ_i(t) = Θ_0 + ω t + ψ_i(t), ψ_i(t) = ψ_i0 + e_i r(e_i, ρ_φ t), a_i(t) likewise with
ρ_A, where e is the (wrapped) distance to the target, r(e, s) = 1/(1 + (e/s)^4)^{1/4}
approaches the rate-limited ramp min(|e|, s)·sign(e); the wrap (which way each joint's
phase goes round) is fixed per solve from the warm-start coefficients. q* = sat(a sin θ + b),
the smooth `sat` of `snakeop.serpenoid.corrected`; the clips of ΔA, Δφ, Δk are smooth.
Servo: τ = sat_τ(k (q* − q) − c q̇) with the `ImpedanceMap` gains (smooth clips).

Contacts: floor friction (elliptic smooth Coulomb on the link ends, each carrying m g/2,
μ scaled by a calibration factor — MuJoCo's chattering floor contact transmits less
friction than μ m g on average); walls: the `contact` module's SDF and spring/damper
(fitted to MuJoCo), each joint point against its K nearest wall boxes (chosen per solve).
Contact smoothing is annealed: a smooth solve, then a sharper one warm-started from it.

Objective (scaled to O(1)): −(steady-state progress speed of the centre of mass along
the centreline tangent over the scored window [skip, H]) / v_ref + slip (mean transverse
link speed²) + electrical energy (i²R + positive mechanical power, `MotorModel`
constants) + λ_r ∫(∂_s u)² (`roughness_matrix`) + actuator margin (torque beyond 80 % of
peak, amplitude beyond 80 % of the command limit) + a softened clearance penalty
(points deeper than ``pen_tol_m`` into a wall) + a small ridge on c.

The curvature channel (``OCPConfig(bend=True)``): c gains the bend gain g ∈ [0, gain_max]
on the rule's bend u_i = −l c(σ_i) (``unit_offsets_rad``, privileged), the smooth model
carries the gait's travelling offsets towards g u, and progress is every link's along the
centreline's tangent where it lies (`SmoothModel`); the label's offsets are g u, checked
by `check_bend_label`. `OCPTeacher.polish` is the MuJoCo stage after any solve: a line
search from the nominal (with the rule's bend) to the proposal, checked again.

Single shooting (``OCPConfig(method="single_shooting")``): the decision is c alone; the
smooth model is rolled out by the same implicit steps, and L-BFGS-B minimises the objective
(the same terms) over the box of c per annealing stage (`_build_shooting`). The rollout and
its gradient come from `snakeop.mpc_baselines.shooting.NumericShooter` (``rollout="numeric"``,
the default: damped Newton per step, the adjoint gradient) or from one CasADi graph of
rootfinders differentiated by CasADi (``rollout="graph"``, `_shoot_graph`). Both are
measured against the transcription in `benchmarks/ocp.py`.

Every solve keeps the solver's status: "solved" only when the last annealing stage
reports success; otherwise "failed: <IPOPT status>" (the coefficients are still returned
with it, never silently replaced by zeros). Labels are then checked in MuJoCo by
`check_label`.

The stage model, its configuration and the compiled derivatives live in
`snakeop.mpc_baselines.smooth_model`; `OCPConfig` and `SmoothModel` are re-exported here.
"""

from __future__ import annotations

import math
import os
import time

import casadi as ca
import mujoco
import numpy as np
from scipy.optimize import minimize

from snakeop.control.fixed import fixed_serpenoid
from snakeop.core.bounds import CorrectionBounds
from snakeop.core.errors import SpecError
from snakeop.core.contract import SceneInfo
from snakeop.dynamics import casadi_dynamics as cd
from snakeop.dynamics.contact import wall_sdf
from snakeop.dynamics.pinocchio_model import from_mujoco_state
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import Scene
from snakeop.mpc_baselines.field_basis import FieldBasis, FieldEvaluator, PlantState
from snakeop.mpc_baselines.smooth_model import (
    OCPConfig, SmoothModel, _FAR_WALL, _TWO_PI, _V_REF_M_S, _compile_with_derivatives,
)
from snakeop.mpc_baselines.shooting import NumericShooter
from snakeop.mpc_baselines.teacher import (TeacherConfig, TeacherResult, check_bend_label, check_label,
                                           roughness_matrix)
from snakeop.serpenoid import CorrectedGait, SerpenoidParams


__all__ = ["InfeasibleState", "OCPConfig", "OCPTeacher", "SmoothModel", "sample_plant_state", "state_from_plant"]

#: A forward step's root counts as found below this dynamics residual (max |r|) ...
_STEP_CONVERGED = 1e-8
#: ... and a rolled-out trajectory (or a shooting solution) as usable below this one.
_TRAJECTORY_OK = 1e-6
#: The numeric shooting's Newton stops below this max |r| (the graph's rootfinder's abstol).
_ROOT_TOL = 1e-10


class InfeasibleState(ValueError):
    """The smooth model cannot hold this plant state: a body point lies more than 10 mm inside
    one of its wall boxes (e.g. a link riding over a rubble block in MuJoCo, whose blocks the
    smooth model's walls, which have no height, cannot represent)."""


# ---------------------------------------------------------------------------------
# plant state helpers
# ---------------------------------------------------------------------------------


def state_from_plant(model: mujoco.MjModel, state: PlantState) -> tuple[np.ndarray, np.ndarray]:
    """(q, v) of the smooth model (18,) each from a `PlantState` (FULLPHYSICS layout)."""
    st = np.asarray(state.mj_state, dtype=float)
    qpos = st[1:1 + model.nq]
    qvel = st[1 + model.nq:1 + model.nq + model.nv]
    q, v = from_mujoco_state(model, qpos, qvel)
    return q, v


def sample_plant_state(scene: Scene, *, t_s: float, seed: int = 0, controller=None) -> PlantState:
    """Run a controller (default: the fixed serpenoid) in the scene for t_s seconds; capture the state.

    Args:
        scene: the scene.
        t_s: simulated time before the capture (s), > 0.
        seed: rig seed.
        controller: a `GaitPipeline` (its ``gait`` is captured); default `fixed_serpenoid()`.
    """

    if not (math.isfinite(t_s) and t_s > 0):
        raise ValueError(f"t_s={t_s!r} must be a positive finite number (s)")
    rig = Rig(scene, seed=seed, sensor_noise=False)
    ctrl = controller or fixed_serpenoid()
    obs = rig.reset(seed=seed)
    ctrl.reset(SceneInfo(spec=scene.snake), seed=seed)
    for _ in range(int(round(t_s / scene.snake.control_period_s))):
        rig.apply(ctrl.step(obs))
        obs = rig.observe()
    return PlantState.capture(rig, ctrl.gait, nominal_stiffness_nm_per_rad=ctrl.impedance.k0)


# ---------------------------------------------------------------------------------
# the teacher
# ---------------------------------------------------------------------------------


class OCPTeacher:
    """The CasADi OCP teacher (same interface as `ShootingTeacher`, ``teacher="ocp"``).

    Args:
        scene: the scene (privileged geometry: walls, centreline).
        config: the shared teacher settings (check horizon, bounds, roughness weight).
        basis: the field basis.
        ocp: transcription and solver settings.
        gait_template: a `CorrectedGait` whose rate limits and saturation the OCP freezes
            (default: the `CorrectionBounds` defaults); solves of states whose gait has other
            settings raise ValueError.
        nominal_stiffness_nm_per_rad: the nominal gait's constant stiffness the Δk field is
            around (None: the spec's); solves of states captured around another raise.
    """

    name = "ocp"

    def __init__(self, scene: Scene, *, config: TeacherConfig = TeacherConfig(), basis: FieldBasis | None = None,
                 ocp: OCPConfig = OCPConfig(), gait_template=None,
                 nominal_stiffness_nm_per_rad: float | None = None) -> None:
        self.scene = scene
        self.spec = scene.snake
        self.config = config
        self.ocp = ocp
        self.basis = basis or FieldBasis(n_coef=config.n_coef)
        if gait_template is None:
            gait_template = CorrectedGait(self.spec, SerpenoidParams.from_spec(self.spec), bounds=CorrectionBounds())
        self._gait_sig = self._gait_signature(gait_template, ocp.bend)
        t_build = time.perf_counter()
        g = gait_template
        self.model = SmoothModel(self.spec, self.basis, n_walls_per_point=ocp.n_walls_per_point,
                                 gait_limits=(g.limits.limit_rad, g.limits.knee),
                                 gait_rates=(g.max_amp_rate, g.max_phase_rate, g.max_delta_amp, g.max_delta_phase,
                                             g.max_amplitude_rad), pen_tol_m=ocp.pen_tol_m, scheme=ocp.scheme,
                                 nominal_stiffness_nm_per_rad=nominal_stiffness_nm_per_rad,
                                 bend=ocp.bend, travel_rate_rad_s=g.max_travel_rate if ocp.bend else None)
        self.mj_model = scene.compile()
        # the check's candidates: the label, the nominal (with the rule's bend, and without
        # it when the OCP bends), the constant amplitudes
        self.evaluator = FieldEvaluator(scene, basis=self.basis,
                                        max_batch=2 + len(config.const_amp_grid) + (1 if ocp.bend else 0))
        self.R = roughness_matrix(self.basis)
        self._warm: dict | None = None
        self._build()
        self.build_time_s = time.perf_counter() - t_build  # model, code generation (or cache), nlpsol

    @staticmethod
    def _gait_signature(g, bend: bool) -> tuple:
        sig = (round(g.limits.limit_rad, 9), g.limits.knee, g.max_amp_rate, g.max_phase_rate, g.max_delta_amp,
               g.max_delta_phase, round(g.max_amplitude_rad, 9))
        return sig + (g.max_travel_rate,) if bend else sig

    # ---- construction (once per teacher) ------------------------------------------
    def _build(self) -> None:
        m, o = self.model, self.ocp
        N = o.n_knots
        stage = m.stage
        if o.codegen:
            stage = _compile_with_derivatives(stage, key=m.key(), n_diff=2, hessian=False)
        self.stage_fn = stage
        h = o.horizon_s / N
        t_end = h * np.arange(1, N + 1)
        scored = t_end > o.skip_s + 1e-9
        T_sc = float(np.sum(scored) * h)
        w = np.where(scored, 1.0 / T_sc, 0.0)
        self.h, self.t_end, self.w = h, t_end, w
        nx, nq = m.nx, m.nq
        # bounds of c: the field's coefficients boxed, and the bend gain in [0, gain_max]
        cb = self.config.coef_bound
        nf = m.n_field
        self.lbc, self.ubc = np.full(m.nc, -cb), np.full(m.nc, cb)
        if m.bend:  # the bend gain: the rule's direction, at most gain_max times its bend
            self.lbc[nf], self.ubc[nf] = 0.0, o.gain_max
        # forward simulation of the smooth model: Newton on the dynamics residual (its own
        # compiled function with ∂r/∂(u, x), not the whole stage's Jacobian)
        res = m.residual
        if o.codegen:
            res = _compile_with_derivatives(res, key=m.key() + ":residual", n_diff=2, hessian=False)
        self._res_fn = res
        self._step_solve = ca.rootfinder("fwd", "newton", res, {"abstol": 1e-10, "max_iter": 30,
                                                                "error_on_fail": False})
        self._step_solve_ls = ca.rootfinder("fwd_ls", "kinsol", res, {"strategy": "linesearch", "abstol": 1e-10,
                                                                      "max_iter": 200, "error_on_fail": False,
                                                                      "print_level": 0})
        self._shooter = None
        if o.method == "single_shooting":
            self._build_shooting()
        else:
            self._build_transcription()

    def _build_transcription(self) -> None:
        """The direct transcription's NLP and its solvers (module docstring)."""
        m, o, N = self.model, self.ocp, self.ocp.n_knots
        stage = self.stage_fn
        h, t_end, w = self.h, self.t_end, self.w
        nx, nq, nc = m.nx, m.nq, m.nc
        # decision vector in stage order [x_0; u_0; x_1; u_1; ...; x_N] (what fatrop expects)
        z = ca.MX.sym("z", N * (nx + nq) + nx)
        Z1 = ca.reshape(z[:N * (nx + nq)], nx + nq, N)
        X = ca.horzcat(Z1[:nx, :], z[N * (nx + nq):])
        U = Z1[nx:, :]
        P = ca.MX.sym("P", m.np + 2 * nq)  # model params + x0 (q0, v0)
        p_model = P[:m.np]
        x0 = P[m.np:]
        F = stage.map(N, "serial")
        Xn, Rd, Tm = F(X[:, :N], U, ca.DM(t_end).T, h, ca.DM(w).T, ca.repmat(p_model, 1, N))
        gaps = X[:, 1:] - Xn  # x_{k+1} − F(x_k, u_k): the form fatrop requires
        # stage-ordered constraints: initial (q, v), then per stage [gap_k ; r_dyn_k]
        g = ca.vertcat(X[:2 * nq, 0] - x0, ca.vec(ca.vertcat(gaps, Rd)))
        weights = ca.DM([-1.0, o.w_slip, o.w_energy, o.w_torque, o.w_amp, o.w_clear])
        c = X[2 * nq:, 0]
        rough, reg = self._coef_terms(c)
        # λ_r weighs ∫(∂_s u)² against speed in m/s (as in the shooting teacher); speeds here are
        # in units of v_ref, hence the factor 1/v_ref
        f = ca.sum2(ca.mtimes(weights.T, Tm)) + self.config.lambda_rough * rough / _V_REF_M_S + reg
        self.nz, self.ng = z.shape[0], g.shape[0]
        self._terms_fn = ca.Function("terms", [z, P], [ca.sum2(Tm), rough])
        self.nlp = {"x": z, "p": P, "f": f, "g": g}
        opts: dict = {"print_time": False}
        if o.hessian == "exact" and o.solver == "ipopt":  # fatrop builds its own (it has no hess_lag option)
            opts["hess_lag"] = self._hess_lag(z, P, X, U, p_model, weights)
        if o.solver == "ipopt":
            opts.update({"ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.max_iter": o.max_iter,
                         "ipopt.tol": o.tol, "ipopt.acceptable_tol": 10 * o.tol, "ipopt.acceptable_iter": 5,
                         "ipopt.hessian_approximation": o.hessian, "ipopt.mu_strategy": "adaptive",
                         "ipopt.warm_start_init_point": "yes", "ipopt.warm_start_bound_push": 1e-6,
                         "ipopt.warm_start_mult_bound_push": 1e-6, "ipopt.nlp_scaling_method": "gradient-based",
                         "ipopt.linear_solver": "mumps"})
            self.solver = ca.nlpsol("ocp", "ipopt", self.nlp, opts)
            # the smoother annealing stages only need a rough solution (a warm start)
            loose = {**opts, "ipopt.tol": o.tol_smooth, "ipopt.acceptable_tol": 10 * o.tol_smooth}
            self._solver_smooth = ca.nlpsol("ocp_smooth", "ipopt", self.nlp, loose)
        else:
            opts.update({"structure_detection": "auto", "expand": False, "debug": False,
                         "equality": [True] * self.ng, "fatrop.max_iter": o.max_iter, "fatrop.tol": o.tol,
                         "fatrop.print_level": int(os.environ.get("SNAKEOP_FATROP_PRINT", "0"))})
            self.solver = ca.nlpsol("ocp", "fatrop", self.nlp, opts)
            self._solver_smooth = ca.nlpsol("ocp_smooth", "fatrop", self.nlp, {**opts, "fatrop.tol": o.tol_smooth})
        # bounds: c boxed at stage 0 only (the gap constraints carry it)
        lbz = -np.inf * np.ones(self.nz)
        ubz = np.inf * np.ones(self.nz)
        lbz[2 * nq:nx], ubz[2 * nq:nx] = self.lbc, self.ubc
        self.lbz, self.ubz = lbz, ubz

    def _build_shooting(self) -> None:
        """Single shooting in c: `NumericShooter` (``rollout="numeric"``) or the CasADi graph
        (``rollout="graph"``, `_shoot_graph`); both evaluate the transcription's objective on
        the smooth model's own trajectory."""
        m, o = self.model, self.ocp
        self._shooter = None
        if o.rollout == "graph":
            self._shoot_graph()
            return
        c = ca.MX.sym("c", m.nc)
        rough, reg = self._coef_terms(c)
        jc = self.config.lambda_rough * rough / _V_REF_M_S + reg
        self._shooter = NumericShooter(
            m, t_end=self.t_end, h=self.h, w=self.w,
            weights=[-1.0, o.w_slip, o.w_energy, o.w_torque, o.w_amp, o.w_clear],
            coef_terms=ca.Function("coef_terms", [c], [jc, ca.gradient(jc, c), rough]),
            codegen=o.codegen, key=m.key(), tol=_ROOT_TOL)

    def _shoot_graph(self) -> tuple:
        """The shooting graph, built on first use: (fast (f, grad) pair, robust f, robust grad).

        The smooth model rolled out by Newton steps inside one CasADi graph, the objective and
        its gradient by automatic differentiation through the roots (implicit function theorem).

        The N implicit steps are unrolled into one CasADi graph, u_k = root of the dynamics
        residual (Newton from u_{k-1}), x_{k+1} = the stage's update; the objective is the
        transcription's (same stage terms, roughness, regularisation), so a shooting optimum
        is a transcription optimum with its dynamics satisfied by construction. Also returned:
        the largest residual left by any step (``max_residual``), the summed stage terms and
        the roughness. Newton from the previous step's root occasionally stalls where Newton
        from zero converges (seen on 1 of 18 steps of three seeded random fields; the
        seeded case is in ``tests/test_ocp_single_shooting.py``): a second, robust graph
        runs both at every step and keeps the converged one, and `_shoot_eval` uses it only
        where the fast graph left a residual (CasADi's short-circuit ``if_else``, which would
        run the second Newton only where needed, did not return with the generated residual:
        measured > 9 min for one evaluation)."""
        if getattr(self, "_shoot_fn", None) is not None:
            return self._shoot_fast, self._shoot_fn, self._shoot_grad
        m, o, N = self.model, self.ocp, self.ocp.n_knots
        c = ca.MX.sym("c", m.nc)
        P = ca.MX.sym("P", m.np + 2 * m.nq)
        weights = ca.DM([-1.0, o.w_slip, o.w_energy, o.w_torque, o.w_amp, o.w_clear])
        rough, reg = self._coef_terms(c)
        fns = {}
        for robust in (False, True):
            p = P[:m.np]
            x = ca.vertcat(P[m.np:], c)
            u = ca.MX.zeros(m.nq)
            tot = ca.MX.zeros(6)
            rmax = ca.MX(0.0)
            for k in range(N):
                tk = float(self.t_end[k])
                un = self._step_solve(u, x, tk, self.h, p)
                if robust:
                    stalled = ca.norm_inf(self._res_fn(un, x, tk, self.h, p)) > _STEP_CONVERGED
                    un = ca.if_else(stalled, self._step_solve(ca.MX.zeros(m.nq), x, tk, self.h, p), un)
                u = un
                x, r, terms = self.stage_fn(x, u, tk, self.h, float(self.w[k]), p)
                tot = tot + terms
                rmax = ca.fmax(rmax, ca.norm_inf(r))
            J = ca.dot(weights, tot) + self.config.lambda_rough * rough / _V_REF_M_S + reg
            tag = "_robust" if robust else ""
            fns[robust] = (ca.Function("shoot" + tag, [c, P], [J, rmax, tot, rough], ["c", "p"],
                                       ["f", "max_residual", "terms", "rough"]),
                           ca.Function("shoot_grad" + tag, [c, P], [J, ca.gradient(J, c), rmax], ["c", "p"],
                                       ["f", "grad_f", "max_residual"]))
        self._shoot_fast = fns[False]
        self._shoot_fn, self._shoot_grad = fns[True]
        return self._shoot_fast, self._shoot_fn, self._shoot_grad

    def _shoot_eval(self, c: np.ndarray, P: np.ndarray, *, grad: bool):
        """The shooting objective at c: (f, ∇f, max residual) with ``grad``, else (f, max
        residual, summed stage terms, roughness). `NumericShooter`, or the fast graph and the
        robust one where a step of the fast graph did not converge (residual above
        `_STEP_CONVERGED`)."""
        if self._shooter is not None:
            sh = self._shooter(c, P, grad=grad)
            return (sh.f, sh.grad, sh.rmax) if grad else (sh.f, sh.rmax, sh.terms, sh.rough)
        fast = self._shoot_fast[1 if grad else 0](c, P)
        r = fast[2] if grad else fast[1]
        if float(r) <= _STEP_CONVERGED:
            return fast
        return (self._shoot_grad if grad else self._shoot_fn)(c, P)

    def _solve_shooting(self, state: PlantState, c0: np.ndarray, g0: float | None, unit: np.ndarray | None,
                        stats_all: list) -> tuple[np.ndarray, str, int, int, float]:
        """L-BFGS-B on `_build_shooting`'s objective over the box of c, per annealing stage.

        Returns the decision c (field coefficients, then the gain), the status ("solved" when
        the last stage converged, by the projected-gradient test ``tol`` or a relative
        decrease below ``shoot_ftol``, with every step's residual below `_TRAJECTORY_OK`), iterations,
        objective evaluations and the objective."""
        o = self.ocp
        x = self._cvec(c0, g0)
        bounds = list(zip(self.lbc, self.ubc))
        status, iters, n_evals, obj = "failed: not run", 0, 0, float("nan")
        for si, (eps, smooth) in enumerate(o.anneal):
            Pv, _, _ = self.parameters(state, c0, eps=eps, smooth=smooth, unit_offsets_rad=unit)
            worst = [0.0]

            def fg(cc, Pv=Pv, worst=worst):
                f, g, r = self._shoot_eval(cc, Pv, grad=True)
                worst[0] = max(worst[0], float(r))
                f = float(f)
                return (f, np.asarray(g).ravel()) if math.isfinite(f) else (1e6, np.zeros_like(cc))

            last = si == len(o.anneal) - 1
            newton0 = dict(self._shooter.totals) if self._shooter is not None else {}
            sol = minimize(fg, np.clip(x, self.lbc, self.ubc), jac=True, method="L-BFGS-B", bounds=bounds,
                           options={"maxiter": o.max_iter, "gtol": o.tol if last else o.tol_smooth,
                                    "ftol": o.shoot_ftol})
            x = sol.x
            f_end, r_end = self._shoot_eval(x, Pv, grad=False)[:2]
            ok = bool(sol.success) and float(r_end) < _TRAJECTORY_OK
            stage = {"stage": si, "status": str(sol.message), "iter": int(sol.nit), "success": ok,
                     "n_evals": int(sol.nfev), "max_residual": worst[0]}
            if self._shooter is not None:  # the numeric rollout's Newton work over the stage
                stage["newton"] = {k: v - newton0[k] for k, v in self._shooter.totals.items()}
            stats_all.append(stage)
            iters += int(sol.nit)
            n_evals += int(sol.nfev)
            obj = float(f_end)
            if not ok:
                status = (f"failed: {sol.message}" if not sol.success else
                          f"failed: a forward step left a residual of {float(r_end):.1e}")
            else:
                status = "solved"
        return x, status, iters, n_evals, obj

    def _hess_lag(self, z, P, X, U, p_model, weights) -> ca.Function:
        """Exact Hessian of the Lagrangian, assembled from per-stage 63×63 blocks.

        The gap constraints are linear in (x, u), so only the dynamics residual and the
        stage costs contribute: H_k = ∇²_{(x_k, u_k)} [σ wᵀ terms_k + λ_rᵀ r_k], one SX
        function mapped over the stages and placed on the
        block diagonal, plus the constant Hessian of the roughness and ridge terms on c.
        """
        m, o, N = self.model, self.ocp, self.ocp.n_knots
        nx, nq = m.nx, m.nq
        xs, us = ca.SX.sym("x", nx), ca.SX.sym("u", nq)
        ts, hs, ws, ps = ca.SX.sym("t"), ca.SX.sym("h"), ca.SX.sym("w"), ca.SX.sym("p", m.np)
        lam_r, sig = ca.SX.sym("lam_r", nq), ca.SX.sym("sigma")
        _, r, terms = m.stage(xs, us, ts, hs, ws, ps)
        lag = sig * ca.dot(ca.DM(weights), terms) + ca.dot(lam_r, r)
        Hk = ca.hessian(lag, ca.vertcat(xs, us))[0]
        # evaluated by CasADi's SX virtual machine even with ``codegen``: its C code is ~29 MB
        # and gcc -O1 did not finish within 10 minutes on this machine
        Hf = ca.Function("snake_stage_hess", [xs, us, ts, hs, ws, ps, lam_r, sig], [Hk])
        lam_f = ca.MX.sym("lam_f")
        lam_g = ca.MX.sym("lam_g", self.ng)
        LG = ca.reshape(lam_g[2 * nq:], nx + nq, N)
        Hs = Hf.map(N, "serial")(X[:, :N], U, ca.DM(self.t_end).T, self.h, ca.DM(self.w).T,
                                 ca.repmat(p_model, 1, N), LG[nx:, :], lam_f)
        blocks = ca.horzsplit(Hs, list(range(0, (N + 1) * (nx + nq), nx + nq)))
        H = ca.diagcat(*blocks, ca.MX(nx, nx))
        # constant part: roughness + ridge on c (the coefficients of stage 0)
        cs = ca.SX.sym("c", m.nc)
        rough, reg = self._coef_terms(cs)
        Hc = np.asarray(ca.evalf(ca.hessian(self.config.lambda_rough * rough / _V_REF_M_S + reg, cs)[0]))
        E = np.zeros((self.nz, m.nc))
        E[2 * nq:nx, :] = np.eye(m.nc)
        H = H + lam_f * ca.DM(ca.sparsify(ca.DM(E @ Hc @ E.T)))
        return ca.Function("hess_lag", [z, P, lam_f, lam_g], [ca.triu(H)], ["x", "p", "lam:f", "lam:g"],
                           ["triu:hess:gamma:x:x"])

    def _coef_terms(self, c):
        """The objective's terms in c alone: the roughness ∫(∂_s u)² of the field (weighed by
        λ_r / v_ref in the objective), and the regularisation (ridge on the field, (g - 1)²
        on the bend gain)."""
        m, o = self.model, self.ocp
        nb = self.basis.n_coef
        Cm = ca.reshape(c[:m.n_field], nb, 3)
        sc2 = np.asarray(self.basis.scale) ** 2
        rough = sum(sc2[ch] * ca.mtimes([Cm[:, ch].T, ca.DM(self.R), Cm[:, ch]]) for ch in range(3))
        reg = o.w_ridge * ca.sumsqr(c[:m.n_field])
        if m.bend:
            reg = reg + o.w_gain * (c[m.n_field] - 1.0) ** 2
        return rough, reg

    # ---- parameters of one solve ------------------------------------------------------
    def walls_near(self, q: np.ndarray) -> np.ndarray:
        """(P, K, 5) the K nearest wall boxes of every wall contact point at q, and (P, M) clearances (m)."""
        m = self.model
        Pw, _ = cd.point_states(q, np.zeros_like(q), m.wall_pts, self.spec)
        W = np.asarray(self.scene.walls, dtype=float).reshape(-1, 5)
        if W.shape[0] == 0:
            return np.tile(np.asarray(_FAR_WALL), (m.P, m.K, 1)), np.full((m.P, 1), np.inf)
        D = np.stack([wall_sdf(Pw, W[j:j + 1], radius=self.spec.radius_m)[0] for j in range(W.shape[0])], axis=1)
        order = np.argsort(D, axis=1)
        idx = np.stack([order[:, min(k, W.shape[0] - 1)] for k in range(m.K)], axis=1)
        return W[idx], D

    def parameters(self, state: PlantState, coefs_guess: np.ndarray, *, eps: float, smooth: float,
                   unit_offsets_rad: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Parameter vector P of a solve, and the initial (q0, v0) (``unit_offsets_rad``: the
        rule's bend, needed, and only allowed, with the curvature channel)."""
        g = state.gait
        unit = self._unit(unit_offsets_rad)
        sig = self._gait_signature(g, self.ocp.bend)
        if sig != self._gait_sig:
            raise ValueError("the state's gait has rate limits/saturation different from the OCP's gait template "
                             f"({sig} vs {self._gait_sig})")
        q0, v0 = state_from_plant(self.mj_model, state)
        if not (np.all(np.isfinite(q0)) and np.all(np.isfinite(v0))):
            raise ValueError("the plant state is not finite")
        Wn, D = self.walls_near(q0)
        if self.scene.walls.size and np.min(D) < -0.01:
            raise InfeasibleState(f"infeasible scene/state: a body point lies {-np.min(D) * 1e3:.1f} mm inside a "
                                  "wall (more than 10 mm): the passage does not contain the body")
        nj = self.spec.n_joints
        corr = self.evaluator.joint_corrections(coefs_guess)
        dp = np.clip(corr[1], -g.max_delta_phase, g.max_delta_phase)
        psi_tgt = np.arange(nj) * (g.params.phase_lag_rad + dp)
        wrap = _TWO_PI * np.round((g.psi - psi_tgt) / _TWO_PI)
        s, lat, head = self.scene.centreline.project_point(*self._head_xy(q0))
        m = self.model
        p = m.param_vector(A=g.params.amplitude_rad, omega=g.params.omega_rad_s, phi=g.params.phase_lag_rad,
                           theta0=g.base_phase, psi0=g.psi, amp0=g.amp, wrap=wrap, b=g.offsets,
                           walls=np.transpose(Wn, (0, 1, 2)).reshape(-1, 5).ravel(),
                           mu=self.ocp.mu_scale * self.scene.params.friction, mu_wall=self.scene.params.friction,
                           eps=eps, smooth=smooth, tangent=[math.cos(head), math.sin(head)],
                           **({"unit_bend": unit, "travel0": g.travel, "tangents": self.link_tangents(q0)}
                              if m.bend else {}))
        return np.concatenate([p, q0, v0]), q0, v0

    def link_tangents(self, q: np.ndarray) -> np.ndarray:
        """(n_links, 2) unit tangents of the centreline where each link centre at q projects."""
        Pc, _ = cd.point_states(q, np.zeros_like(q), self.model.centre_pts, self.spec)
        _, _, head = self.scene.centreline.project(np.asarray(Pc, dtype=float))
        return np.column_stack([np.cos(head), np.sin(head)])

    def _unit(self, unit_offsets_rad) -> np.ndarray | None:
        """The rule's bend, checked against the channel's presence."""
        if not self.ocp.bend:
            if unit_offsets_rad is not None:
                raise ValueError("unit_offsets_rad given, but this OCP has no curvature channel (OCPConfig.bend)")
            return None
        if unit_offsets_rad is None:
            raise ValueError("an OCP with the curvature channel (OCPConfig.bend) needs unit_offsets_rad, "
                             "the rule's bend at the state")
        u = np.asarray(unit_offsets_rad, dtype=float).ravel()
        if u.size != self.spec.n_joints or not np.all(np.isfinite(u)):
            raise ValueError(f"unit_offsets_rad must be {self.spec.n_joints} finite values (rad)")
        return u

    def _cvec(self, coefs: np.ndarray, gain: float | None) -> np.ndarray:
        """The decision vector's constant part: the field's coefficients, then (bend) the gain."""
        c = np.asarray(coefs, dtype=float).reshape(-1)
        if not self.model.bend:
            return c
        return np.concatenate([c, [1.0 if gain is None else float(gain)]])

    def _head_xy(self, q: np.ndarray) -> tuple[float, float]:
        r = self.spec.radius_m
        return float(q[0] + r * math.cos(q[2])), float(q[1] + r * math.sin(q[2]))

    def simulate(self, state: PlantState, coefs: np.ndarray, *, eps: float | None = None,
                 smooth: float | None = None, n_steps: int | None = None, gain: float | None = None,
                 unit_offsets_rad: np.ndarray | None = None) -> dict:
        """Forward-simulate the smooth model (implicit Euler, Newton per step) from a state.

        With the curvature channel, ``gain`` (default 1, the rule's) scales the rule's bend
        ``unit_offsets_rad`` into the travelling offsets' target.

        Returns: dict with ``X`` (nx, n+1), ``U`` (nq, n), ``t`` (n+1,), ``com_speed`` (m/s
        along the centreline tangent over the scored window) and ``residual`` (max |r|).
        """
        e0, s0 = self.ocp.anneal[-1]
        Pv, q0, v0 = self.parameters(state, coefs, eps=e0 if eps is None else eps, smooth=s0 if smooth is None
                                     else smooth, unit_offsets_rad=unit_offsets_rad)
        m = self.model
        n = self.ocp.n_knots if n_steps is None else int(n_steps)
        p = Pv[:m.np]
        x = np.concatenate([q0, v0, self._cvec(coefs, gain)])
        X = [x]
        U = []
        u = np.zeros(m.nq)
        res_max = 0.0
        n_fallback = 0
        for k in range(n):
            tk = (k + 1) * self.h
            xn, u, r = self._robust_step(x, u, tk, self.h, p)
            if r > _TRAJECTORY_OK:  # no root at this step from here: integrate it in 4 sub-steps (guess only)
                n_fallback += 1
                xs_, us_ = x, u
                for j in range(4):
                    xs_, us_, _ = self._robust_step(xs_, us_, tk - self.h + (j + 1) * self.h / 4, self.h / 4, p)
                xn, u = xs_, us_
                r = float(np.max(np.abs(np.asarray(self._res_fn(u, x, tk, self.h, p)))))
            res_max = max(res_max, r)
            x = xn
            X.append(x)
            U.append(u)
        X = np.stack(X, 1)
        U = np.stack(U, 1) if U else np.zeros((m.nq, 0))
        Pc, _ = cd.point_states(X[:m.nq].T, np.zeros((X.shape[1], m.nq)), m.centre_pts, self.spec)
        com = Pc.mean(axis=1)  # (n+1, 2)
        t = self.h * np.arange(n + 1)
        i0 = int(np.searchsorted(t, self.ocp.skip_s - 1e-9))
        if m.bend:  # the stage's progress: each link along its own tangent (`SmoothModel`)
            o, k = m.layout["tangents"]
            T = p[o:o + k].reshape(-1, 2)
            prog = float(np.mean(np.sum(T * (Pc[-1] - Pc[i0]), axis=1)))
        else:
            o, _ = m.layout["tangent"]
            prog = float(p[o:o + 2] @ (com[-1] - com[i0]))
        speed = prog / max(t[-1] - t[i0], 1e-9)
        ok = bool(np.isfinite(speed) and res_max < _TRAJECTORY_OK and np.all(np.isfinite(X)))
        return {"X": X, "U": U, "t": t, "residual": res_max, "p": Pv, "com": com, "com_speed": speed, "ok": ok,
                "n_fallback": n_fallback}

    def _robust_step(self, x: np.ndarray, u: np.ndarray, t: float, h: float, p: np.ndarray):
        """One step of the smooth model: Newton, then KINSOL with line search; (x_next, u, max|r|)."""
        best = None
        for solver, u0 in ((self._step_solve, u), (self._step_solve_ls, u), (self._step_solve_ls, np.zeros_like(u))):
            try:
                uu = np.asarray(solver(u0, x, t, h, p)).ravel()
            except RuntimeError:
                continue
            r = float(np.max(np.abs(np.asarray(self._res_fn(uu, x, t, h, p))))) if np.all(np.isfinite(uu)) \
                else np.inf
            if best is None or r < best[1]:
                best = (uu, r)
            if r < _STEP_CONVERGED:
                break
        uu, r = best if best is not None else (u, np.inf)
        xn, _, _ = self.stage_fn(x, uu, t, h, 0.0, p)
        return np.asarray(xn).ravel(), uu, r

    # ---- solve --------------------------------------------------------------------------
    def solve(self, state: PlantState, *, warm: np.ndarray | None = None, check: bool = True,
              unit_offsets_rad: np.ndarray | None = None, warm_gain: float | None = None) -> TeacherResult:
        """Optimise the correction coefficients from a plant state (see the module docstring).

        Args:
            state: MuJoCo full-physics state and the gait state.
            warm: (3, n_coef) coefficients to start from (default: the previous solution).
            check: run `check_label` in MuJoCo (`check_bend_label` with the curvature channel).
            unit_offsets_rad: with the curvature channel (``OCPConfig.bend``), the rule's bend
                at the state, u_i = -l c(sigma_i) (privileged: `CentrelineSteering.joint_offsets`);
                the label's travelling offsets are g u with the optimised gain g in [0, gain_max].
            warm_gain: the gain to start from (default: the previous solution's, else 1).

        Returns:
            `TeacherResult` (status "solved" only on solver success; ``gain`` and
            ``offsets_rad`` with the curvature channel).

        Raises:
            ValueError: the state is not finite, the body is far inside a wall, its gait
                settings differ from the OCP's, or ``unit_offsets_rad`` does not match the
                channel (missing with it, given without it, not one finite value per joint).
        """
        t0 = time.perf_counter()
        o, m, nb = self.ocp, self.model, self.basis.n_coef
        unit = self._unit(unit_offsets_rad)
        k0 = state.nominal_stiffness_nm_per_rad
        if k0 is not None and abs(float(k0) - m.k0) > 1e-9:
            raise SpecError(f"state captured around a nominal stiffness of {k0:g} N m/rad, but this OCP was built "
                            f"for {m.k0:g}: pass nominal_stiffness_nm_per_rad={k0:g} to OCPTeacher")
        if warm is not None:
            c0 = np.asarray(warm, dtype=float).reshape(3, nb)
        elif self._warm is not None:
            c0 = self._warm["coefs"].copy()
        else:
            c0 = np.zeros((3, nb))
        if warm_gain is not None:
            g0 = float(np.clip(warm_gain, 0.0, o.gain_max))
        else:
            g0 = self._warm.get("gain", 1.0) if self._warm is not None else 1.0
        g0 = g0 if m.bend else None
        # initial guess: the best (smooth-model speed) of the warm start, the nominal gait and
        # the short-wave guess that pipes need (ΔA < 0, Δφ < 0), with the curvature channel
        # at the rule's bend (and the nominal without a bend): the problem is non-convex
        sims: dict = {}
        z0 = None
        if o.multi_start and warm is None:
            e0, s0 = o.anneal[0]
            g1 = 1.0 if m.bend else None
            cands = [(c0, g0), (np.zeros((3, nb)), g1), (self._short_wave_guess(), g1)]
            if m.bend:
                cands.append((np.zeros((3, nb)), 0.0))
            best = None
            for i, (cc, gg) in enumerate(cands):
                if i and any(np.array_equal(cc, d) and gg == h for d, h in cands[:i]):
                    continue
                if o.method == "single_shooting":  # the objective itself, one rollout of the compiled graph
                    Pv, _, _ = self.parameters(state, cc, eps=e0, smooth=s0, unit_offsets_rad=unit)
                    f, r = (float(v) for v in self._shoot_eval(self._cvec(cc, gg), Pv, grad=False)[:2])
                    sims[i] = -f
                    if math.isfinite(f) and r < _TRAJECTORY_OK and (best is None or -f > best[0]):
                        best = (-f, (cc, gg), None)
                    continue
                sim = self.simulate(state, cc, eps=e0, smooth=s0, gain=gg, unit_offsets_rad=unit)
                sims[i] = sim["com_speed"]
                if sim["ok"] and (best is None or sim["com_speed"] > best[0]):
                    best = (sim["com_speed"], (cc, gg), sim)
            if best is not None:
                c0, g0 = best[1]
                if best[2] is not None:
                    z0 = self._pack(best[2]["X"], best[2]["U"])
        # the starts' scores: smooth-model speed (transcription), minus the objective (shooting)
        key = "start_scores" if o.method == "single_shooting" else "start_speeds_m_s"
        stats_all: list = [{key: sims}] if sims else []
        if o.method == "single_shooting":
            return self._finish(state, *self._shoot_with_wrap(state, c0, g0, unit, stats_all), stats_all, unit,
                                check, t0)
        lam_x = lam_g = None
        status, iters, n_evals, obj = "failed: not run", 0, 0, float("nan")
        z = z0
        for attempt in range(2 if o.wrap_resolve else 1):
            wrap_used = self._wrap_of(state, c0)
            for si, (eps, smooth) in enumerate(o.anneal):
                Pv, _, _ = self.parameters(state, c0, eps=eps, smooth=smooth, unit_offsets_rad=unit)
                if z is None:
                    sim = self.simulate(state, c0, eps=eps, smooth=smooth, gain=g0, unit_offsets_rad=unit)
                    z = self._pack(sim["X"], sim["U"])
                args = dict(x0=z, p=Pv, lbx=self.lbz, ubx=self.ubz, lbg=0.0, ubg=0.0)
                if lam_x is not None:
                    args.update(lam_x0=lam_x, lam_g0=lam_g)
                solver = self.solver if si == len(o.anneal) - 1 else self._solver_smooth
                try:
                    sol = solver(**args)
                except RuntimeError as exc:  # evaluation errors (NaN) inside the solver
                    status = f"failed: {exc}"
                    break
                st = solver.stats()
                stats_all.append({"stage": si, "status": st.get("return_status"), "iter": st.get("iter_count"),
                                  "success": bool(st.get("success"))})
                iters += int(st.get("iter_count", 0) or 0)
                n_evals += int(st.get("n_call_nlp_f", 0) or 0)
                z = np.asarray(sol["x"]).ravel()
                obj = float(sol["f"])
                lam_x, lam_g = np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel()
                status = "solved" if st.get("success") else f"failed: {st.get('return_status')}"
            coefs = self._coefs(z)
            # the phase wrap was fixed from the guess: re-solve once if the solution moved it
            if attempt == 0 and o.wrap_resolve and not np.array_equal(self._wrap_of(state, coefs), wrap_used):
                c0 = coefs
                stats_all.append({"wrap_resolve": True})
                continue
            break
        return self._finish(state, z[2 * m.nq:m.nx], status, iters, n_evals, obj, stats_all, unit, check, t0, z=z)

    def _shoot_with_wrap(self, state, c0, g0, unit, stats_all):
        """`_solve_shooting`, re-solved once when the solution moved the phase wrap (as the transcription)."""
        o = self.ocp
        for attempt in range(2 if o.wrap_resolve else 1):
            wrap_used = self._wrap_of(state, c0)
            x, status, iters, n_evals, obj = self._solve_shooting(state, c0, g0, unit, stats_all)
            coefs = x[:self.model.n_field].reshape(3, -1)
            if attempt == 0 and o.wrap_resolve and not np.array_equal(self._wrap_of(state, coefs), wrap_used):
                c0, g0 = coefs, (float(x[-1]) if self.model.bend else None)
                stats_all.append({"wrap_resolve": True})
                continue
            break
        return x, status, iters, n_evals, obj

    def _finish(self, state, cvec, status, iters, n_evals, obj, stats_all, unit, check, t0, *, z=None
                ) -> TeacherResult:
        """The `TeacherResult` of a solve from its decision c (and, transcription, its z)."""
        o, m = self.ocp, self.model
        cvec = np.asarray(cvec, dtype=float)
        coefs = cvec[:m.n_field].reshape(3, self.basis.n_coef).copy()
        gain = float(cvec[m.n_field]) if m.bend else None
        if not (np.all(np.isfinite(coefs)) and (gain is None or math.isfinite(gain))):
            status = "failed: non-finite coefficients"
        Pv, _, _ = self.parameters(state, coefs, eps=o.anneal[-1][0], smooth=o.anneal[-1][1], unit_offsets_rad=unit)
        if z is not None:
            terms, rough = self._terms_fn(z, Pv)
        else:
            _, _, terms, rough = self._shoot_eval(cvec, Pv, grad=False)
        terms = np.asarray(terms).ravel()
        res = TeacherResult(coefs=coefs, objective=obj, status=status, solve_time_s=0.0, n_evals=n_evals,
                            iterations=iters, speed_m_s=float(terms[0] * _V_REF_M_S), teacher=self.name,
                            extra={"stages": stats_all, "terms": terms.tolist(), "rough": float(rough),
                                   "model_speed_m_s": float(terms[0] * _V_REF_M_S), "method": o.method},
                            gain=gain, offsets_rad=None if gain is None else gain * unit)
        res.extra["solve_only_s"] = time.perf_counter() - t0
        self._warm = {"coefs": coefs} if gain is None else {"coefs": coefs, "gain": gain}
        if check:
            res.check = (check_label(self.evaluator, state, coefs, self.config) if gain is None else
                         check_bend_label(self.evaluator, state, coefs, res.offsets_rad, unit, self.config))
        res.solve_time_s = time.perf_counter() - t0
        return res

    def polish(self, state: PlantState, result: TeacherResult, *, unit_offsets_rad: np.ndarray | None = None,
               steps: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 1.0), near_opt_tol_m_s: float = 0.001,
               check: bool = True) -> TeacherResult:
        """The MuJoCo stage after the OCP: a line search from the nominal to the OCP's proposal.

        Candidate λ scales the proposal's field, λ c, and (curvature channel) moves the bend
        gain from the rule's to the proposal's, 1 + λ (g - 1). Each is scored in MuJoCo
        (batched `mujoco.rollout` through the controllers' gait, `FieldEvaluator`) by the
        head's mean speed over the teacher's horizon after its skip, as the shooting
        teacher scores; among the near-optimal steps (within ``near_opt_tol_m_s`` of the
        best) the smallest λ is the label (the least correction MuJoCo supports), which is
        then checked on the continuation the search did not score (`check_label` /
        `check_bend_label`). λ = 0 is the nominal (with the rule's bend): a proposal the
        smooth model got wrong polishes back to it rather than into a worse gait.

        Returns:
            A new `TeacherResult` (``teacher`` "ocp+polish"; the OCP's status, iterations
            and model speed kept; ``extra["polish"]`` the steps, their speeds (m/s) and the
            chosen λ; ``solve_time_s`` the OCP's plus the polish's).
        """
        t0 = time.perf_counter()
        unit = self._unit(unit_offsets_rad)
        lam = np.asarray(steps, dtype=float)
        if lam.size == 0 or lam.size > len(self.evaluator.models) or not np.all((lam >= 0) & (lam <= 1)):
            raise ValueError(f"steps must be 1 to {len(self.evaluator.models)} values in [0, 1], got {steps!r}")
        if not 0.0 <= near_opt_tol_m_s <= 0.1:
            raise ValueError(f"near_opt_tol_m_s={near_opt_tol_m_s} is outside its valid range [0, 0.1] (m/s)")
        C = lam[:, None, None] * np.asarray(result.coefs, dtype=float)[None]
        gains = None
        T = None
        if unit is not None:
            g = 1.0 if result.gain is None else float(result.gain)
            gains = 1.0 + lam * (g - 1.0)
            T = gains[:, None] * unit[None, :]
        cfg = self.config
        v = self.evaluator.evaluate(state, C, horizon_s=cfg.horizon_s, skip_s=cfg.skip_s, travel_offsets=T)["speed_m_s"]
        near = np.flatnonzero(v >= v.max() - near_opt_tol_m_s)
        k = int(near[np.argmin(lam[near])])
        coefs = C[k]
        gain = None if gains is None else float(gains[k])
        res = TeacherResult(coefs=coefs, objective=result.objective, status=result.status, solve_time_s=0.0,
                            n_evals=result.n_evals + len(lam), iterations=result.iterations,
                            speed_m_s=float(v[k]), teacher=f"{result.teacher}+polish",
                            extra={**result.extra, "polish": {"steps": lam.tolist(), "speeds_m_s": v.tolist(),
                                                              "lambda": float(lam[k])}},
                            gain=gain, offsets_rad=None if gain is None else gain * unit)
        if check:
            res.check = (check_label(self.evaluator, state, coefs, cfg) if gain is None else
                         check_bend_label(self.evaluator, state, coefs, res.offsets_rad, unit, cfg))
        res.solve_time_s = result.solve_time_s + time.perf_counter() - t0
        return res

    def _short_wave_guess(self) -> np.ndarray:
        """Coefficients of ΔA ≈ −0.25 rad, Δφ ≈ −0.9 rad (uniform), clipped to the bounds."""
        c = np.zeros((3, self.basis.n_coef))
        sc = self.basis.scale
        c[0, 0] = -0.25 / sc[0]
        c[1, 0] = -0.9 / sc[1]
        return np.clip(c, -self.config.coef_bound, self.config.coef_bound)

    def _wrap_of(self, state: PlantState, coefs: np.ndarray) -> np.ndarray:
        g = state.gait
        corr = self.evaluator.joint_corrections(coefs)
        dp = np.clip(corr[1], -g.max_delta_phase, g.max_delta_phase)
        psi_tgt = np.arange(self.spec.n_joints) * (g.params.phase_lag_rad + dp)
        return np.round((g.psi - psi_tgt) / _TWO_PI)

    def _pack(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        N = self.ocp.n_knots
        return np.concatenate([np.concatenate([X[:, :N], U], axis=0).T.ravel(), X[:, N]])

    def _coefs(self, z: np.ndarray) -> np.ndarray:
        m = self.model
        c = np.asarray(z[2 * m.nq:2 * m.nq + m.n_field], dtype=float)
        return c.reshape(3, self.basis.n_coef)

    def _gain(self, z: np.ndarray) -> float | None:
        """The bend gain of a decision vector (None without the curvature channel)."""
        m = self.model
        return float(z[2 * m.nq + m.n_field]) if m.bend else None
