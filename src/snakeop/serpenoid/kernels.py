"""The gait layer's per-tick arithmetic, compiled (numba): one call each per control tick.

- `gait_step_kernel`: `CorrectedGait.step` after its argument checks (clip the
  corrections, rate-limit amplitude, phase, offsets and travelling offsets, Eq. 3,
  the smooth saturation and the feed-forward rate), the same operations in the same
  order as the numpy expressions it replaces (`corrected.sat`, `corrected.sat_derivative`
  stay the reference);
- `gait_speed_kernel`: `steering.gait_speed_m_s` (mean wrapped lag, mean amplitude,
  J0 of the heading amplitude by the 64-node periodic trapezoid rule of
  `gait.axial_projection_factor`).

Each replaces 15-40 numpy calls on 16-element arrays (numpy's per-call overhead was
the cost). Means are summed in loop order, not numpy's pairwise order, so a result may
differ from the numpy expressions in its last bit (the tests bound it).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from snakeop.serpenoid.gait import _N_QUAD  # the periodic trapezoid rule's nodes

__all__ = ["gait_speed_kernel", "gait_step_kernel", "j0_trapezoid"]



@njit(cache=True, nogil=True, error_model="numpy")
def j0_trapezoid(alpha):
    """J0(alpha) as the mean of cos(alpha sin x) over 64 periodic trapezoid nodes."""
    s = 0.0
    h = 2.0 * math.pi / _N_QUAD
    for k in range(_N_QUAD):
        s += math.cos(alpha * math.sin((k + 0.5) * h))
    return s / _N_QUAD


@njit(cache=True, nogil=True, error_model="numpy")
def gait_speed_kernel(amp, psi, omega, link, slip):
    """slip × no-slip speed of the applied wave (m/s, >= 0); see `steering.gait_speed_m_s`."""
    n = psi.shape[0]
    two_pi = 2.0 * math.pi
    lag = 0.0
    for i in range(n - 1):
        lag += (psi[i + 1] - psi[i] + math.pi) % two_pi - math.pi
    lag /= n - 1
    if not lag < -1e-6:
        return 0.0
    a = 0.0
    for i in range(amp.shape[0]):
        a += amp[i]
    a /= amp.shape[0]
    alpha = a / (2.0 * abs(math.sin(0.5 * lag)))
    v = slip * link * omega / abs(lag) * j0_trapezoid(alpha)
    if not math.isfinite(v):
        return 0.0
    return max(0.0, v)


@njit(cache=True, nogil=True, error_model="numpy")
def _clip(x, lo, hi):
    return min(max(x, lo), hi)


@njit(cache=True, nogil=True, error_model="numpy")
def gait_step_kernel(da, dp, sc, b_target, trav, amp, psi, offsets, travel, idx, amp0, phi, max_da, max_dp,
                     max_amp, step_a, step_p, step_b, step_t, knee, limit, base_phase, w, x_out, q_out, qd_out):
    """One `CorrectedGait.step` on its state arrays (amp, psi, offsets, travel: updated in place).

    Args:
        da, dp, trav: raw ΔA, Δφ and travelling offsets (n,) (non-finite entries count as 0).
        sc: amplitude scale, (n,) or (1,) (broadcast), empty for none (non-finite = 1).
        b_target: the slow offsets' target (n,), already clipped to ±limit.
        idx: joint index i as float (n,); amp0, phi: the nominal A and φ.
        max_da, max_dp: correction bounds; max_amp: amplitude bound; step_*: rate limit × dt.
        knee, limit: the saturation; base_phase: ωt after this step (mod 2π); w: ω of this step.
        x_out, q_out, qd_out: the command before the saturation, q* and its feed-forward rate (n,).

    Returns:
        True when some joint reached the saturation knee (the full sat path ran).
    """
    n = amp.shape[0]
    two_pi = 2.0 * math.pi
    n_sc = sc.shape[0]
    x0 = knee * limit
    for i in range(n):
        d = da[i] if math.isfinite(da[i]) else 0.0
        a_t = _clip(d, -max_da, max_da) + amp0
        if n_sc > 0:
            s = sc[i] if n_sc == n else sc[0]
            s = s if math.isfinite(s) else 1.0
            a_t = a_t * _clip(s, 0.0, 1.0)
        a_t = _clip(a_t, 0.0, max_amp)
        amp[i] += _clip(a_t - amp[i], -step_a, step_a)
        p = dp[i] if math.isfinite(dp[i]) else 0.0
        psi_t = idx[i] * (_clip(p, -max_dp, max_dp) + phi)
        err = (psi_t - psi[i] + math.pi) % two_pi - math.pi
        psi[i] += _clip(err, -step_p, step_p)
        offsets[i] += _clip(b_target[i] - offsets[i], -step_b, step_b)
        room = max(x0 - amp[i] - abs(offsets[i]), 0.0)
        t = trav[i] if math.isfinite(trav[i]) else 0.0
        t_t = _clip(t, -room, room)
        travel[i] += _clip(t_t - travel[i], -step_t, step_t)
    big = 0.0
    for i in range(n):
        x = math.sin(base_phase + psi[i]) * amp[i] + offsets[i] + travel[i]
        x_out[i] = x
        q_out[i] = x
        ax = abs(x)
        big = ax if not ax <= big else big  # NaN propagates, as np.maximum.reduce
    full = not big <= x0
    wk = limit - x0
    top = np.nextafter(limit, 0.0)
    for i in range(n):
        c = math.cos(base_phase + psi[i])
        if not full:
            qd_out[i] = amp[i] * w * c
            continue
        x = x_out[i]
        ax = abs(x)
        over = max(ax - x0, 0.0)
        mag = x0 + wk * math.tanh(over / wk) if ax > x0 else ax
        mag = min(mag, top)
        q_out[i] = 0.0 if math.isnan(x) else math.copysign(mag, x)
        dsat = 1.0 / math.cosh(min(over / wk, 350.0)) ** 2 if math.isfinite(x) else 0.0
        qd_out[i] = dsat * amp[i] * w * c
    return full
