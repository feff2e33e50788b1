"""Paired bootstrap statistics over results-store rows.

Rows are the dicts of `snakeop.analysis.store.ResultsStore.rows`. Two controllers are
compared on **pairs**: traversals with the same ``scenario_id`` and ``seed`` (the same
scene, liner, payload, disturbance and random draw). If a controller has several rows
for one pair key (e.g. repeated campaigns) their values are averaged, so each pair
counts once. A pair where either value is NaN (e.g. a cost of a traversal that went
nowhere) is dropped for that metric.

The bootstrap resamples pairs with replacement (``n_boot`` times, a seeded
``numpy.random.Generator``) and reports the percentile interval. The statistic is the
difference of means ``mean(a) − mean(b)`` or, with ``relative=True``, the relative
change ``mean(a) / mean(b) − 1``, defined only against a positive baseline mean
(`relative_change` refuses a baseline <= 0: a speed that backs up, or a slip rate of
zero, has no meaningful percentage change; `paired_change` then reports the absolute
difference instead). Success, speed and progress (`ABSOLUTE_METRICS`) are always
compared as absolute differences. Success is a 0/1 metric, so its mean is the success
rate and the difference is in rate units (×100 for percentage points).

Significance: `paired_sign_flip_p` is the two-sided sign-flip (paired permutation)
test of a zero mean difference (exact for up to 16 pairs, Monte Carlo beyond), and
`holm` adjusts a family of p-values by Holm's step-down procedure (Holm 1979), which
controls the family-wise error rate: a table that compares one controller with
several others reports Holm-adjusted p-values.
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from snakeop.core.errors import check_int, check_range

__all__ = [
    "ABSOLUTE_METRICS",
    "as_float",
    "BREAKDOWN_KEYS",
    "COMPARE_METRICS",
    "PairedCI",
    "pair_values",
    "paired_bootstrap",
    "paired_change",
    "relative_change",
    "bootstrap_mean_ci",
    "cluster_bootstrap",
    "compare_controllers",
    "group_rows",
    "breakdown",
    "paired_breakdown",
    "OUTCOME_STRATA",
    "outcome_pairs",
    "fit_slope",
    "holm",
    "paired_sign_flip_p",
]

BREAKDOWN_KEYS = ("fixture", "clearance", "friction", "payload_kg", "sensor_condition")
COMPARE_METRICS = ("success", "speed_m_s", "distance_m", "cost", "slip_events_per_m")
# compared as absolute differences whatever the baseline (rates, speeds, distances)
ABSOLUTE_METRICS = ("success", "speed_m_s", "distance_m", "progress_frac")
_PAIR_KEYS = ("scenario_id", "seed")
_MAX_BOOT_CELLS = 4_000_000  # resampled values held in memory at once


@dataclass(frozen=True)
class PairedCI:
    """A paired comparison of controller a against b on one metric.

    Attributes:
        metric, a, b: the metric and the two controllers.
        point: mean(a) − mean(b), or mean(a)/mean(b) − 1 when ``relative``.
        lo, hi: the bootstrap percentile interval.
        n_pairs: pairs used (both values finite).
        relative: whether the statistic is the relative change.
        ci: the interval's nominal coverage.
    """

    metric: str
    a: str
    b: str
    point: float
    lo: float
    hi: float
    n_pairs: int
    relative: bool = False
    ci: float = 0.95

    @property
    def excludes_zero(self) -> bool:
        return self.n_pairs > 0 and (self.lo > 0 or self.hi < 0)


def _check_boot(n_boot: int, ci: float) -> None:
    check_int("n_boot", n_boot, 1, 10**6)
    check_range("ci", ci, 0.0, 1.0, lo_open=True, hi_open=True)


def as_float(v: Any) -> float:
    """A results-row value as a float; None, strings and non-numbers are NaN."""
    if v is None or isinstance(v, str):
        return math.nan
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def _per_key(rows: Iterable[Mapping[str, Any]], controller: str, metric: str) -> dict[tuple, float]:
    acc: dict[tuple, list[float]] = defaultdict(list)
    for r in rows:
        if r.get("controller") == controller:
            acc[tuple(r.get(k) for k in _PAIR_KEYS)].append(as_float(r.get(metric)))
    return {k: float(np.mean(v)) for k, v in acc.items()}


def pair_values(rows: Sequence[Mapping[str, Any]], metric: str, a: str, b: str) -> tuple[np.ndarray, np.ndarray, list[tuple]]:
    """Matched values of a metric for controllers a and b.

    Returns:
        (xa, xb, keys): arrays of equal length over the pair keys (scenario_id, seed)
        present for both controllers with finite values, in sorted key order.
    """
    va, vb = _per_key(rows, a, metric), _per_key(rows, b, metric)
    keys = sorted((k for k in va.keys() & vb.keys() if math.isfinite(va[k]) and math.isfinite(vb[k])), key=str)
    return (np.array([va[k] for k in keys], dtype=float), np.array([vb[k] for k in keys], dtype=float), keys)


def _boot_means(x: np.ndarray, idx_chunks: Iterable[np.ndarray]) -> np.ndarray:
    return np.concatenate([x[idx].mean(axis=1) for idx in idx_chunks])


def _indices(rng: np.random.Generator, n: int, n_boot: int) -> list[np.ndarray]:
    per = max(1, _MAX_BOOT_CELLS // max(n, 1))
    out, left = [], n_boot
    while left > 0:
        m = min(per, left)
        out.append(rng.integers(0, n, size=(m, n)))
        left -= m
    return out


def relative_change(value: float, baseline: float) -> float:
    """value / baseline − 1.

    Raises:
        ValueError: the baseline is not a finite positive number (a relative change
            against a zero or negative baseline has no meaning; use value − baseline).
    """
    if not (math.isfinite(baseline) and baseline > 0):
        raise ValueError(f"relative change needs a positive baseline, got {baseline:.6g}; "
                         "report the absolute difference instead")
    return value / baseline - 1.0


def paired_bootstrap(rows: Sequence[Mapping[str, Any]], metric: str, a: str, b: str, *, n_boot: int = 2000,
                     ci: float = 0.95, seed: int = 0, relative: bool = False) -> PairedCI:
    """Paired bootstrap CI of controller a minus controller b on one metric.

    Args:
        rows: results-store rows.
        metric: a numeric metric key (e.g. ``success``, ``speed_m_s``).
        a, b: controller names.
        n_boot: bootstrap resamples.
        ci: interval coverage in (0, 1).
        seed: RNG seed (same seed, same interval).
        relative: report mean(a)/mean(b) − 1 instead of the difference.

    Returns:
        The `PairedCI` (NaN point and interval when there are no pairs).

    Raises:
        ValueError: ``relative`` and the baseline mean, or that of a bootstrap
            resample, is not positive (see `relative_change`).
    """
    _check_boot(n_boot, ci)
    xa, xb, _ = pair_values(rows, metric, a, b)
    n = xa.size
    if n == 0:
        return PairedCI(metric, a, b, math.nan, math.nan, math.nan, 0, relative, ci)
    rng = np.random.default_rng(seed)
    idx = _indices(rng, n, n_boot)
    if relative:
        try:
            point = relative_change(float(xa.mean()), float(xb.mean()))
        except ValueError as e:
            raise ValueError(f"{metric} of {a!r} vs {b!r}: {e}") from None
        ma, mb = _boot_means(xa, idx), _boot_means(xb, idx)
        if not np.all(mb > 0):
            raise ValueError(f"{metric} of {a!r} vs {b!r}: relative change needs a positive baseline, but "
                             f"{int(np.sum(mb <= 0))} of {mb.size} bootstrap baseline means are <= 0; "
                             "report the absolute difference instead")
        boot = ma / mb - 1.0
    else:
        boot = _boot_means(xa - xb, idx)
        point = float(xa.mean() - xb.mean())
    boot = boot[np.isfinite(boot)]
    if boot.size == 0:
        return PairedCI(metric, a, b, float(point), math.nan, math.nan, n, relative, ci)
    lo, hi = np.percentile(boot, [50 * (1 - ci), 50 * (1 + ci)])
    return PairedCI(metric, a, b, float(point), float(lo), float(hi), n, relative, ci)


def bootstrap_mean_ci(values: Iterable[float], *, n_boot: int = 2000, ci: float = 0.95,
                      seed: int = 0) -> tuple[float, float, float, int]:
    """Mean of the finite values and its bootstrap percentile interval.

    Returns:
        (mean, lo, hi, n); NaNs when no value is finite.
    """
    _check_boot(n_boot, ci)
    x = np.asarray([as_float(v) for v in values], dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return math.nan, math.nan, math.nan, 0
    rng = np.random.default_rng(seed)
    boot = _boot_means(x, _indices(rng, x.size, n_boot))
    lo, hi = np.percentile(boot, [50 * (1 - ci), 50 * (1 + ci)])
    return float(x.mean()), float(lo), float(hi), int(x.size)


def cluster_bootstrap(a: Iterable[float], b: Iterable[float], clusters: Sequence[Any], *,
                      weights: Iterable[float] | None = None, n_boot: int = 2000, ci: float = 0.95,
                      seed: int = 0) -> dict[str, float]:
    """Paired weighted means of ``a`` and ``b`` with a bootstrap over clusters of samples.

    Samples that share a cluster (a scene, a geometry group) are not independent, so the
    bootstrap resamples whole clusters with replacement: each resample's statistic is
    Σ w·a / Σ w (and the same of b) over the samples of the drawn clusters. Reported:
    the means of a and b, their difference a − b and the ratio mean(a) / mean(b), each
    with its percentile interval (the ratio's only when every resample's mean(b) > 0).

    Args:
        a, b: per-sample values (finite, same length).
        clusters: each sample's cluster label.
        weights: per-sample weights ≥ 0 (default 1).

    Returns:
        {"a", "b", "diff", "diff_lo", "diff_hi", "ratio", "ratio_lo", "ratio_hi",
        "n_samples", "n_clusters"}.
    """
    _check_boot(n_boot, ci)
    x, y = np.asarray(list(a), dtype=float), np.asarray(list(b), dtype=float)
    w = np.ones_like(x) if weights is None else np.asarray(list(weights), dtype=float)
    labels = np.asarray(list(clusters))
    if not (x.shape == y.shape == w.shape == labels.shape) or x.ndim != 1:
        raise ValueError(f"a, b, weights and clusters need one value per sample, got shapes "
                         f"{x.shape}, {y.shape}, {w.shape}, {labels.shape}")
    if not (np.isfinite(x).all() and np.isfinite(y).all() and np.isfinite(w).all()) or (w < 0).any():
        raise ValueError("cluster_bootstrap needs finite values and non-negative weights")
    if x.size == 0 or w.sum() <= 0:
        raise ValueError("cluster_bootstrap needs at least one sample of positive weight")
    _, inv = np.unique(labels, return_inverse=True)
    n_c = int(inv.max()) + 1
    sa, sb, sw = (np.bincount(inv, weights=v, minlength=n_c) for v in (w * x, w * y, w))
    chunks = _indices(np.random.default_rng(seed), n_c, n_boot)  # resampled clusters, chunked for memory
    ba, bb, bw = (np.concatenate([v[i].sum(axis=1) for i in chunks]) for v in (sa, sb, sw))
    ok = bw > 0
    ma, mb = ba[ok] / bw[ok], bb[ok] / bw[ok]
    q = [50 * (1 - ci), 50 * (1 + ci)]
    mean_a, mean_b = float(sa.sum() / sw.sum()), float(sb.sum() / sw.sum())
    d_lo, d_hi = np.percentile(ma - mb, q)
    out = {"a": mean_a, "b": mean_b, "diff": mean_a - mean_b, "diff_lo": float(d_lo), "diff_hi": float(d_hi),
           "ratio": mean_a / mean_b if mean_b > 0 else math.nan, "ratio_lo": math.nan, "ratio_hi": math.nan,
           "n_samples": int(x.size), "n_clusters": n_c}
    if mean_b > 0 and (mb > 0).all():
        r_lo, r_hi = np.percentile(ma / mb, q)
        out["ratio_lo"], out["ratio_hi"] = float(r_lo), float(r_hi)
    return out


def paired_change(rows: Sequence[Mapping[str, Any]], metric: str, a: str, b: str, *, n_boot: int = 2000,
                  ci: float = 0.95, seed: int = 0) -> PairedCI:
    """The relative change of a vs b where the baseline's mean is positive, else the difference.

    Check ``.relative`` of the result to tell which one was reported.
    """
    try:
        return paired_bootstrap(rows, metric, a, b, n_boot=n_boot, ci=ci, seed=seed, relative=True)
    except ValueError:
        return paired_bootstrap(rows, metric, a, b, n_boot=n_boot, ci=ci, seed=seed, relative=False)


def compare_controllers(rows: Sequence[Mapping[str, Any]], a: str, b: str, *,
                        metrics: Sequence[str] = COMPARE_METRICS, n_boot: int = 2000, seed: int = 0,
                        ci: float = 0.95) -> dict[str, PairedCI]:
    """Paired CIs of a vs b. The metrics of `ABSOLUTE_METRICS` (success as a rate
    difference, speed and progress: a baseline that backs up makes a percentage
    meaningless) are absolute differences; the others relative changes where the
    baseline's mean is positive, else absolute differences (see `paired_change`)."""
    return {m: (paired_bootstrap(rows, m, a, b, n_boot=n_boot, seed=seed, ci=ci) if m in ABSOLUTE_METRICS
                else paired_change(rows, m, a, b, n_boot=n_boot, seed=seed, ci=ci))
            for m in metrics}


