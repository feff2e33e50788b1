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
"""

from __future__ import annotations

import math
import os
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import mujoco
import numpy as np

from snakeop.dynamics import casadi_dynamics as cd
from snakeop.dynamics.contact import GRAVITY_M_S2, WallContactParams, softplus, wall_sdf
from snakeop.dynamics.pinocchio_model import from_mujoco_state
from snakeop.dynamics.scene import Scene
from snakeop.mpc_baselines.field_basis import FieldBasis, FieldEvaluator, PlantState
from snakeop.mpc_baselines.teacher import TeacherConfig, TeacherResult, check_label, roughness_matrix
from snakeop.serpenoid import CorrectedGait, ImpedanceMap, SerpenoidParams
from snakeop.core.bounds import CorrectionBounds
from snakeop.core.config import known_kwargs
from snakeop.core.contract import SceneInfo
from snakeop.core.provenance import short_hash
from snakeop.control.fixed import fixed_serpenoid
from snakeop.dynamics.rig import Rig

__all__ = ["OCPConfig", "OCPTeacher", "SmoothModel", "sample_plant_state", "state_from_plant"]

_TWO_PI = 2.0 * math.pi
SCHEMES = ("trapezoidal", "implicit_euler")
_FAR_WALL = (100.0, 100.0, 0.0, 0.01, 0.01)  # a dummy box far away (open ground)
_V_REF_M_S = 0.05  # progress speed scale
_SLIP_REF_M_S = 0.05
_P_REF_W = 5.0


@dataclass(frozen=True)
class OCPConfig:
    """Settings of the transcription, the objective and the solver.

    Attributes:
        horizon_s: OCP horizon H (s), in (0, 6].
        n_knots: N knots (h = H/N), in [4, 200].
        skip_s: start of the scored window (s), in [0, H).
        n_walls_per_point: K nearest wall boxes per contact point, in [1, 8].
        hessian: "exact" (default: per-stage blocks, `_hess_lag`) or "limited-memory" (L-BFGS;
            measured to stop at its iteration limit and give worse labels, see benchmarks/targets.py).
        solver: "ipopt" or "fatrop".
        codegen: C-generate the stage function and its derivatives (cached on disk).
        max_iter: iterations per annealing stage.
        tol: solver tolerance of the last (sharpest) annealing stage.
        tol_smooth: tolerance of the smoother stages (they warm-start the next; 1e-2 measured no
            faster and slightly worse labels than 1e-4).
        anneal: (floor friction ε m/s, wall smoothing m) per annealing stage, smooth first.
        mu_scale: calibration factor on the floor friction μ (see `calibrate_friction`).
        w_slip, w_energy, w_torque, w_amp, w_clear, w_ridge: objective weights (O(1) terms).
        pen_tol_m: penetration allowed before the clearance penalty starts (m).
        wrap_resolve: re-solve once when the solution's phase wrap differs from the guess.
        multi_start: without an explicit ``warm``, start from the best (smooth-model speed)
            of the previous solution, the nominal gait and a short-wave guess.
        scheme: "trapezoidal" (q_{k+1} = q_k + h (v_k + v_{k+1})/2, v implicit Euler; default)
            or "implicit_euler" (q_{k+1} = q_k + h v_{k+1}). Measured on open ground at
            h = 0.1 s: the default gait's speed is 20 cm/s (trapezoidal) vs 10 cm/s (implicit
            Euler; 15.6 at h = 0.05) against MuJoCo's 25.9 cm/s.
    """

    horizon_s: float = 2.5
    n_knots: int = 25
    skip_s: float = 0.5
    n_walls_per_point: int = 3
    hessian: str = "exact"
    solver: str = "ipopt"
    codegen: bool = True
    max_iter: int = 60
    tol: float = 1e-4
    tol_smooth: float = 1e-4
    anneal: tuple[tuple[float, float], ...] = ((0.03, 2e-3), (0.01, 5e-4))
    mu_scale: float = 1.0
    w_slip: float = 0.05
    w_energy: float = 0.05
    w_torque: float = 1.0
    w_amp: float = 1.0
    w_clear: float = 1.0
    w_ridge: float = 1e-3
    pen_tol_m: float = 3e-3
    wrap_resolve: bool = True
    multi_start: bool = True
    scheme: str = "trapezoidal"

    def __post_init__(self) -> None:
        if self.scheme not in SCHEMES:
            raise ValueError(f"scheme={self.scheme!r} must be one of {SCHEMES}")
        if not 0 < self.horizon_s <= 6:
            raise ValueError(f"horizon_s={self.horizon_s} is outside its valid range (0, 6]")
        if not (isinstance(self.n_knots, int) and 4 <= self.n_knots <= 200):
            raise ValueError(f"n_knots={self.n_knots!r} is outside its valid range [4, 200]")
        if not 0 <= self.skip_s < self.horizon_s:
            raise ValueError(f"skip_s={self.skip_s} must be in [0, horizon_s={self.horizon_s})")
        if not (isinstance(self.n_walls_per_point, int) and 1 <= self.n_walls_per_point <= 8):
            raise ValueError(f"n_walls_per_point={self.n_walls_per_point!r} is outside its valid range [1, 8]")
        if self.hessian not in ("limited-memory", "exact"):
            raise ValueError(f"hessian={self.hessian!r} must be 'limited-memory' or 'exact'")
        if self.solver not in ("ipopt", "fatrop"):
            raise ValueError(f"solver={self.solver!r} must be 'ipopt' or 'fatrop'")
        if not (isinstance(self.max_iter, int) and 1 <= self.max_iter <= 10_000):
            raise ValueError(f"max_iter={self.max_iter!r} is outside its valid range [1, 10000]")
        for nm in ("tol", "tol_smooth"):
            if not 0 < getattr(self, nm) < 1:
                raise ValueError(f"{nm}={getattr(self, nm)} is outside its valid range (0, 1)")
        if not self.anneal or any(len(a) != 2 or not (0 < a[0] <= 1 and 0 < a[1] <= 0.05) for a in self.anneal):
            raise ValueError(f"anneal={self.anneal!r} must be non-empty (eps in (0, 1] m/s, smoothing in (0, 0.05] m)")
        if not 0 < self.mu_scale <= 3:
            raise ValueError(f"mu_scale={self.mu_scale} is outside its valid range (0, 3]")
        for nm in ("w_slip", "w_energy", "w_torque", "w_amp", "w_clear", "w_ridge"):
            v = getattr(self, nm)
            if not (math.isfinite(v) and 0 <= v <= 1e4):
                raise ValueError(f"{nm}={v!r} is outside its valid range [0, 1e4]")
        if not 0 <= self.pen_tol_m <= 0.02:
            raise ValueError(f"pen_tol_m={self.pen_tol_m} is outside its valid range [0, 0.02]")

    @classmethod
    def from_dict(cls, d: dict) -> "OCPConfig":
        """Build from a mapping; unknown keys are errors (SpecError)."""
        return cls(**known_kwargs(cls, d))


# ---------------------------------------------------------------------------------
# smooth helpers (CasADi SX)
# ---------------------------------------------------------------------------------


def _sabs(x, eps: float = 1e-4):
    return ca.sqrt(x * x + eps * eps)


def _sat(x, L: float, knee: float):
    """CasADi twin of `snakeop.serpenoid.corrected.sat` (C2, identity below knee·L)."""
    x0 = knee * L
    w = L - x0
    ax = ca.fabs(x)
    return ca.if_else(ax > x0, ca.sign(x) * (x0 + w * ca.tanh((ax - x0) / w)), x)


def _clip_s(x, lo: float, hi: float, width: float):
    """Smooth clip of x to [lo, hi] (softplus corners of the given width)."""
    return lo + softplus(x - lo, width) - softplus(x - hi, width)


def _ramp(e, s):
    """≈ sign(e) min(|e|, s): the displacement a rate limiter makes towards a target e."""
    return e / (1.0 + (e / s) ** 4) ** 0.25


# ---------------------------------------------------------------------------------
# the smooth model: stage function and its parameters
# ---------------------------------------------------------------------------------


class SmoothModel:
    """The per-stage CasADi function of the OCP (and the smooth model's forward simulation).

    Args:
        spec: the robot (`SnakeSpec`).
        basis: the field basis.
        n_walls_per_point: K wall boxes per contact point.
        gait_limits: (limit_rad, knee) of the command saturation.
        gait_rates: (max_amp_rate rad/s, max_phase_rate rad/s, max_delta_amp rad,
            max_delta_phase rad, max_amplitude_rad).

    The stage function ``stage(x[45], u[18], t, h, w, p) -> (x_next[45], r_dyn[18], terms[6])``:
    x = (q, v, c), u = a, t = time of the stage's end knot (s), h the step (s), w the
    scoring weight (1/T_scored inside the scored window, else 0), p the parameters
    (`param_vector`). ``terms`` = (progress m/s contribution, slip, energy, torque margin,
    amplitude margin, clearance), each already O(1)-scaled per unit time.
    """

    def __init__(self, spec, basis: FieldBasis, *, n_walls_per_point: int, gait_limits: tuple[float, float],
                 gait_rates: tuple[float, float, float, float, float], pen_tol_m: float = 3e-3,
                 scheme: str = "trapezoidal") -> None:
        if scheme not in SCHEMES:
            raise ValueError(f"scheme={scheme!r} must be one of {SCHEMES}")
        self.scheme = scheme
        self.spec = spec
        self.basis = basis
        self.nq = 3 + spec.n_joints
        self.nj = spec.n_joints
        self.nc = 3 * basis.n_coef
        self.nx = 2 * self.nq + self.nc
        self.K = n_walls_per_point
        self.floor_pts = cd.capsule_points(spec, per_link=2)
        ell = spec.link_length_m
        self.wall_pts = tuple([(k, 0.0, 0.0) for k in range(spec.n_links)] + [(spec.n_links - 1, -ell, 0.0)])
        self.centre_pts = cd.capsule_points(spec, per_link=1)
        self.P = len(self.wall_pts)
        self.gait_limits = tuple(float(x) for x in gait_limits)
        self.gait_rates = tuple(float(x) for x in gait_rates)
        self.pen_tol_m = float(pen_tol_m)
        imp = ImpedanceMap(spec)
        self._imp = (imp.k0, imp.k_range, imp.c_range, imp._two_zeta_sqrt_j, imp.config.alpha)
        # parameter layout
        nj = self.nj
        self.layout = {}
        off = 0
        for name, size in (("A", 1), ("omega", 1), ("phi", 1), ("theta0", 1), ("psi0", nj), ("amp0", nj),
                           ("wrap", nj), ("b", nj), ("walls", self.P * self.K * 5), ("mu", 1), ("mu_wall", 1),
                           ("eps", 1), ("smooth", 1), ("tangent", 2)):
            self.layout[name] = (off, size)
            off += size
        self.np = off
        self.stage = self._build()

    def key(self) -> str:
        """Cache key of the stage function: spec hash, basis, K, gait and contact settings.

        (`_compile_with_derivatives` also hashes the function's serialisation, so any change
        of the model's maths gives a new build.)"""
        txt = repr((cd.spec_hash(self.spec), self.basis, self.K, self.gait_limits, self.gait_rates, self.pen_tol_m,
                    self.scheme))
        return short_hash(txt, 16)

    def param_vector(self, **kw) -> np.ndarray:
        """Pack named parameters (see the layout) into the flat vector p."""
        p = np.zeros(self.np)
        missing = set(self.layout) - set(kw)
        unknown = set(kw) - set(self.layout)
        if missing or unknown:
            raise ValueError(f"param_vector: missing {sorted(missing)}, unknown {sorted(unknown)}")
        for nm, val in kw.items():
            o, n = self.layout[nm]
            v = np.asarray(val, dtype=float).ravel()
            if v.size != n:
                raise ValueError(f"parameter {nm} must have {n} entries, got {v.size}")
            p[o:o + n] = v
        return p

    def _p(self, p, name):
        o, n = self.layout[name]
        return p[o:o + n]

    # ---- model pieces -----------------------------------------------------------
    def gait_target(self, t, c, p):
        """(q*, k, damping, amplitude) at time t for coefficients c (SX)."""
        sp, nj = self.spec, self.nj
        L, knee = self.gait_limits
        r_amp, r_phase, max_da, max_dp, a_max = self.gait_rates
        nb = self.basis.n_coef
        Bj = ca.DM(self.basis.matrix(np.asarray(sp.joint_s)))  # (nj, nb)
        sc = self.basis.scale
        C = ca.reshape(c, nb, 3)  # column ch = channel coefficients
        da = sc[0] * ca.mtimes(Bj, C[:, 0])
        dp = sc[1] * ca.mtimes(Bj, C[:, 1])
        dk = sc[2] * ca.mtimes(Bj, C[:, 2])
        da = _sat(da, max_da + 1e-9, 0.9) if max_da > 0 else 0 * da
        dp = _sat(dp, max_dp + 1e-9, 0.9) if max_dp > 0 else 0 * dp
        dk = _sat(dk, 1.0, 0.9)
        A, w, phi = self._p(p, "A"), self._p(p, "omega"), self._p(p, "phi")
        a_tgt = _clip_s(A + da, 0.0, a_max, 0.01)
        amp = self._p(p, "amp0") + _ramp(a_tgt - self._p(p, "amp0"), r_amp * t + 1e-6)
        idx = ca.DM(np.arange(nj, dtype=float))
        psi_tgt = idx * (phi + dp) + self._p(p, "wrap")
        psi = self._p(p, "psi0") + _ramp(psi_tgt - self._p(p, "psi0"), r_phase * t + 1e-6)
        x = amp * ca.sin(self._p(p, "theta0") + w * t + psi) + self._p(p, "b")
        q_star = _sat(x, L, knee)
        k0, (klo, khi), (clo, chi), tz, alpha = self._imp
        k = _clip_s(k0 * ca.exp(alpha * dk), klo, khi, 0.2)
        damp = _clip_s(tz * ca.sqrt(k), clo, chi, 0.005)
        return q_star, k, damp, amp

    def servo_torque(self, q, v, t, c, p):
        """Joint torques (nj,) of the impedance servos, smoothly saturated at peak torque."""
        qs, k, damp, _ = self.gait_target(t, c, p)
        raw = k * (qs - q[3:]) - damp * v[3:]
        return _sat(raw, self.spec.actuator.peak_torque_nm, 0.8), raw

    def contact_tau(self, q, v, p):
        """Generalised contact force (nq,): floor friction + walls; and the wall clearances (P,)."""
        sp = self.spec
        mu = self._p(p, "mu")
        eps = self._p(p, "eps")
        Pf, Vf = cd.point_states(q, v, self.floor_pts, sp)
        _, _, ths = cd.link_frames(q, None, sp)
        N = sp.link_mass_kg * GRAVITY_M_S2 / 2.0
        mn = mu
        mt = mu / sp.friction_anisotropy
        F = []
        for i, (link, _, _) in enumerate(self.floor_pts):
            cth, sth = ca.cos(ths[link]), ca.sin(ths[link])
            vx, vy = Vf[i, 0], Vf[i, 1]
            vt = cth * vx + sth * vy
            vn = -sth * vx + cth * vy
            kk = -N / ca.sqrt((mt * vt) ** 2 + (mn * vn) ** 2 + (mn * eps) ** 2)
            ft, fn = kk * mt * mt * vt, kk * mn * mn * vn
            F.append(ca.horzcat(cth * ft - sth * fn, sth * ft + cth * fn))
        tau = cd.generalized_force(q, self.floor_pts, ca.vertcat(*F), sp)
        # walls: each point against its own K boxes
        Pw, Vw = cd.point_states(q, v, self.wall_pts, sp)
        walls = ca.reshape(self._p(p, "walls"), 5, self.P * self.K).T  # rows = boxes
        s = self._p(p, "smooth")
        wp = WallContactParams()
        mu_w = self._p(p, "mu_wall")
        Fw, ds = [], []
        for i in range(self.P):
            W = walls[i * self.K:(i + 1) * self.K, :]
            d, n = wall_sdf(Pw[i, :], W, radius=sp.radius_m, blend_m=wp.blend_m, corner_m=wp.corner_m)
            nx, ny = n[0, 0], n[0, 1]
            vx, vy = Vw[i, 0], Vw[i, 1]
            pen = -d[0]
            rate = -(vx * nx + vy * ny)
            gate = 0.5 * (1.0 + ca.tanh(0.5 * pen / s))
            raw = wp.stiffness_n_per_m * softplus(pen, s) + wp.damping_ns_per_m * rate * gate
            fn = gate * softplus(raw, wp.force_smoothing_n)
            vt = -vx * ny + vy * nx
            ft = -mu_w * fn * vt / ca.sqrt(vt * vt + wp.slip_eps_m_s ** 2)
            Fw.append(ca.horzcat(fn * nx - ft * ny, fn * ny + ft * nx))
            ds.append(d[0])
        tau = tau + cd.generalized_force(q, self.wall_pts, ca.vertcat(*Fw), sp)
        return tau, ca.vertcat(*ds)

    def com(self, q):
        """Mean of the link centres (= CoM, equal links), (2,)."""
        P, _ = cd.point_states(q, ca.SX.zeros(self.nq), self.centre_pts, self.spec)
        return ca.sum1(P).T / len(self.centre_pts)

    def dyn_residual(self, q, v, a, t, c, p):
        """rnea(q, v, a) − τ_servo − τ_contact (nq,), and the pieces for the cost."""
        sp = self.spec
        tau_j, raw = self.servo_torque(q, v, t, c, p)
        tau_c, ds = self.contact_tau(q, v, p)
        tau_act = ca.vertcat(ca.SX.zeros(3), tau_j)
        return cd.rnea(q, v, a, sp) - tau_act - tau_c, tau_j, raw, ds

    def _build(self) -> ca.Function:
        sp, nq, nc = self.spec, self.nq, self.nc
        x = ca.SX.sym("x", self.nx)
        u = ca.SX.sym("u", nq)
        t = ca.SX.sym("t")
        h = ca.SX.sym("h")
        w = ca.SX.sym("w")
        p = ca.SX.sym("p", self.np)
        q, v, c = x[:nq], x[nq:2 * nq], x[2 * nq:]
        v1 = v + h * u
        q1 = q + h * v1 if self.scheme == "implicit_euler" else q + h * v + 0.5 * h * h * u
        r, tau_j, raw, ds = self.dyn_residual(q1, v1, u, t, c, p)
        # cost terms
        tan = self._p(p, "tangent")
        prog = ca.dot(tan, self.com(q1) - self.com(q))  # m over this step
        _, V = cd.point_states(q1, v1, self.centre_pts, sp)
        _, _, ths = cd.link_frames(q1, None, sp)
        slip = 0
        for i, (link, _, _) in enumerate(self.centre_pts):
            vn = -ca.sin(ths[link]) * V[i, 0] + ca.cos(ths[link]) * V[i, 1]
            slip = slip + vn * vn
        slip = slip / len(self.centre_pts) / _SLIP_REF_M_S ** 2
        act = sp.actuator
        kt = act.torque_per_amp_nm
        qd = v1[3:]
        cur = tau_j / kt + act.no_load_current_a * ca.tanh(qd / 0.05)
        power = ca.sum1(cur * cur * act.winding_resistance_ohm + softplus(tau_j * qd, 0.01)) / _P_REF_W
        tp = act.peak_torque_nm
        torque_m = ca.sum1(softplus(_sabs(raw) - 0.8 * tp, 0.02) ** 2) / (self.nj * (0.2 * tp) ** 2)
        _, _, _, amp = self.gait_target(t, c, p)
        L = self.gait_limits[0]
        amp_m = ca.sum1(softplus(amp - 0.8 * L, 0.01) ** 2) / (self.nj * (0.2 * L) ** 2)
        clear = ca.sum1(softplus(-ds - self.pen_tol_m, 5e-4) ** 2) / (self.P * 1e-3 ** 2)
        terms = ca.vertcat(w * prog / _V_REF_M_S, w * h * slip, w * h * power, h * torque_m, h * amp_m, h * clear)
        x1 = ca.vertcat(q1, v1, c)
        return ca.Function("snake_stage", [x, u, t, h, w, p], [x1, r, terms],
                           ["x", "u", "t", "h", "w", "p"], ["x_next", "r_dyn", "terms"])


def _jacobian_wrt(fn: ca.Function, n_diff: int, name: str) -> ca.Function:
    """``fn.jacobian()``'s signature, with derivatives only w.r.t. the first ``n_diff`` inputs.

    The other inputs (time, step, weights, parameters) are constants of the NLP, so their
    blocks are structurally zero: CasADi's own ``jacobian()`` would differentiate w.r.t.
    the ~300 parameters too and make the compiled code many times slower.
    """
    ins = [ca.SX.sym(fn.name_in(i), fn.sparsity_in(i)) for i in range(fn.n_in())]
    outs = fn(*ins)
    outs = [outs] if isinstance(outs, ca.SX) else list(outs)
    outs_sym = [ca.SX.sym("out_" + fn.name_out(j), fn.sparsity_out(j)) for j in range(fn.n_out())]
    jac, names = [], []
    for j in range(fn.n_out()):
        for i in range(fn.n_in()):
            names.append(f"jac_{fn.name_out(j)}_{fn.name_in(i)}")
            if i < n_diff:
                jac.append(ca.jacobian(ca.vec(outs[j]), ca.vec(ins[i])))
            else:
                jac.append(ca.SX(outs[j].numel(), ins[i].numel()))
    return ca.Function(name, ins + outs_sym, jac, [fn.name_in(i) for i in range(fn.n_in())]
                       + ["out_" + fn.name_out(j) for j in range(fn.n_out())], names)


def _compile_with_derivatives(fn: ca.Function, *, key: str, n_diff: int, hessian: bool) -> ca.Function:
    """C-generate fn with its Jacobian (and the Jacobian's Jacobian) into one cached .so.

    CasADi's `external` finds derivatives by name (``jac_<name>``, ``jac_jac_<name>``),
    so the NLP's gradients (and, with ``hessian``, second derivatives) run compiled code.
    Only the first ``n_diff`` inputs are differentiated (`_jacobian_wrt`). Cached like
    `casadi_dynamics.compile_function` (same folder), keyed by ``key``, the function's
    serialisation and the CasADi version.
    """
    cdir = cd._cache_dir()
    cdir.mkdir(parents=True, exist_ok=True)
    h = short_hash(key + fn.serialize() + ca.__version__ + str(hessian) + str(n_diff), 16)
    name = f"{fn.name()}_{h}"
    so = cdir / f"{name}.so"
    if not so.exists():
        with tempfile.TemporaryDirectory(dir=cdir) as tmp:
            cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
            cg.add(fn)
            J = _jacobian_wrt(fn, n_diff, "jac_" + fn.name())
            cg.add(J)
            if hessian:
                cg.add(_jacobian_wrt(J, n_diff, "jac_jac_" + fn.name()))
            cg.generate(tmp + os.sep)
            tmp_so = Path(tmp) / f"{name}.so"
            subprocess.run(["gcc", "-O1", "-fPIC", "-shared", str(Path(tmp) / f"{name}.c"), "-o", str(tmp_so)],
                           check=True, capture_output=True)
            os.replace(tmp_so, so)
    return ca.external(fn.name(), str(so))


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
    return PlantState.capture(rig, ctrl.gait)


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
    """

    name = "ocp"

    def __init__(self, scene: Scene, *, config: TeacherConfig = TeacherConfig(), basis: FieldBasis | None = None,
                 ocp: OCPConfig = OCPConfig(), gait_template=None) -> None:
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
                                             g.max_amplitude_rad), pen_tol_m=ocp.pen_tol_m, scheme=ocp.scheme)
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
