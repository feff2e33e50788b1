"""The control layer's per-tick arithmetic, compiled (numba): the command projection, the
pipeline's progress proxy and the supervisor's current and pressure signals, one call
each per tick.

`CommandProjector.project` spends its time in numpy's per-call overhead: about 40 calls
on 17-element arrays for the common (closed-form) tick, 25 more per quadratic piece on a
tick that needs a solve. Here the whole finite-input path — input caps, the boxes H, T
and B, the clip, the lateral offsets of the link ends and their Jacobian, the
closed-form test, and the exact piecewise solve with its box-constrained QP — is one
compiled function (`project_tick`). The maths is the module `snakeop.control.projection`
documents; the numpy functions there (`box_bounds`, `lateral_offsets`) stay the
reference the tests compare this kernel with, and OSQP stays the fallback of a tick the
piecewise solve does not settle.

`box_qp` is this module's own box-constrained QP solver (projected Newton on the free
subspace, exact termination: a full Newton step inside the box followed by an unchanged
active set is a KKT point). It replaces `mujoco.mju_boxQP` here because compiled code
cannot call MuJoCo's Python binding; a joint whose interval is a single point is simply
held (MuJoCo's solver needs lower < upper).

Results agree with the numpy path to rounding (the tests bound the difference), not bit
for bit: sums run in loop order, not numpy's pairwise or BLAS order.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["project_tick", "box_qp", "lateral_offsets_kernel", "progress_mean_squares", "current_signal",
           "pressure_signal", "TICK_CLOSED_FORM", "TICK_SOLVED",
           "TICK_NEEDS_OSQP", "TICK_NOT_FINITE"]

TICK_CLOSED_FORM = 0  # the clip meets every clearance row: the exact optimum
TICK_SOLVED = 1  # the piecewise solve settled
TICK_NEEDS_OSQP = 2  # not settled (or the solver is OSQP): the caller runs OSQP
TICK_NOT_FINITE = 3  # an input is NaN/inf: the caller repairs it and calls again

# Below this stiffness (N m/rad) the servo torque no longer depends on the command, so
# a torque bound cannot be enforced through the position command and is not imposed.
MIN_STIFFNESS_NM_PER_RAD = 1.0e-9
GAP_FLOOR = 1.0e-3  # `projection.lateral_offsets`' floor on the axis' eigenvalue gap


@njit(cache=True, nogil=True, error_model="numpy")
def lateral_offsets_kernel(q, link, gap_floor, y, jac):
    """`projection.lateral_offsets` into preallocated y (n + 2,) and jac (n + 2, n)."""
    n = q.shape[0]
    npts = n + 2
    inv_n = 1.0 / npts
    pr = np.empty(npts)
    pi = np.empty(npts)
    # p_0 = 0; p_j = p_{j-1} - l exp(i theta_{j-1}), theta_k = sum_{i<k} q_i
    theta = 0.0
    xr = 0.0
    xi = 0.0
    pr[0] = 0.0
    pi[0] = 0.0
    sr = 0.0
    si = 0.0
    for j in range(1, npts):
        xr -= link * math.cos(theta)
        xi -= link * math.sin(theta)
        pr[j] = xr
        pi[j] = xi
        sr += xr
        si += xi
        if j - 1 < n:
            theta += q[j - 1]
    mr = sr * inv_n
    mi = si * inv_n
    z2r = 0.0
    z2i = 0.0
    dd = 0.0
    for j in range(npts):
        a = pr[j] - mr
        b = pi[j] - mi
        pr[j] = a  # d_j from here on
        pi[j] = b
        z2r += a * a - b * b
        z2i += 2.0 * a * b
        dd += a * a + b * b
    alpha = 0.5 * math.atan2(z2i, z2r)
    rr = math.cos(alpha)
    ri = -math.sin(alpha)
    # orientation tail -> head: Re((p_0 - p_last) rot) = Re((d_0 - d_last) rot)
    if (pr[0] - pr[npts - 1]) * rr - (pi[0] - pi[npts - 1]) * ri < 0.0:
        rr = -rr
        ri = -ri
    u = np.empty(npts)
    for j in range(npts):
        u[j] = pr[j] * rr - pi[j] * ri
        y[j] = pr[j] * ri + pi[j] * rr
    gap = max(math.hypot(z2r, z2i) * inv_n, gap_floor * dd * inv_n, 1e-300)
    # suffix sums over ends j >= i + 2 of w_j and w_j^2 (w = u + i v)
    swr = 0.0
    swi = 0.0
    sw2r = 0.0
    for i in range(n - 1, -1, -1):
        j = i + 2
        swr += u[j]
        swi += y[j]
        sw2r += u[j] * u[j] - y[j] * y[j]
        uj = u[i + 1]
        vj = y[i + 1]
        # Re(w_{i+1} * sw) = u_{i+1} swr - v_{i+1} swi
        dalpha = (sw2r - (uj * swr - vj * swi)) * (inv_n / gap)
        dv_mean = (swr - uj * (n - i)) * inv_n
        for jj in range(npts):
            val = -dv_mean - u[jj] * dalpha
            if jj >= i + 2:
                val += u[jj] - uj
            jac[jj, i] = val


@njit(cache=True, nogil=True, error_model="numpy")
def _chol_solve(a, idx, nf, rhs, out):
    """Solve A[idx, idx] out = rhs[idx] by Cholesky (nf × nf); False if not positive definite."""
    lmat = np.empty((nf, nf))
    for r in range(nf):
        ir = idx[r]
        for c in range(r + 1):
            s = a[ir, idx[c]]
            for k in range(c):
                s -= lmat[r, k] * lmat[c, k]
            if r == c:
                if not s > 0.0:
                    return False
                lmat[r, r] = math.sqrt(s)
            else:
                lmat[r, c] = s / lmat[c, c]
    z = np.empty(nf)
    for r in range(nf):
        s = rhs[idx[r]]
        for k in range(r):
            s -= lmat[r, k] * z[k]
        z[r] = s / lmat[r, r]
    for r in range(nf - 1, -1, -1):
        s = z[r]
        for k in range(r + 1, nf):
            s -= lmat[k, r] * out[k]
        out[r] = s / lmat[r, r]
    return True


@njit(cache=True, nogil=True, error_model="numpy")
def _qp_value(hmat, g, x):
    n = x.shape[0]
    f = 0.0
    for i in range(n):
        hx = 0.0
        for j in range(n):
            hx += hmat[i, j] * x[j]
        f += x[i] * (0.5 * hx + g[i])
    return f


@njit(cache=True, nogil=True, error_model="numpy")
def box_qp(hmat, g, lo, hi, x, max_iter=100):
    """min 1/2 x'Hx + g'x over lo <= x <= hi (H symmetric positive definite), in place from x.

    Projected Newton: joints at a bound whose gradient pushes outward (or whose interval
    is one point) are held, a Newton step is taken on the rest, clipped into the box
    with an Armijo backtrack when the clip changes it. Stops at a KKT point: after a
    full step that stayed inside the box, the held set computed at the new point is
    the one the step was taken with. Returns the number of iterations, or -1 when H is
    not positive definite on a free subspace or the line search stalls.
    """
    n = x.shape[0]
    for i in range(n):
        x[i] = min(max(x[i], lo[i]), hi[i])
    grad = np.empty(n)
    held = np.zeros(n, np.bool_)
    held_prev = np.zeros(n, np.bool_)
    idx = np.empty(n, np.int64)
    d_f = np.empty(n)
    xt = np.empty(n)
    full_prev = False
    for it in range(max_iter):
        for i in range(n):
            s = g[i]
            for j in range(n):
                s += hmat[i, j] * x[j]
            grad[i] = s
        nf = 0
        same = True
        for i in range(n):
            hd = lo[i] >= hi[i] or (x[i] <= lo[i] and grad[i] > 0.0) or (x[i] >= hi[i] and grad[i] < 0.0)
            held[i] = hd
            if hd != held_prev[i]:
                same = False
            if not hd:
                idx[nf] = i
                nf += 1
        if (full_prev and same) or nf == 0:
            return it + 1
        for i in range(n):
            held_prev[i] = held[i]
        neg = np.empty(n)
        for i in range(n):
            neg[i] = -grad[i]
        if not _chol_solve(hmat, idx, nf, neg, d_f):
            return -1
        clipped = False
        for i in range(n):
            xt[i] = x[i]
        for r in range(nf):
            i = idx[r]
            v = x[i] + d_f[r]
            c = min(max(v, lo[i]), hi[i])
            if c != v:
                clipped = True
            xt[i] = c
        if not clipped:
            for i in range(n):
                x[i] = xt[i]
            full_prev = True
            continue
        full_prev = False
        f0 = _qp_value(hmat, g, x)
        t = 1.0
        ok = False
        for _ in range(60):
            for i in range(n):
                xt[i] = x[i]
            for r in range(nf):
                i = idx[r]
                xt[i] = min(max(x[i] + t * d_f[r], lo[i]), hi[i])
            dec = 0.0
            for i in range(n):
                dec += grad[i] * (xt[i] - x[i])
            if _qp_value(hmat, g, xt) <= f0 + 1e-4 * dec:
                ok = True
                break
            t *= 0.5
        if not ok:
            return -1
        for i in range(n):
            x[i] = xt[i]
    return -1


@njit(cache=True, nogil=True, error_model="numpy")
def _rows(jac, x, base, out):
    """out = J x - base."""
    p, n = jac.shape
    for j in range(p):
        s = -base[j]
        for i in range(n):
            s += jac[j, i] * x[i]
        out[j] = s


@njit(cache=True, nogil=True, error_model="numpy")
def _cost(g, x, qdes, w, h, rho):
    f = 0.0
    for i in range(x.shape[0]):
        e = x[i] - qdes[i]
        f += w[i] * e * e
    r2 = 0.0
    for j in range(g.shape[0]):
        gj = g[j]
        r = gj - min(max(gj, -h), h)
        r2 += r * r
    return 0.5 * (f + rho * r2)


@njit(cache=True, nogil=True, error_model="numpy")
def _side(g, h, out):
    """Which side of [-h, h] each row is on: -1, 0, +1."""
    for j in range(g.shape[0]):
        out[j] = 1.0 if g[j] > h else (-1.0 if g[j] < -h else 0.0)


@njit(cache=True, nogil=True, error_model="numpy")
def project_tick(buf, in_lo, in_hi, w, h, lim, rate, tau, link, rho, shortcut, solve, max_pieces,
                 x, boxes, y0, jac, lat, s_rows, duals):
    """One tick of `CommandProjector.project` on the rows of ``buf`` (q_prev, q, q_des, qd, k, c).

    The piecewise solve: eliminating the slack (for fixed x the best s_j is row j's
    distance from its interval) leaves ``F(x) = 1/2 |x - q_des|_W^2 + rho/2 sum_j
    dist(g_j(x), [-h, h])^2`` over the box B, with ``g = J x - (J q - y0)``: strongly
    convex, C1 and piecewise quadratic. At the current point each row is below, inside
    or above its interval; on that piece F is one quadratic, minimised exactly over the
    box by `box_qp`. If the minimiser lies on the same piece, F and the piece's
    quadratic agree there to first order (F is C1), so it meets the QP's KKT
    conditions: the exact optimum. Otherwise it is taken if it lowers F (a strict
    decrease, so no piece repeats) or else an Armijo step towards it, and the next
    piece is read off the new point. Duals come out in OSQP's convention.

    Args:
        buf: (6, n) raw inputs; in_lo, in_hi: (6, n) magnitude caps per row.
        w: joint weights; h: clearance half-width (m), NaN for no clearance rows.
        lim, rate, tau: angle limit, rate step (rad), torque limit (N m).
        link: link length (m); rho: slack penalty.
        shortcut: take the clip when it meets the clearance rows.
        solve: run the piecewise solve (False: leave the tick to OSQP).
        max_pieces: pieces the solve visits before giving up.
        x (n,), boxes (6, n) [B_lo, B_hi, H_lo, H_hi, T_lo, T_hi], y0, lat, s_rows (n + 2,),
        jac (n + 2, n), duals (2n + 2,): outputs. On TICK_NEEDS_OSQP, x holds the clip and
        buf the capped inputs.

    Returns:
        (code, iterations, excess): the TICK_* code, the pieces visited (0 for the
        clip), and max |lat(clip)| - h (0 without clearance rows).
    """
    n = buf.shape[1]
    p = n + 2
    for r in range(6):
        for i in range(n):
            if not math.isfinite(buf[r, i]):
                return TICK_NOT_FINITE, 0, 0.0
    for r in range(6):
        for i in range(n):
            buf[r, i] = min(max(buf[r, i], in_lo[r, i]), in_hi[r, i])
    qp = buf[0]
    qm = buf[1]
    qdes = buf[2]
    for i in range(n):
        hl = max(qp[i] - rate, -lim)
        hh = min(qp[i] + rate, lim)
        k = buf[4, i]
        if k > MIN_STIFFNESS_NM_PER_RAD:
            inv_k = 1.0 / k
            centre = buf[5, i] * buf[3, i] * inv_k + qm[i]
            half = tau * inv_k
            tl = centre - half
            th = centre + half
        else:
            tl = -np.inf
            th = np.inf
        bl = min(max(tl, hl), hh)
        bh = min(max(th, hl), hh)
        boxes[0, i] = bl
        boxes[1, i] = bh
        boxes[2, i] = hl
        boxes[3, i] = hh
        boxes[4, i] = tl
        boxes[5, i] = th
        x[i] = min(max(qdes[i], bl), bh)
    has_h = not math.isnan(h)
    excess = 0.0
    base = np.empty(p)
    if has_h:
        lateral_offsets_kernel(qm, link, GAP_FLOOR, y0, jac)
        mx = 0.0
        for j in range(p):
            s = y0[j]
            b = -y0[j]
            for i in range(n):
                s += jac[j, i] * (x[i] - qm[i])
                b += jac[j, i] * qm[i]
            lat[j] = s
            base[j] = b
            mx = max(mx, abs(s))
        excess = mx - h
    if (not has_h or excess <= 0.0) and shortcut:
        for j in range(p):
            s_rows[j] = max(abs(lat[j]) - h, 0.0) if has_h else 0.0
        return TICK_CLOSED_FORM, 0, excess
    if not solve:
        return TICK_NEEDS_OSQP, 0, excess
    if not has_h:  # the QP is separable: the clip is its optimum; held joints carry the gradient
        for j in range(p):
            s_rows[j] = 0.0
        for i in range(n):
            duals[i] = -w[i] * (x[i] - qdes[i]) if x[i] != qdes[i] else 0.0
        for j in range(p):
            duals[n + j] = 0.0
        return TICK_SOLVED, 1, excess
    g = lat.copy()
    gn = np.empty(p)
    gt = np.empty(p)
    rs = np.empty(p)
    rsn = np.empty(p)
    a2 = np.empty(p)
    hess = np.empty((n, n))
    lin = np.empty(n)
    xn = np.empty(n)
    xt = np.empty(n)
    blo = boxes[0]
    bhi = boxes[1]
    f = np.nan
    settled = False
    iters = 0
    for it in range(1, max_pieces + 1):
        iters = it
        _side(g, h, rs)
        for j in range(p):
            a2[j] = rho * rs[j] * rs[j]
        for a in range(n):
            for b in range(a, n):
                s = 0.0
                for j in range(p):
                    s += jac[j, a] * a2[j] * jac[j, b]
                hess[a, b] = s
                hess[b, a] = s
            hess[a, a] += w[a]
            s = 0.0
            for j in range(p):
                s += jac[j, a] * (a2[j] * base[j] + rho * h * rs[j])
            lin[a] = -(s + w[a] * qdes[a])
        for i in range(n):
            xn[i] = x[i]
        if box_qp(hess, lin, blo, bhi, xn) < 0:
            return TICK_NEEDS_OSQP, it, excess
        _rows(jac, xn, base, gn)
        _side(gn, h, rsn)
        same = True
        for j in range(p):
            if rsn[j] != rs[j]:
                same = False
                break
        if same:
            x[:] = xn
            g[:] = gn
            settled = True
            break
        if math.isnan(f):
            f = _cost(g, x, qdes, w, h, rho)
        fn = _cost(gn, xn, qdes, w, h, rho)
        if fn < f:
            x[:] = xn
            g[:] = gn
            f = fn
            continue
        # backtrack towards the new piece's minimiser (Armijo on F)
        slope = 0.0
        for i in range(n):
            s = w[i] * (x[i] - qdes[i])
            for j in range(p):
                gj = g[j]
                s += rho * jac[j, i] * (gj - min(max(gj, -h), h))
            slope += s * (xn[i] - x[i])
        t = 0.5
        ok = False
        ft = 0.0
        for _ in range(40):
            for i in range(n):
                xt[i] = x[i] + t * (xn[i] - x[i])
            _rows(jac, xt, base, gt)
            ft = _cost(gt, xt, qdes, w, h, rho)
            if ft <= f + 1e-4 * t * slope:
                ok = True
                break
            t *= 0.5
        if not ok:
            return TICK_NEEDS_OSQP, it, excess
        x[:] = xt
        g[:] = gt
        f = ft
    if not settled:
        return TICK_NEEDS_OSQP, iters, excess
    for i in range(n):
        if not math.isfinite(x[i]):
            return TICK_NEEDS_OSQP, iters, excess
    for j in range(p):
        gj = g[j]
        s_rows[j] = gj - min(max(gj, -h), h)
        lat[j] = gj
    for i in range(n):
        s = w[i] * (x[i] - qdes[i])
        for j in range(p):
            s += rho * jac[j, i] * s_rows[j]
        held = x[i] <= blo[i] or x[i] >= bhi[i]
        duals[i] = -s if held else 0.0
    for j in range(p):
        duals[n + j] = rho * s_rows[j]
    return TICK_SOLVED, iters, excess


@njit(cache=True, nogil=True, error_model="numpy")
def progress_mean_squares(q, q_prev):
    """(number of finite q, mean of clip(q, ±pi)^2, mean of q_prev^2) over the finite joints of q."""
    n_ok = 0
    sq = 0.0
    sc = 0.0
    for i in range(q.shape[0]):
        v = q[i]
        if math.isfinite(v):
            v = min(max(v, -math.pi), math.pi)
            n_ok += 1
            sq += v * v
            sc += q_prev[i] * q_prev[i]
    if n_ok == 0:
        return 0, 0.0, 0.0
    return n_ok, sq / n_ok, sc / n_ok


@njit(cache=True, nogil=True, error_model="numpy")
def _pairwise_sum(a):
    """numpy's float64 sum (``np.add.reduce`` of a contiguous array of <= 128 entries), bit for bit:
    eight interleaved partial sums, combined as a tree, then the remainder."""
    n = a.shape[0]
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[i]
        return res
    r0, r1, r2, r3, r4, r5, r6, r7 = a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7]
    i = 8
    m = n - (n % 8)
    while i < m:
        r0 += a[i]
        r1 += a[i + 1]
        r2 += a[i + 2]
        r3 += a[i + 3]
        r4 += a[i + 4]
        r5 += a[i + 5]
        r6 += a[i + 6]
        r7 += a[i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[i]
        i += 1
    return res


@njit(cache=True, nogil=True, error_model="numpy")
def current_signal(cur, enter_at, exit_below, offenders):
    """The supervisor's current cause on one tick: (signal present, enter, exit ok).

    ``cur``: |i| / peak current per joint (its sign is ignored); non-finite joints are
    ignored; ``offenders`` (bool, n_joints) is set to the finite joints above ``enter_at``.
    """
    m = -np.inf
    seen = False
    for i in range(cur.shape[0]):
        v = abs(cur[i])
        fin = math.isfinite(v)
        offenders[i] = fin and v > enter_at
        if fin:
            seen = True
            if v > m:
                m = v
    if not seen:
        return False, False, False
    return True, m > enter_at, m < exit_below


@njit(cache=True, nogil=True, error_model="numpy")
def pressure_signal(p, enter_at, exit_below, share_min, share_enter, share_exit, strip_joints, offenders):
    """The supervisor's pressure cause on one tick: (signal present, enter, exit ok).

    ``p``: strip load ÷ max safe skin load; non-finite strips count as 0 load, negative
    loads as 0; the most loaded strip's load and share of the total decide (as
    `supervisor.peak_strip_load`). ``offenders`` (bool, n_joints): the joints at the ends
    of every strip above ``enter_at``, or of the most loaded strip if none is.
    ``strip_joints`` (n_joints, n_strips) bool: which joints each strip touches.
    """
    n = p.shape[0]
    p0 = np.empty(n)
    seen = False
    k = -1
    best = -1.0
    for s in range(n):
        v = p[s]
        if math.isfinite(v):
            seen = True
            v = max(v, 0.0)
        else:
            v = 0.0
        p0[s] = v
        if v > best:
            best = v
            k = s
    for j in range(offenders.shape[0]):
        offenders[j] = False
    if not seen:
        return False, False, False
    tot = _pairwise_sum(p0)
    pmax = p0[k]
    share = pmax / tot if tot > 0.0 else 0.0
    enter = pmax > enter_at or (pmax >= share_min and share > share_enter)
    exit_ok = pmax < exit_below and (share < share_exit or pmax < share_min)
    hot = False
    for s in range(n):
        if math.isfinite(p[s]) and p[s] > enter_at:
            hot = True
            for j in range(offenders.shape[0]):
                if strip_joints[j, s]:
                    offenders[j] = True
    if not hot:
        for j in range(offenders.shape[0]):
            if strip_joints[j, k]:
                offenders[j] = True
    return True, enter, exit_ok
