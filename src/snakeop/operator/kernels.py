"""The operator layer's per-tick arithmetic, compiled (numba): one call each per tick.

- `field_column`: `FieldBuilder.update`'s column;
- `temporal_step`: `FastOperator.step`'s streaming temporal encoder (every dilated
  causal convolution layer, one tap of work each, on its ring buffer);
- `clearance_head`: `FastOperator`'s clearance head (body mean and maximum, the MLP,
  softplus) and its κ̂ term in the correction head's first layer, one call instead of
  about ten numpy calls on arrays of 32-96 entries.

The field column is ~50 numpy calls on arrays of 16-32 entries, i.e. numpy's per-call
overhead; here it is one compiled function with the same steps in the same order
(calibrate, normalise, mask, filter the accelerometers, mask-weighted interpolation to
the grid; `snakeop.operator.fields` documents each). The accelerometer filter is the
same transposed direct form II as `fields.Biquad` and updates that object's state
arrays in place. The interpolation sums run in loop order instead of BLAS order, so a
value may differ from the numpy path in its last bit (the tests bound it). The
temporal encoder accumulates in float32 like the BLAS product it replaces, in loop
order (its outputs match the numpy and torch paths to float32 rounding).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["field_column", "temporal_step", "clearance_head"]


@njit(cache=True, nogil=True, error_model="numpy")
def _interp(ch0, nv, values, mask, w, col):
    """col[ch0 + c] = mask-weighted interpolation of values[:, c]; col[ch0 + nv + c] = its validity."""
    s_n, n = w.shape
    k = values.shape[1]
    for c in range(k):
        for s in range(s_n):
            den = 0.0
            num = 0.0
            for j in range(n):
                wj = w[s, j]
                if mask[j, c]:
                    den += wj
                    num += wj * values[j, c]
            col[ch0 + c, s] = num / max(den, 1e-12) if den > 1e-12 else 0.0
            col[ch0 + nv + c, s] = den


@njit(cache=True, nogil=True, error_model="numpy")
def field_column(q, qd, cur, acc, prs, ok, q0, i0, p0, a0, scales, lp_b, lp_a, z1, z2, y, started,
                 strip_link, n_sides, left, right, w_joint, w_link, w_strip, garbage, nv, jv, jm, lv, lm, sv, sm,
                 col):
    """One observation → one field column ``col`` (C, S), filter state updated in place.

    ``scales`` = (1/q_lim, 1/qd_lim, 1/I_cont, 1/g, 1/P_max, P_max, g); ``left``/``right``
    are the strip sides' indices (-1 when a side is missing); jv/jm, lv/lm, sv/sm are
    node scratch arrays (values and masks).
    """
    inv_qlim, inv_qdlim, inv_icont, inv_g, inv_pmax, p_scale, g0 = (
        scales[0], scales[1], scales[2], scales[3], scales[4], scales[5], scales[6])
    nj = q.shape[0]
    # joints: curvature, curvature rate, dead-banded current
    for i in range(nj):
        jv[i, 0] = (q[i] - q0[i]) * inv_qlim
        jv[i, 1] = qd[i] * inv_qdlim
        a = abs(cur[i]) - i0[i]
        a = a if a > 0.0 or a != a else 0.0  # np.maximum(a, 0): NaN stays NaN
        jv[i, 2] = a * np.sign(cur[i]) * inv_icont
        for c in range(3):
            jm[i, c] = abs(jv[i, c]) <= garbage and ok[i + 1]
    _interp(0, nv, jv, jm, w_joint, col)

    # links: dynamic acceleration magnitude of the low-passed accelerometer
    b0, b1, b2 = lp_b[0], lp_b[1], lp_b[2]
    a1, a2 = lp_a[1], lp_a[2]
    nl = acc.shape[0]
    for k in range(nl):
        all_valid = True
        all_started = True
        for c in range(3):
            x = acc[k, c]
            valid = abs(x) <= garbage * g0 and ok[k]
            xs = x if valid else 0.0
            if valid and not started[k, c]:
                z2[k, c] = (b2 - a2) * xs
                z1[k, c] = (b1 - a1 + b2 - a2) * xs
                started[k, c] = True
            yk = b0 * xs + z1[k, c]
            if valid:
                z1n = b1 * xs - a1 * yk + z2[k, c]
                z2[k, c] = b2 * xs - a2 * yk
                z1[k, c] = z1n
                y[k, c] = yk
            else:
                all_valid = False
            if not started[k, c]:
                all_started = False
        d0 = y[k, 0] - a0[k, 0]
        d1 = y[k, 1] - a0[k, 1]
        d2 = y[k, 2] - a0[k, 2]
        v = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) * inv_g
        lv[k, 0] = v
        lm[k, 0] = all_valid and all_started and abs(v) <= garbage
    _interp(3, nv, lv, lm, w_link, col)

    # strips: total and left-right imbalance per instrumented link
    ni = strip_link.shape[0]
    for r in range(ni):
        m = ok[strip_link[r]]
        tot = 0.0
        for c in range(n_sides):
            pv = prs[r * n_sides + c] - p0[r * n_sides + c]
            if not abs(pv) <= garbage * p_scale:
                m = False
        for c in range(n_sides):
            pv = prs[r * n_sides + c] - p0[r * n_sides + c]
            fine = abs(pv) <= garbage * p_scale and ok[strip_link[r]]
            tot += pv if fine else 0.0
        sv[r, 0] = tot * inv_pmax
        sm[r, 0] = m and abs(sv[r, 0]) <= garbage
        if left >= 0 and right >= 0:
            pl = prs[r * n_sides + left] - p0[r * n_sides + left]
            pr = prs[r * n_sides + right] - p0[r * n_sides + right]
            pl = pl if abs(pl) <= garbage * p_scale and ok[strip_link[r]] else 0.0
            pr = pr if abs(pr) <= garbage * p_scale and ok[strip_link[r]] else 0.0
            sv[r, 1] = (pl - pr) * inv_pmax
            sm[r, 1] = m and abs(sv[r, 1]) <= garbage
        else:
            sv[r, 1] = 0.0
            sm[r, 1] = False
    _interp(4, nv, sv, sm, w_strip, col)


@njit(cache=True, nogil=True, error_model="numpy")
def temporal_step(column, rings, ring_off, ring_len, c_in, weights, w_off, bias, b_off, dilations, kernel, ptr,
                  c_out, h_a, h_b, feat):
    """One streaming tick of the dilated causal convolution stack, SiLU after each layer.

    Args:
        column: (C, S) float32, the newest field column.
        rings: every layer's ring buffer, flat float32; layer l's is (S, ring_len[l],
            c_in[l]) from ring_off[l].
        weights: flat float32, layer l's (kernel * c_in[l], c_out) from w_off[l], taps
            oldest first, each tap's inputs contiguous; bias: flat, layer l's from b_off[l].
        dilations: (L,) int; kernel: taps per layer; ptr: ticks streamed so far.
        c_out: output channels of every layer; h_a: (S, >= max channels), h_b: (S, >=
            kernel × max channels) float32 scratch.
        feat: (S, c_out) float32 output, the features of the newest tick.
    """
    n_c, n_s = column.shape
    n_layers = dilations.shape[0]
    for layer in range(n_layers):
        if h_b.shape[1] < kernel * c_in[layer] or h_a.shape[1] < max(c_in[layer], c_out):
            raise ValueError("temporal_step: scratch too small")
    if h_a.shape[0] < n_s or h_b.shape[0] < n_s or feat.shape[0] < n_s or feat.shape[1] < c_out:
        raise ValueError("temporal_step: scratch too small")
    for s in range(n_s):
        for c in range(n_c):
            h_a[s, c] = column[c, s]
    one = np.float32(1.0)
    h = h_a[:, :n_c]
    for layer in range(n_layers):
        n = ring_len[layer]
        ci = c_in[layer]
        d = dilations[layer]
        p = ptr % n
        r0 = ring_off[layer]
        ring = rings[r0:r0 + n_s * n * ci].reshape(n_s, n, ci)
        taps = h_b[:, :kernel * ci]
        for s in range(n_s):
            for c in range(ci):
                ring[s, p, c] = h[s, c]
            for m in range(kernel):
                slot = (p - (kernel - 1 - m) * d) % n
                for c in range(ci):
                    taps[s, m * ci + c] = ring[s, slot, c]
        w0 = w_off[layer]
        w = weights[w0:w0 + kernel * ci * c_out].reshape(kernel * ci, c_out)
        z = np.dot(np.ascontiguousarray(taps), w)  # the BLAS product of the numpy path
        b0 = b_off[layer]
        for s in range(n_s):
            for j in range(c_out):
                v = z[s, j] + bias[b0 + j]
                h_a[s, j] = v / (np.float32(math.exp(-v)) + one)
        h = h_a[:, :c_out]
    for s in range(n_s):
        for j in range(c_out):
            feat[s, j] = h[s, j]


@njit(cache=True, nogil=True, error_model="numpy")
def clearance_head(h, w1, b1, w2, b2, q1_kappa, centre, scale, hidden, z):
    """The clearance estimate κ̂ of `snakeop.operator.model.GaitOperator._kappa` (SiLU) from the
    last operator layer h (S, W), and Q's κ̂ input added in place: z (S, P) += t · q1_kappa with
    t = (κ̂ − centre) / scale. ``w1`` (2W, P) acts on [mean_s h, max_s h], ``w2`` (P,);
    ``hidden`` (P,) is scratch. Sums in float64; returns κ̂ = 1 + softplus(·) (torch's
    threshold 20)."""
    s_n, w = h.shape
    p = w1.shape[1]
    for j in range(p):
        hidden[j] = b1[j]
    for c in range(w):
        m = 0.0
        mx = h[0, c]
        for s in range(s_n):
            v = h[s, c]
            m += v
            if v > mx:
                mx = v
        m /= s_n
        for j in range(p):
            hidden[j] += m * w1[c, j] + mx * w1[w + c, j]
    zk = b2
    for j in range(p):
        x = hidden[j]
        zk += x / (1.0 + math.exp(-x)) * w2[j]
    kappa = 1.0 + (zk if zk > 20.0 else math.log1p(math.exp(zk)))
    t = (kappa - centre) / scale
    for s in range(s_n):
        for j in range(q1_kappa.shape[0]):
            z[s, j] += t * q1_kappa[j]
    return kappa
