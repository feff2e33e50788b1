"""Gait-quality and disturbance measures of one traversal log (the radar of Fig. 5a and more).

Wave coherence, phase smoothness, contact balance, pressure concentration per body third,
disturbance recovery, endpoint error and control-step latency; `snakeop.analysis.metrics`
combines them into the results-store row (definitions in its module docstring).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np
from scipy.signal import hilbert

from snakeop.core.errors import SpecError
from snakeop.core.spec import SnakeSpec

if TYPE_CHECKING:  # annotations only: metrics imports this module
    from snakeop.analysis.metrics import Outcome

__all__ = ["wave_coherence", "phase_smoothness", "strip_layout", "contact_balance", "pressure_concentration",
           "disturbance_recovery", "recovery_distances", "endpoint_error", "latency_stats"]


def _dt(t: np.ndarray) -> float:
    return float(np.median(np.diff(t)))


# ---------------------------------------------------------------------------------------
# gait quality
# ---------------------------------------------------------------------------------------
def _analytic(q: np.ndarray, trim_frac: float) -> np.ndarray:
    z = hilbert(q - q.mean(axis=0), axis=0)
    n = int(trim_frac * q.shape[0])
    return z[n: q.shape[0] - n] if q.shape[0] - 2 * n >= 4 else z


def wave_coherence(q: np.ndarray, *, edge_trim_frac: float = 0.1) -> float:
    """Fraction of the joint-wave energy explained by one travelling wave.

    Args:
        q: (T, nj) joint angles (rad).
        edge_trim_frac: share of samples dropped at each end after the Hilbert transform.

    Returns:
        σ₁² ÷ Σσₖ² of the analytic signal's SVD, in [1/nj, 1]; NaN if q is constant.
    """
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[0] < 8:
        return math.nan
    z = _analytic(q, edge_trim_frac)
    sv = np.linalg.svd(z, compute_uv=False)
    tot = float(np.sum(sv**2))
    return float(sv[0] ** 2 / tot) if tot > 1e-24 else math.nan


def phase_smoothness(q: np.ndarray, dt: float, *, edge_trim_frac: float = 0.1,
                     stride_frac: float = 0.125) -> float:
    """Uniformity of the measured wave's phase advance (see the module docstring).

    Args:
        q: (T, nj) joint angles (rad).
        dt: sample period (s).
        edge_trim_frac: share of samples dropped at each end.
        stride_frac: stride h of the second difference, in measured gait periods.

    Returns:
        1 − clip(RMS(Δ²_h θ) ÷ (ω̂ h), 0, 1) in [0, 1]; NaN without oscillation.
    """
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[0] < 8:
        return math.nan
    z = _analytic(q, edge_trim_frac)
    amp = np.abs(z)
    keep = np.median(amp, axis=0) > 1e-9
    if not np.any(keep):
        return math.nan
    theta = np.unwrap(np.angle(z[:, keep]), axis=0)
    dur = (theta.shape[0] - 1) * dt
    omega = float(np.median(np.abs(theta[-1] - theta[0]) / dur))
    if omega <= 1e-9:
        return math.nan
    h = max(1, int(round(stride_frac * 2 * math.pi / omega / dt)))
    if theta.shape[0] <= 2 * h:
        return math.nan
    d2 = theta[2 * h:] - 2 * theta[h:-h] + theta[: -2 * h]
    rough = float(np.sqrt(np.mean(d2**2))) / (omega * h * dt)
    return 1.0 - min(max(rough, 0.0), 1.0)


def strip_layout(meta: Mapping[str, Any], spec: SnakeSpec) -> tuple[np.ndarray, np.ndarray]:
    """Link index and side (+1 left, −1 right) of each pressure strip.

    The layout is the spec's (`SnakeSpec.strip_links`, `SnakeSpec.strip_sides`); a trace
    that records ``meta["strip_names"]`` must agree with it.

    Raises:
        SpecError: the trace's strip names differ from the spec's, or a side is neither left nor right.
    """
    names = meta.get("strip_names")
    if names and tuple(map(str, names)) != tuple(spec.strip_names):
        raise SpecError(f"trace strip_names {list(names)} do not match the spec's {list(spec.strip_names)}")
    bad = sorted(set(spec.strip_sides) - {"left", "right"})
    if bad:
        raise SpecError(f"strip sides must be 'left' or 'right', the spec has {bad}")
    sides = [1 if side == "left" else -1 for side in spec.strip_sides]
    return np.asarray(spec.strip_links, dtype=int), np.asarray(sides, dtype=int)


def contact_balance(pressure: np.ndarray, sides: np.ndarray, *, contact_threshold_n: float = 0.5) -> float:
    """Time-averaged left/right balance 1 − |L − R| ÷ (L + R) over contact samples.

    Args:
        pressure: (T, n_strips) strip loads (N).
        sides: (n_strips,) +1 left, −1 right.
        contact_threshold_n: minimum L + R for a sample to count (N).

    Returns:
        Balance in [0, 1]; NaN if no sample is in contact.
    """
    p = np.clip(np.asarray(pressure, dtype=float), 0.0, None)
    left = p[:, sides > 0].sum(axis=1)
    right = p[:, sides < 0].sum(axis=1)
    tot = left + right
    on = tot > max(contact_threshold_n, 1e-12)
    if not np.any(on):
        return math.nan
    return float(np.mean(1.0 - np.abs(left[on] - right[on]) / tot[on]))


def pressure_concentration(pressure: np.ndarray, links: np.ndarray, n_links: int,
                           max_safe_load_n: float) -> dict[str, float]:
    """Mean over time of each body third's largest strip load ÷ the safe skin load.

    (The paper's pressure concentration index, Fig. 9b; the supervisor's instantaneous
    per-strip reading is `snakeop.control.supervisor.peak_strip_load`.)

    Args:
        pressure: (T, n_strips) strip loads (N).
        links: (n_strips,) link index of each strip.
        n_links: number of links (region by link centre s = (k + 0.5) / n_links).
        max_safe_load_n: safe skin load (N).

    Returns:
        ``{"head": c, "middle": c, "tail": c}`` (NaN for a region without strips).
    """
    p = np.clip(np.asarray(pressure, dtype=float), 0.0, None)
    s = (np.asarray(links) + 0.5) / n_links
    region = np.minimum((s * 3).astype(int), 2)
    out = {}
    for r, name in enumerate(("head", "middle", "tail")):
        cols = region == r
        out[name] = float(np.mean(p[:, cols].max(axis=1)) / max_safe_load_n) if np.any(cols) else math.nan
    return out


def _disturbance_times(meta: Mapping[str, Any], kinds: tuple[str, ...]) -> list[tuple[str, float]]:
    out = []
    for d in meta.get("disturbances") or []:
        kind = d.get("kind")
        td = d.get("t", d.get("start_s"))
        if kind in kinds and td is not None:
            out.append((str(kind), float(td)))
    return out


def disturbance_recovery(t: np.ndarray, head_s: np.ndarray, times: list[float], *, window_s: float) -> float:
    """Mean of clip(v_after ÷ v_before, 0, 1) over disturbance times (module docstring)."""
    ratios = []
    t0, t1 = float(t[0]), float(t[-1])
    for td in times:
        a, b = max(t0, td - window_s), min(t1, td + window_s)
        if td - a <= 0 or b - td <= 0:
            continue
        v_before = (np.interp(td, t, head_s) - np.interp(a, t, head_s)) / (td - a)
        v_after = (np.interp(b, t, head_s) - np.interp(td, t, head_s)) / (b - td)
        if v_before > 1e-9:
            ratios.append(min(max(v_after / v_before, 0.0), 1.0))
    return float(np.mean(ratios)) if ratios else math.nan


def recovery_distances(t: np.ndarray, head_s: np.ndarray, head_lat: np.ndarray, times: list[float], *,
                       period_s: float, band_m: float, hold_s: float) -> list[float]:
    """Centreline distance from each disturbance until the lateral offset settles.

    Args:
        t, head_s, head_lat: (T,) time (s), progress (m), lateral offset (m).
        times: disturbance times (s).
        period_s: gait period of the centred moving average (s).
        band_m: settling band (m).
        hold_s: time the offset must stay within the band (s).

    Returns:
        One distance (m) per disturbance, NaN where it never settled within the log.
    """
    dt = _dt(t)
    half = max(1, int(round(period_s / (2 * dt))))
    n = 2 * half + 1
    if t.size < n:
        return [math.nan] * len(times)
    kern = np.ones(n) / n
    e = np.full(t.size, np.nan)
    e[half: t.size - half] = np.convolve(head_lat, kern, mode="valid")
    n_hold = int(math.ceil(hold_s / dt - 1e-9))
    out = []
    for td in times:
        pre = (t >= td - period_s) & (t <= td)
        if not np.any(pre):
            out.append(math.nan)
            continue
        dev = np.abs(e - float(np.mean(head_lat[pre])))
        inside = dev <= band_m  # NaN compares False: the edges never count as settled
        k0 = int(np.searchsorted(t, td, side="left"))
        found = math.nan
        for k in range(k0, t.size - n_hold):
            if inside[k] and np.all(inside[k: k + n_hold + 1]):
                found = max(0.0, float(head_s[k] - np.interp(td, t, head_s)))
                break
        out.append(found)
    return out


def endpoint_error(t: np.ndarray, head_lat: np.ndarray, outcome: Outcome) -> float:
    """Signed lateral head offset at the exit (m), NaN if the run failed."""
    if not outcome.success:
        return math.nan
    return float(np.interp(outcome.t_exit, t, head_lat))


def latency_stats(step_time: np.ndarray, *, warmup_steps: int = 10, control_hz: float = 80.0) -> dict[str, float]:
    """Control-step latency after warm-up: mean/p50/p99/max (ms) and deadline misses.

    Args:
        step_time: (T,) step wall times (s).
        warmup_steps: leading steps excluded.
        control_hz: control rate; a step longer than its period misses the deadline.

    Returns:
        keys ``latency_mean_ms``, ``latency_p50_ms``, ``latency_p99_ms``,
        ``latency_max_ms``, ``deadline_misses``, ``deadline_miss_frac``.
    """
    x = np.asarray(step_time, dtype=float)
    x = x[warmup_steps:] if x.size > warmup_steps else x
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {k: math.nan for k in ("latency_mean_ms", "latency_p50_ms", "latency_p99_ms", "latency_max_ms",
                                       "deadline_misses", "deadline_miss_frac")}
    ms = 1e3 * x
    misses = int(np.sum(x > 1.0 / control_hz))
    return {
        "latency_mean_ms": float(ms.mean()),
        "latency_p50_ms": float(np.percentile(ms, 50)),
        "latency_p99_ms": float(np.percentile(ms, 99)),
        "latency_max_ms": float(ms.max()),
        "deadline_misses": float(misses),
        "deadline_miss_frac": misses / x.size,
    }


