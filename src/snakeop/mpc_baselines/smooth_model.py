"""The OCP's smooth model: its configuration, the CasADi stage function, compiled derivatives.

`SmoothModel` is the stage function of the transcription (gait target, servo torques,
the `contact` module's wall law, the dynamics residual) with its parameter layout;
`_compile_with_derivatives` compiles and caches it with its derivatives. The
transcription, the solver and the teacher are in `snakeop.mpc_baselines.ocp`.
"""

from __future__ import annotations

import math
import os
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from snakeop.core.config import known_kwargs
from snakeop.core.provenance import short_hash
from snakeop.dynamics import casadi_dynamics as cd
from snakeop.dynamics.contact import GRAVITY_M_S2, WallContactParams, softplus, wall_sdf
from snakeop.mpc_baselines.field_basis import FieldBasis
from snakeop.serpenoid import ImpedanceMap

__all__ = ["METHODS", "OCPConfig", "SCHEMES", "SmoothModel"]

_TWO_PI = 2.0 * math.pi
SCHEMES = ("trapezoidal", "implicit_euler")
METHODS = ("transcription", "single_shooting")
ROLLOUTS = ("numeric", "graph")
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
        method: "transcription" (direct transcription, IPOPT or fatrop on (x, u, c); default) or
            "single_shooting" (in c alone: the smooth model rolled out by Newton steps, the
            gradient by automatic differentiation through the roots, L-BFGS-B on the box of c;
            ``hessian`` and ``solver`` do not apply).
        shoot_ftol: "single_shooting": relative objective decrease below which L-BFGS-B stops.
        rollout: "single_shooting": how J(c) and its gradient are evaluated: "numeric" (default;
            `snakeop.mpc_baselines.shooting`: damped Newton per step warm-started from the last
            rollout's roots, the adjoint of the implicit steps) or "graph" (the steps unrolled
            in one CasADi graph, differentiated through its rootfinders; measured against each
            other in `benchmarks/ocp.py`).
        bend: carry the curvature channel: one more decision, the bend gain g, scaling the
            privileged rule's bend u_i = -l c(sigma_i) into the gait's travelling offsets
            (`SmoothModel`; the solve then needs ``unit_offsets_rad``).
        gain_max: upper bound of g (the lower is 0: the rule's direction, never against it).
        w_gain: weight of (g - 1)^2: where bending does not change the objective (a straight),
            the label keeps the rule's gain, the bend teacher's tie-break.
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
    method: str = "transcription"
    shoot_ftol: float = 1e-6
    rollout: str = "numeric"
    bend: bool = False
    gain_max: float = 2.0
    w_gain: float = 1e-3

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
        if self.method not in METHODS:
            raise ValueError(f"method={self.method!r} must be one of {METHODS}")
        if self.rollout not in ROLLOUTS:
            raise ValueError(f"rollout={self.rollout!r} must be one of {ROLLOUTS}")
        if not 0 < self.shoot_ftol < 1:
            raise ValueError(f"shoot_ftol={self.shoot_ftol} is outside its valid range (0, 1)")
        if not isinstance(self.bend, bool):
            raise ValueError(f"bend={self.bend!r} must be True or False")
        if not (math.isfinite(self.gain_max) and 0 < self.gain_max <= 3):
            raise ValueError(f"gain_max={self.gain_max!r} is outside its valid range (0, 3]")
        if not (math.isfinite(self.w_gain) and 0 <= self.w_gain <= 1e4):
            raise ValueError(f"w_gain={self.w_gain!r} is outside its valid range [0, 1e4]")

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
        travel_rate_rad_s: with ``bend``, the rate limit of the travelling offsets (the
            gait's ``max_travel_rate``).
        bend: carry the curvature channel (below).

    The stage function ``stage(x[45], u[18], t, h, w, p) -> (x_next[45], r_dyn[18], terms[6])``
    (and ``residual(u, x, t, h, p) -> r_dyn``, the same residual on its own):
    x = (q, v, c), u = a, t = time of the stage's end knot (s), h the step (s), w the
    scoring weight (1/T_scored inside the scored window, else 0), p the parameters
    (`param_vector`). ``terms`` = (progress m/s contribution, slip, energy, torque margin,
    amplitude margin, clearance), each already O(1)-scaled per unit time.

    The curvature channel (``bend``): c gains one entry, the bend gain g (x is then 46
    long), and p the rule's bend u (``unit_bend``, u_i = -l c(sigma_i) at the state,
    privileged) and the gait's travelling offsets at the state (``travel0``). Joint i's
    travelling offset goes from travel0_i towards g u_i, clipped to the room beside the
    wave, max(0, knee L - a_i(t) - |b_i|) (smooth), at the travelling rate limit (the
    `_ramp` of the other channels): `CorrectedGait.step` with the target held over the
    horizon, as the bend teacher's candidates. Holding it is the follow-the-leader delay
    line over a horizon in which the body advances less than a link in a bend (there the
    rule's bend makes 12.4 cm per 6 s on average, `docs/analysis/ocp_bend.json`: 5 cm
    over the 2.5 s horizon, of an 8 cm link): every joint keeps the bend of the place it is at.
    Progress is then each link centre's displacement along the centreline's tangent at
    the link (``tangents``, fixed per solve), averaged over the links: in a bend the body
    behind the head still lies along the entry, where the head's tangent would score its
    sideways motion as progress; in a straight it is the CoM's progress. Without ``bend``
    the travelling offsets are not modelled (states of pipelines that do not steer have
    none) and progress is the CoM's along the head's tangent.
    """

    def __init__(self, spec, basis: FieldBasis, *, n_walls_per_point: int, gait_limits: tuple[float, float],
                 gait_rates: tuple[float, float, float, float, float], pen_tol_m: float = 3e-3,
                 scheme: str = "trapezoidal", nominal_stiffness_nm_per_rad: float | None = None,
                 bend: bool = False, travel_rate_rad_s: float | None = None) -> None:
        if scheme not in SCHEMES:
            raise ValueError(f"scheme={scheme!r} must be one of {SCHEMES}")
        if bend and not (travel_rate_rad_s is not None and travel_rate_rad_s > 0):
            raise ValueError("a model with the curvature channel needs travel_rate_rad_s > 0")
        self.scheme = scheme
        self.spec = spec
        self.basis = basis
        self.bend = bool(bend)
        self.travel_rate = float(travel_rate_rad_s) if bend else 0.0
        self.nq = 3 + spec.n_joints
        self.nj = spec.n_joints
        self.n_field = 3 * basis.n_coef
        self.nc = self.n_field + (1 if self.bend else 0)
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
        imp = ImpedanceMap(spec, nominal_stiffness_nm_per_rad=nominal_stiffness_nm_per_rad)
        self.k0 = float(imp.k0)
        self._imp = (imp.k0, imp.k_range, imp.c_range, imp._two_zeta_sqrt_j, imp.config.alpha)
        # parameter layout
        nj = self.nj
        self.layout = {}
        off = 0
        names = [("A", 1), ("omega", 1), ("phi", 1), ("theta0", 1), ("psi0", nj), ("amp0", nj),
                 ("wrap", nj), ("b", nj), ("walls", self.P * self.K * 5), ("mu", 1), ("mu_wall", 1),
                 ("eps", 1), ("smooth", 1), ("tangent", 2)]
        if self.bend:
            names += [("unit_bend", nj), ("travel0", nj), ("tangents", 2 * len(self.centre_pts))]
        for name, size in names:
            self.layout[name] = (off, size)
            off += size
        self.np = off
        self.stage = self._build()

    def key(self) -> str:
        """Cache key of the stage function: spec hash, basis, K, gait and contact settings.

        (`_compile_with_derivatives` also hashes the function's serialisation, so any change
        of the model's maths gives a new build.)"""
        txt = repr((cd.spec_hash(self.spec), self.basis, self.K, self.gait_limits, self.gait_rates, self.pen_tol_m,
                    self.scheme) + ((self.bend, self.travel_rate) if self.bend else ()))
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
        C = ca.reshape(c[:self.n_field], nb, 3)  # column ch = channel coefficients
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
        b = self._p(p, "b")
        x = amp * ca.sin(self._p(p, "theta0") + w * t + psi) + b
        if self.bend:  # the travelling offsets (class docstring)
            room = softplus(knee * L - amp - _sabs(b), 0.005)
            tgt = _clip_s(c[self.n_field] * self._p(p, "unit_bend"), -room, room, 0.005)
            tr0 = self._p(p, "travel0")
            x = x + tr0 + _ramp(tgt - tr0, self.travel_rate * t + 1e-6)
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
        if self.bend:  # each link along the centreline's tangent where it lies (class docstring)
            T = ca.reshape(self._p(p, "tangents"), 2, len(self.centre_pts)).T
            P0, _ = cd.point_states(q, ca.SX.zeros(nq), self.centre_pts, sp)
            P1, _ = cd.point_states(q1, ca.SX.zeros(nq), self.centre_pts, sp)
            prog = ca.sum1(ca.sum2(T * (P1 - P0))) / len(self.centre_pts)
        else:
            prog = ca.dot(self._p(p, "tangent"), self.com(q1) - self.com(q))  # m over this step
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
        # the dynamics residual alone, in the root-finder's argument order (u first): the
        # forward steps' Newton needs only ∂r/∂u, not the whole stage's Jacobian
        self.residual = ca.Function("snake_residual", [u, x, t, h, p], [r], ["u", "x", "t", "h", "p"], ["r_dyn"])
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