def paired_sign_flip_p(diffs: Iterable[float], *, n_perm: int = 10_000, seed: int = 0,
                       exact_max_n: int = 16) -> float:
    """Two-sided sign-flip test of H0: the paired differences are symmetric about zero.

    The statistic is |mean(d)|; under H0 each difference's sign is a fair coin. With
    n ≤ ``exact_max_n`` finite differences all 2^n sign patterns are enumerated and
    p = (patterns with |mean| ≥ the observed one) ÷ 2^n; beyond, ``n_perm`` random
    patterns give p = (1 + count) ÷ (1 + n_perm).

    Returns:
        The p-value in (0, 1]; NaN without finite differences.
    """
    check_int("n_perm", n_perm, 1, 10**7)
    d = np.asarray([as_float(v) for v in diffs], dtype=float)
    d = d[np.isfinite(d)]
    n = d.size
    if n == 0:
        return math.nan
    obs = abs(float(d.mean()))
    tol = 1e-12 * max(1.0, float(np.max(np.abs(d))))
    if n <= exact_max_n:
        signs = 1 - 2 * ((np.arange(2**n)[:, None] >> np.arange(n)) & 1)
        stat = np.abs(signs @ d) / n
        return float(np.mean(stat >= obs - tol))
    rng = np.random.default_rng(seed)
    count = 0
    for lo in range(0, n_perm, max(1, _MAX_BOOT_CELLS // n)):
        m = min(n_perm - lo, max(1, _MAX_BOOT_CELLS // n))
        signs = rng.choice(np.array([-1.0, 1.0]), size=(m, n))
        count += int(np.sum(np.abs(signs @ d) / n >= obs - tol))
    return (1 + count) / (1 + n_perm)


def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm–Bonferroni adjusted p-values of one family of tests.

    With the m finite p-values sorted ascending, p_(1) ≤ … ≤ p_(m), the adjusted value
    of the i-th is max over j ≤ i of min(1, (m − j + 1) p_(j)); rejecting the tests whose
    adjusted p is below α controls the family-wise error rate at α. NaN entries (tests
    that could not be run) are not counted in m and stay NaN.

    Returns:
        Adjusted p-values in the input order.
    """
    p = [as_float(v) for v in pvalues]
    idx = sorted((i for i, v in enumerate(p) if math.isfinite(v)), key=lambda i: p[i])
    for i in idx:
        if not 0.0 <= p[i] <= 1.0:
            raise ValueError(f"p-values must lie in [0, 1], got {p[i]!r}")
    m = len(idx)
    out = [math.nan] * len(p)
    running = 0.0
    for rank, i in enumerate(idx):
        running = max(running, min(1.0, (m - rank) * p[i]))
        out[i] = running
    return out


def group_rows(rows: Iterable[Mapping[str, Any]], key: str) -> dict[Any, list[Mapping[str, Any]]]:
    """Rows grouped by the value of ``key`` (rows without it, or NaN, are left out)."""
    out: dict[Any, list[Mapping[str, Any]]] = defaultdict(list)
    for r in rows:
        v = r.get(key)
        if v is None or (isinstance(v, float) and math.isnan(v)):
            continue
        out[v].append(r)
    return dict(sorted(out.items(), key=lambda kv: (isinstance(kv[0], str), kv[0])))


def breakdown(rows: Sequence[Mapping[str, Any]], metric: str, by: str, *, controllers: Sequence[str] | None = None,
              n_boot: int = 1000, seed: int = 0, ci: float = 0.95) -> list[dict[str, Any]]:
    """Per-controller mean of a metric at each level of a scenario factor, with CIs.

    Args:
        rows: results-store rows.
        metric: numeric metric key.
        by: scenario factor (e.g. one of `BREAKDOWN_KEYS`).
        controllers: controllers to include (default: all, sorted).

    Returns:
        One dict per (controller, level): controller, level, n, mean, lo, hi.
    """
    ctrls = controllers if controllers is not None else sorted({str(r.get("controller")) for r in rows})
    out = []
    for level, grp in group_rows(rows, by).items():
        for c in ctrls:
            vals = [r.get(metric) for r in grp if r.get("controller") == c]
            if not vals:
                continue
            m, lo, hi, n = bootstrap_mean_ci(vals, n_boot=n_boot, seed=seed, ci=ci)
            out.append(dict(controller=c, level=level, n=n, mean=m, lo=lo, hi=hi))
    return out


def paired_breakdown(rows: Sequence[Mapping[str, Any]], metric: str, a: str, b: str, by: str, *,
                     n_boot: int = 1000, seed: int = 0, ci: float = 0.95,
                     relative: bool = False) -> dict[Any, PairedCI]:
    """`paired_bootstrap` of a vs b within each level of a scenario factor."""
    return {level: paired_bootstrap(grp, metric, a, b, n_boot=n_boot, seed=seed, ci=ci, relative=relative)
            for level, grp in group_rows(rows, by).items()}


OUTCOME_STRATA = ("both_succeeded", "both_failed", "only_a_succeeded", "only_b_succeeded")


def outcome_pairs(rows: Sequence[Mapping[str, Any]], a: str, b: str, *,
                  groups: Mapping[tuple, Any] | None = None) -> dict[str, set[tuple]]:
    """The pair keys (scenario_id, seed) of a and b, over all pairs and per outcome stratum.

    ``success`` is averaged per pair key (success when > 0.5); pairs where either is
    missing or NaN are left out. Strata (`OUTCOME_STRATA`): both succeeded, both failed,
    only a, only b. With ``groups`` ((scenario_id, seed) -> label), ``"group=<label>"``
    entries hold the pairs of each label.

    A metric recorded over a whole traversal (the supervisor's share of ticks, energy)
    depends on how the traversal ended: a run that jams spends the rest of its time limit
    pressed against the wall. When two controllers fail on different scenarios, the
    difference of their means over all pairs mixes the difference of outcomes with the
    difference of behaviour, and can have either sign whatever each does where their
    outcomes agree (Simpson's paradox); compare within the strata.

    Returns:
        ``{"all": keys, <stratum>: keys, ["group=<label>": keys, ...]}``.
    """
    sa, sb = _per_key(rows, a, "success"), _per_key(rows, b, "success")
    keys = {k for k in sa.keys() & sb.keys() if math.isfinite(sa[k]) and math.isfinite(sb[k])}
    out: dict[str, set[tuple]] = {"all": keys, **{s: set() for s in OUTCOME_STRATA}}
    for k in keys:
        ok_a, ok_b = sa[k] > 0.5, sb[k] > 0.5
        out[OUTCOME_STRATA[0 if ok_a and ok_b else 1 if not (ok_a or ok_b) else 2 if ok_a else 3]].add(k)
    if groups is not None:
        for label in sorted({str(v) for v in groups.values()}):
            out[f"group={label}"] = {k for k in keys if k in groups and str(groups[k]) == label}
    return out


def fit_slope(x: Iterable[float], y: Iterable[float]) -> tuple[float, float, int]:
    """Least-squares line y = slope·x + intercept over the finite pairs.

    Returns:
        (slope, intercept, n); NaNs when fewer than 2 distinct x values.
    """
    xa, ya = np.asarray(list(x), dtype=float), np.asarray(list(y), dtype=float)
    ok = np.isfinite(xa) & np.isfinite(ya)
    xa, ya = xa[ok], ya[ok]
    if xa.size < 2 or np.ptp(xa) == 0:
        return math.nan, math.nan, int(xa.size)
    xm, ym = xa.mean(), ya.mean()
    slope = float(np.sum((xa - xm) * (ya - ym)) / np.sum((xa - xm) ** 2))
    return slope, float(ym - slope * xm), int(xa.size)
