"""Single shooting of the smooth model in numpy: damped Newton per step, adjoint gradient.

The OCP's single-shooting method (`OCPConfig(method="single_shooting")`) minimises the
objective J(c) of the field coefficients c over the smooth model's trajectory from the
plant state. `OCPTeacher` can evaluate J and ∇J two ways (`OCPConfig.rollout`):

* ``"graph"``: the N implicit steps unrolled into one CasADi graph (a ``rootfinder`` per
  step, Newton from the previous step's root), differentiated by CasADi through the roots;
* ``"numeric"`` (this module, the default): the same steps and terms rolled out by
  `NumericShooter`, with

  - a **damped Newton** per step on the dynamics residual r(u; x) = 0: each iteration's
    position change h²/2 max|Δu| is capped (``step_limit``, 5 cm or rad), then halved
    until ‖r‖₂ decreases (Armijo constant 1e-4). Undamped Newton cycles on some contact
    steps (the residual swinging between two values for 30 iterations), which is why the
    graph needs a second, robust graph; damped without the cap it can walk through a wall
    to a second root of the step equation (the penalty force of a box turns round past
    its middle). With the cap the rollout stays on the root next to where the step
    started. Where both reach the same roots it agrees with the graph
    (``tests/test_ocp_single_shooting.py``); where they disagree the graph has jumped to a
    far root and this rollout has not (``benchmarks/ocp_roots.py``, on the generated
    25-knot problem);
  - **warm roots**: step k's Newton starts from step k's root in the last rollout with the
    same parameters (an optimiser's consecutive c differ little, so the root moves little),
    then from step k−1's root, then from zero;
  - the **adjoint** of the implicit steps for the gradient. With x_{k+1} = F(x_k, u_k),
    R(u_k, x_k) = 0 and J = Σ_k wᵀ L(x_k, u_k) + J_c(c), the backward recursion
    λ_N = 0, μ_k = R_u⁻ᵀ (F_uᵀ λ_{k+1} + L_uᵀ w), λ_k = F_xᵀ λ_{k+1} + L_xᵀ w − R_xᵀ μ_k
    gives ∇J = λ_0[c] + ∇J_c (c is carried in x as a constant state).

Every derivative comes from one function per step, generated C with ``codegen``:
(r, ∂r/∂u) for Newton (the residual's u-Jacobian alone: Newton has no use for ∂r/∂x), and
(x_{k+1}, L, F_x, F_u, R_x, L_x, L_u) at the root for the adjoint. The
root of a step is accepted below ``tol`` in max |r|; a rollout whose worst step stays above
it reports that residual, as the graph does, and its caller treats it the same way.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import casadi as ca
import numpy as np

from snakeop.dynamics import casadi_dynamics as cd

__all__ = ["NumericShooter", "ShotResult"]


@dataclass(frozen=True, slots=True)
class ShotResult:
    """One rollout: objective ``f``, gradient ``grad`` (None without), worst residual ``rmax``,
    summed stage terms ``terms`` (6,), roughness ``rough``, Newton statistics ``stats``."""

    f: float
    grad: np.ndarray | None
    rmax: float
    terms: np.ndarray
    rough: float
    stats: dict


class _Fast:
    """A CasADi function called through its raw buffers (dense inputs and outputs), which
    skips the per-call conversion of a regular call: the Newton loop's overhead."""

    def __init__(self, fn: ca.Function):
        self.fn = fn
        self.args = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self.outs = [np.zeros(fn.size_out(j)[::-1]) for j in range(fn.n_out())]  # column-major storage
        for j in range(fn.n_out()):
            if fn.nnz_out(j) != fn.numel_out(j):
                raise ValueError(f"{fn.name()}: output {j} must be dense")
        self.buf, self.trigger = fn.buffer()
        for i, a in enumerate(self.args):
            self.buf.set_arg(i, memoryview(a))
        for j, o in enumerate(self.outs):
            self.buf.set_res(j, memoryview(o))

    def __call__(self, *args) -> list[np.ndarray]:
        for dst, a in zip(self.args, args):
            dst[...] = a
        self.trigger()
        # views of the buffers: column vectors flat, matrices in (rows, cols) indexing
        return [o.ravel() if o.shape[0] == 1 else o.T for o in self.outs]


