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
from snakeop.mpc_baselines.teacher import TeacherConfig, TeacherResult, check_label, roughness_matrix
from snakeop.serpenoid import CorrectedGait, SerpenoidParams


__all__ = ["OCPConfig", "OCPTeacher", "SmoothModel", "sample_plant_state", "state_from_plant"]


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
        self._gait_sig = self._gait_signature(gait_template)
        t_build = time.perf_counter()
        g = gait_template
        self.model = SmoothModel(self.spec, self.basis, n_walls_per_point=ocp.n_walls_per_point,
                                 gait_limits=(g.limits.limit_rad, g.limits.knee),
                                 gait_rates=(g.max_amp_rate, g.max_phase_rate, g.max_delta_amp, g.max_delta_phase,
                                             g.max_amplitude_rad), pen_tol_m=ocp.pen_tol_m, scheme=ocp.scheme,
                                 nominal_stiffness_nm_per_rad=nominal_stiffness_nm_per_rad)
        self.mj_model = scene.compile()
        self.evaluator = FieldEvaluator(scene, basis=self.basis, max_batch=2 + len(config.const_amp_grid))
        self.R = roughness_matrix(self.basis)
        self._warm: dict | None = None
        self._build()
        self.build_time_s = time.perf_counter() - t_build  # model, code generation (or cache), nlpsol

    @staticmethod
    def _gait_signature(g) -> tuple:
        return (round(g.limits.limit_rad, 9), g.limits.knee, g.max_amp_rate, g.max_phase_rate, g.max_delta_amp,
                g.max_delta_phase, round(g.max_amplitude_rad, 9))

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
        nb = self.basis.n_coef
        Cm = ca.reshape(c, nb, 3)
        sc2 = np.asarray(self.basis.scale) ** 2
        rough = sum(sc2[ch] * ca.mtimes([Cm[:, ch].T, ca.DM(self.R), Cm[:, ch]]) for ch in range(3))
        # λ_r weighs ∫(∂_s u)² against speed in m/s (as in the shooting teacher); speeds here are
        # in units of v_ref, hence the factor 1/v_ref
        f = ca.sum2(ca.mtimes(weights.T, Tm)) + self.config.lambda_rough * rough / _V_REF_M_S \
            + o.w_ridge * ca.sumsqr(c)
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
        # bounds: coefficients boxed (stage 0 only: the gap constraints carry them)
        lbz = -np.inf * np.ones(self.nz)
        ubz = np.inf * np.ones(self.nz)
        cb = self.config.coef_bound
        lbz[2 * nq:nx] = -cb
        ubz[2 * nq:nx] = cb
        self.lbz, self.ubz = lbz, ubz
        # forward simulation of the smooth model: Newton on the stage's dynamics residual
        xs, ts_, ps = ca.MX.sym("x", nx), ca.MX.sym("t"), ca.MX.sym("p", m.np)
        us = ca.MX.sym("u", nq)
        _, r, _ = stage(xs, us, ts_, h, 0.0, ps)  # the compiled stage (with its Jacobian) when codegen
        hs_ = ca.MX.sym("h")
        _, r_h, _ = stage(xs, us, ts_, hs_, 0.0, ps)
        res = ca.Function("res", [us, xs, ts_, hs_, ps], [r_h])
        self._res_fn = res
        self._step_solve = ca.rootfinder("fwd", "newton", res, {"abstol": 1e-10, "max_iter": 30,
                                                                "error_on_fail": False})
        self._step_solve_ls = ca.rootfinder("fwd_ls", "kinsol", res, {"strategy": "linesearch", "abstol": 1e-10,
                                                                      "max_iter": 200, "error_on_fail": False,
                                                                      "print_level": 0})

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
        nb = self.basis.n_coef
        Cm = ca.reshape(cs, nb, 3)
        sc2 = np.asarray(self.basis.scale) ** 2
        rough = sum(sc2[ch] * ca.mtimes([Cm[:, ch].T, ca.DM(self.R), Cm[:, ch]]) for ch in range(3))
        Hc = np.asarray(ca.evalf(ca.hessian(self.config.lambda_rough * rough / _V_REF_M_S + o.w_ridge * ca.sumsqr(cs),
                                            cs)[0]))
        E = np.zeros((self.nz, m.nc))
        E[2 * nq:nx, :] = np.eye(m.nc)
        H = H + lam_f * ca.DM(ca.sparsify(ca.DM(E @ Hc @ E.T)))
        return ca.Function("hess_lag", [z, P, lam_f, lam_g], [ca.triu(H)], ["x", "p", "lam:f", "lam:g"],
                           ["triu:hess:gamma:x:x"])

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

    def parameters(self, state: PlantState, coefs_guess: np.ndarray, *, eps: float, smooth: float
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Parameter vector P of a solve, and the initial (q0, v0)."""
        g = state.gait
        if self._gait_signature(g) != self._gait_sig:
            raise ValueError("the state's gait has rate limits/saturation different from the OCP's gait template "
                             f"({self._gait_signature(g)} vs {self._gait_sig})")
        q0, v0 = state_from_plant(self.mj_model, state)
        if not (np.all(np.isfinite(q0)) and np.all(np.isfinite(v0))):
            raise ValueError("the plant state is not finite")
        Wn, D = self.walls_near(q0)
        if self.scene.walls.size and np.min(D) < -0.01:
            raise ValueError(f"infeasible scene/state: a body point lies {-np.min(D) * 1e3:.1f} mm inside a wall "
                             "(more than 10 mm): the passage does not contain the body")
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
                           eps=eps, smooth=smooth, tangent=[math.cos(head), math.sin(head)])
        return np.concatenate([p, q0, v0]), q0, v0

    def _head_xy(self, q: np.ndarray) -> tuple[float, float]:
        r = self.spec.radius_m
        return float(q[0] + r * math.cos(q[2])), float(q[1] + r * math.sin(q[2]))

    def simulate(self, state: PlantState, coefs: np.ndarray, *, eps: float | None = None,
                 smooth: float | None = None, n_steps: int | None = None) -> dict:
        """Forward-simulate the smooth model (implicit Euler, Newton per step) from a state.

        Returns: dict with ``X`` (nx, n+1), ``U`` (nq, n), ``t`` (n+1,), ``com_speed`` (m/s
        along the centreline tangent over the scored window) and ``residual`` (max |r|).
        """
        e0, s0 = self.ocp.anneal[-1]
        Pv, q0, v0 = self.parameters(state, coefs, eps=e0 if eps is None else eps, smooth=s0 if smooth is None
                                     else smooth)
        m = self.model
        n = self.ocp.n_knots if n_steps is None else int(n_steps)
        p = Pv[:m.np]
        x = np.concatenate([q0, v0, np.asarray(coefs, float).reshape(3, -1).ravel()])
        X = [x]
        U = []
        u = np.zeros(m.nq)
        res_max = 0.0
        n_fallback = 0
        for k in range(n):
            tk = (k + 1) * self.h
            xn, u, r = self._robust_step(x, u, tk, self.h, p)
            if r > 1e-6:  # no root at this step from here: integrate it in 4 sub-steps (guess only)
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
        tan = p[m.layout["tangent"][0]:m.layout["tangent"][0] + 2]
        t = self.h * np.arange(n + 1)
        i0 = int(np.searchsorted(t, self.ocp.skip_s - 1e-9))
        speed = float(tan @ (com[-1] - com[i0]) / max(t[-1] - t[i0], 1e-9))
        ok = bool(np.isfinite(speed) and res_max < 1e-6 and np.all(np.isfinite(X)))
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
            if r < 1e-8:
                break
        uu, r = best if best is not None else (u, np.inf)
        xn, _, _ = self.stage_fn(x, uu, t, h, 0.0, p)
        return np.asarray(xn).ravel(), uu, r

    # ---- solve --------------------------------------------------------------------------
    def solve(self, state: PlantState, *, warm: np.ndarray | None = None, check: bool = True) -> TeacherResult:
        """Optimise the correction coefficients from a plant state (see the module docstring).

        Args:
            state: MuJoCo full-physics state and the gait state.
            warm: (3, n_coef) coefficients to start from (default: the previous solution).
            check: run `check_label` in MuJoCo.

        Returns:
            `TeacherResult` (status "solved" only on solver success).

        Raises:
            ValueError: the state is not finite, the body is far inside a wall, or its gait
                settings differ from the OCP's.
        """
        t0 = time.perf_counter()
        o, m, nb = self.ocp, self.model, self.basis.n_coef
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
        # initial guess: the best (smooth-model speed) of the warm start, the nominal gait and
        # the short-wave guess that pipes need (ΔA < 0, Δφ < 0): the problem is non-convex
        sims: dict = {}
        z0 = None
        if o.multi_start and warm is None:
            e0, s0 = o.anneal[0]
            cands = [c0, np.zeros((3, nb)), self._short_wave_guess()]
            best = None
            for i, cc in enumerate(cands):
                if i and any(np.array_equal(cc, d) for d in cands[:i]):
                    continue
                sim = self.simulate(state, cc, eps=e0, smooth=s0)
                sims[i] = sim["com_speed"]
                if sim["ok"] and (best is None or sim["com_speed"] > best[0]):
                    best = (sim["com_speed"], cc, sim)
            if best is not None:
                c0 = best[1]
                z0 = self._pack(best[2]["X"], best[2]["U"])
        stats_all: list = [{"start_speeds_m_s": sims}] if sims else []
        lam_x = lam_g = None
        status, iters, n_evals, obj = "failed: not run", 0, 0, float("nan")
        z = z0
        for attempt in range(2 if o.wrap_resolve else 1):
            wrap_used = self._wrap_of(state, c0)
            for si, (eps, smooth) in enumerate(o.anneal):
                Pv, _, _ = self.parameters(state, c0, eps=eps, smooth=smooth)
                if z is None:
                    sim = self.simulate(state, c0, eps=eps, smooth=smooth)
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
        coefs = self._coefs(z)
        if not np.all(np.isfinite(coefs)):
            status = "failed: non-finite coefficients"
        Pv, _, _ = self.parameters(state, coefs, eps=o.anneal[-1][0], smooth=o.anneal[-1][1])
        terms, rough = self._terms_fn(z, Pv)
        terms = np.asarray(terms).ravel()
        res = TeacherResult(coefs=coefs, objective=obj, status=status, solve_time_s=0.0, n_evals=n_evals,
                            iterations=iters, speed_m_s=float(terms[0] * _V_REF_M_S), teacher=self.name,
                            extra={"stages": stats_all, "terms": terms.tolist(), "rough": float(rough),
                                   "model_speed_m_s": float(terms[0] * _V_REF_M_S)})
        res.extra["solve_only_s"] = time.perf_counter() - t0
        self._warm = {"coefs": coefs}
        if check:
            res.check = check_label(self.evaluator, state, coefs, self.config)
        res.solve_time_s = time.perf_counter() - t0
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
        c = np.asarray(z[2 * m.nq:m.nx], dtype=float)
        return c.reshape(3, self.basis.n_coef)