class NumericShooter:
    """J(c) and ∇J(c) of the OCP's single shooting, rolled out in numpy (module docstring).

    Args:
        model: the `SmoothModel` (its SX ``stage`` and ``residual``).
        t_end, h, w: the knots' end times, the step, the stage weights (as `OCPTeacher`).
        weights: (6,) weights of the stage terms (−1 on progress, then slip, energy, torque,
            amplitude, clearance).
        coef_terms: CasADi function c → (J_c, ∇J_c, rough): the objective's terms in c alone.
        codegen: generate and compile C for the per-step functions (cached on disk).
        key: the model's cache key.
        tol: a step's root is accepted below this max |r|.
        max_iter: Newton iterations per start.
        step_limit: trust region of one Newton iteration: the largest position change
            h²/2 max|Δu| (m or rad) it may make; None: unlimited.
        warm_roots: start each step's Newton from the last rollout's root (same parameters).
    """

    def __init__(self, model, *, t_end, h: float, w, weights, coef_terms: ca.Function, codegen: bool, key: str,
                 tol: float = 1e-10, max_iter: int = 40, step_limit: float | None = 0.05,
                 warm_roots: bool = True):
        self.m = model
        self.t_end = [float(t) for t in t_end]
        self.w = [float(v) for v in w]
        self.h = float(h)
        self.weights = np.asarray(weights, dtype=float)
        self.tol, self.max_iter = float(tol), int(max_iter)
        self.coef_terms = coef_terms
        res = model.residual
        ru_in = [ca.SX.sym(res.name_in(i), res.sparsity_in(i)) for i in range(res.n_in())]
        r = res(*ru_in)
        newton = ca.Function("snake_residual_ru", ru_in, [r, ca.densify(ca.jacobian(r, ru_in[0]))])
        st = model.stage
        s_in = [ca.SX.sym(st.name_in(i), st.sparsity_in(i)) for i in range(st.n_in())]
        xn, rd, terms = st(*s_in)
        xs, us = s_in[0], s_in[1]
        sens = ca.Function("snake_stage_sens", s_in,
                           [xn, terms] + [ca.densify(ca.jacobian(e, v)) for e, v in
                                          ((xn, xs), (xn, us), (rd, xs), (terms, xs), (terms, us))])
        stage = ca.Function("snake_stage_xt", s_in, [xn, terms])  # the step without derivatives
        if codegen:
            newton = cd.compile_function(newton, key=key + ":newton", flags=("-O1",))
            sens = cd.compile_function(sens, key=key + ":sens", flags=("-O1",))
            stage = cd.compile_function(stage, key=key + ":stage_xt", flags=("-O1",))
        self._newton = _Fast(newton)
        self._sens = _Fast(sens)
        self._stage = _Fast(stage)
        self._warm: tuple[bytes, np.ndarray] | None = None
        self.step_limit = None if step_limit is None else float(step_limit)
        self.warm_roots = bool(warm_roots)
        #: Newton work over every rollout so far: residual evaluations, iterations, restarts
        self.totals = {"evals": 0, "iters": 0, "restarts": 0}

    # ---- one step ------------------------------------------------------------------
    def _damped_newton(self, u0, x, t, p, stats):
        """Damped Newton from u0: (u, r, R_u, max|r|)."""
        f = self._newton
        u = np.array(u0, dtype=float)
        r, Ru = (a.copy() for a in f(u, x, t, self.h, p))
        stats["evals"] += 1
        n2 = float(np.linalg.norm(r)) if np.all(np.isfinite(r)) else np.inf
        for _ in range(self.max_iter):
            if not np.isfinite(n2):
                break
            if float(np.max(np.abs(r))) < self.tol:
                break
            try:
                du = np.linalg.solve(Ru, r)
            except np.linalg.LinAlgError:
                break
            stats["iters"] += 1
            alpha = 1.0
            if self.step_limit is not None:  # a trust region on the position change h²/2 |Δu|
                big = 0.5 * self.h ** 2 * float(np.max(np.abs(du)))
                if big > self.step_limit:
                    alpha = self.step_limit / big
            while True:
                un = u - alpha * du
                rn, Run = f(un, x, t, self.h, p)
                stats["evals"] += 1
                nn = float(np.linalg.norm(rn)) if np.all(np.isfinite(rn)) else np.inf
                if nn <= (1.0 - 1e-4 * alpha) * n2 or alpha < 1.0 / 64:
                    break
                alpha *= 0.5
            if not np.isfinite(nn):
                break
            u, r, Ru, n2 = un, rn.copy(), Run.copy(), nn
        rmax = float(np.max(np.abs(r))) if np.all(np.isfinite(r)) else np.inf
        return u, r, Ru, rmax

    def _root(self, guesses, x, t, p, stats):
        best = None
        for g in guesses:
            if g is None:
                continue
            out = self._damped_newton(g, x, t, p, stats)
            if best is None or out[3] < best[3]:
                best = out
            if out[3] < self.tol:
                break
            stats["restarts"] += 1
        return best

    # ---- a rollout -----------------------------------------------------------------
    def __call__(self, c: np.ndarray, P: np.ndarray, *, grad: bool) -> ShotResult:
        m = self.m
        c = np.asarray(c, dtype=float).ravel()
        P = np.asarray(P, dtype=float).ravel()
        p = P[:m.np]
        x = np.concatenate([P[m.np:], c])
        key = hashlib.blake2b(P.tobytes(), digest_size=16).digest()
        warm = self._warm[1] if self.warm_roots and self._warm is not None and self._warm[0] == key else None
        N = len(self.t_end)
        U = np.zeros((N, m.nq))
        stats = {"evals": 0, "iters": 0, "restarts": 0}
        tot = np.zeros(6)
        rmax = 0.0
        tape = []
        u_prev = np.zeros(m.nq)
        zero = np.zeros(m.nq)
        for k in range(N):
            t, wk = self.t_end[k], self.w[k]
            u, _, Ru, rk = self._root((None if warm is None else warm[k], u_prev, zero), x, t, p, stats)
            rmax = max(rmax, rk)
            U[k] = u
            u_prev = u
            if grad:
                xn, terms, Fx, Fu, Rx, Lx, Lu = (a.copy() for a in self._sens(x, u, t, self.h, wk, p))
                tape.append((Fx, Fu, Rx, Ru, Lx, Lu))
            else:
                xn, terms = (a.copy() for a in self._stage(x, u, t, self.h, wk, p))
            tot += terms.ravel()
            x = xn.ravel()
        if np.isfinite(rmax) and rmax < self.tol:
            self._warm = (key, U)
        for k_, v in stats.items():
            self.totals[k_] += v
        jc, gc, rough = self.coef_terms(c)
        f = float(self.weights @ tot) + float(jc)
        g = None
        if grad:
            lam = np.zeros(m.nx)
            w = self.weights
            for Fx, Fu, Rx, Ru, Lx, Lu in reversed(tape):
                mu = np.linalg.solve(Ru.T, Fu.T @ lam + Lu.T @ w)
                lam = Fx.T @ lam + Lx.T @ w - Rx.T @ mu
            g = lam[2 * m.nq:] + np.asarray(gc, dtype=float).ravel()
        return ShotResult(f, g, rmax, tot, float(rough), stats)
