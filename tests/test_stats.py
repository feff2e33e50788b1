"""Paired bootstrap statistics: exact cases, independent re-computation, coverage."""

from __future__ import annotations

import math

import numpy as np
import pytest

from snakeop.analysis import stats as S


def rows_for(values_by_ctrl, *, extra=None):
    rows = []
    for ctrl, vals in values_by_ctrl.items():
        for i, v in enumerate(vals):
            r = dict(controller=ctrl, scenario_id=f"sc{i // 3}", seed=i % 3, speed_m_s=float(v),
                     success=float(v > 0.5), fixture="straight" if i % 2 else "elbow")
            if extra:
                r.update(extra(i))
            rows.append(r)
    return rows


def test_identical_controllers_give_zero():
    x = np.random.default_rng(0).normal(0.04, 0.01, 60)
    res = S.paired_bootstrap(rows_for({"a": x, "b": x}), "speed_m_s", "a", "b", n_boot=500)
    assert res.point == 0.0 and res.lo == 0.0 and res.hi == 0.0 and res.n_pairs == 60
    assert not res.excludes_zero


def test_constant_shift_is_exact():
    x = np.random.default_rng(1).normal(0.04, 0.01, 60)
    res = S.paired_bootstrap(rows_for({"a": x + 0.01, "b": x}), "speed_m_s", "a", "b", n_boot=500)
    assert res.point == pytest.approx(0.01, abs=1e-12)
    assert res.lo == pytest.approx(0.01, abs=1e-12) and res.hi == pytest.approx(0.01, abs=1e-12)
    rel = S.paired_bootstrap(rows_for({"a": 1.2 * x, "b": x}), "speed_m_s", "a", "b", n_boot=500, relative=True)
    assert rel.point == pytest.approx(0.2, abs=1e-12) and rel.lo == pytest.approx(0.2, abs=1e-12)


def test_matches_independent_bootstrap_loop():
    rng = np.random.default_rng(2)
    xb = rng.normal(0.0, 1.0, 30)
    xa = xb + rng.normal(0.3, 0.5, 30)
    rows = rows_for({"a": xa, "b": xb})
    res = S.paired_bootstrap(rows, "speed_m_s", "a", "b", n_boot=300, seed=7)
    # same pairs in the same (sorted-key) order, same generator draws, plain loop
    xa2, xb2, keys = S.pair_values(rows, "speed_m_s", "a", "b")
    g = np.random.default_rng(7)
    idx = g.integers(0, 30, size=(300, 30))
    boot = [np.mean(xa2[i] - xb2[i]) for i in idx]
    assert res.lo == pytest.approx(np.percentile(boot, 2.5)) and res.hi == pytest.approx(np.percentile(boot, 97.5))
    assert res.point == pytest.approx(np.mean(xa - xb))


def test_pairing_by_scenario_and_seed_and_nan_dropped():
    rows = [
        dict(controller="a", scenario_id="s1", seed=0, cost=1.0),
        dict(controller="a", scenario_id="s1", seed=1, cost=2.0),
        dict(controller="a", scenario_id="s2", seed=0, cost=math.nan),
        dict(controller="a", scenario_id="s3", seed=0, cost=5.0),  # no partner
        dict(controller="b", scenario_id="s1", seed=1, cost=1.0),
        dict(controller="b", scenario_id="s1", seed=0, cost=0.5),
        dict(controller="b", scenario_id="s2", seed=0, cost=1.0),
        # a repeat of one pair in another campaign: averaged
        dict(controller="b", scenario_id="s1", seed=0, cost=1.5),
    ]
    xa, xb, keys = S.pair_values(rows, "cost", "a", "b")
    assert keys == [("s1", 0), ("s1", 1)]
    assert list(xa) == [1.0, 2.0] and list(xb) == [1.0, 1.0]
    assert S.paired_bootstrap(rows, "cost", "a", "b", n_boot=200).point == pytest.approx(0.5)
    empty = S.paired_bootstrap(rows, "cost", "a", "zzz")
    assert empty.n_pairs == 0 and math.isnan(empty.point)


def test_coverage_sanity():
    # 300 synthetic experiments with a known mean difference; the 95% interval must
    # cover it in roughly 95% of them (percentile bootstrap, n = 50 pairs).
    rng = np.random.default_rng(3)
    true = 0.3
    hits = 0
    n_exp = 300
    for e in range(n_exp):
        base = rng.normal(0, 1, 50)
        rows = rows_for({"a": base + true + rng.normal(0, 0.6, 50), "b": base})
        r = S.paired_bootstrap(rows, "speed_m_s", "a", "b", n_boot=400, seed=e)
        hits += r.lo <= true <= r.hi
    assert 0.88 <= hits / n_exp <= 0.985


def test_breakdown_and_seed_reproducibility():
    x = np.arange(12) / 12
    rows = rows_for({"a": x, "b": x[::-1]})
    out = S.breakdown(rows, "speed_m_s", "fixture", n_boot=200)
    by = {(d["controller"], d["level"]): d for d in out}
    assert by[("a", "elbow")]["mean"] == pytest.approx(np.mean(x[::2]))
    assert by[("a", "straight")]["n"] == 6
    pb = S.paired_breakdown(rows, "speed_m_s", "a", "b", "fixture", n_boot=200)
    assert set(pb) == {"elbow", "straight"}
    r1 = S.paired_bootstrap(rows, "speed_m_s", "a", "b", n_boot=300, seed=5)
    r2 = S.paired_bootstrap(rows, "speed_m_s", "a", "b", n_boot=300, seed=5)
    assert r1 == r2
    cmp = S.compare_controllers(rows, "a", "b", metrics=("success", "speed_m_s", "cost"), n_boot=100)
    # success and speed are absolute differences even against a positive baseline
    assert not cmp["success"].relative and not cmp["speed_m_s"].relative
    assert cmp["speed_m_s"].point == pytest.approx(np.mean(x) - np.mean(x[::-1]), abs=1e-15)
    assert cmp["cost"].n_pairs == 0  # no such metric in these rows


def test_bootstrap_mean_ci_and_slope():
    m, lo, hi, n = S.bootstrap_mean_ci([1.0, 2.0, math.nan, 3.0], n_boot=500)
    assert m == 2.0 and n == 3 and 1.0 <= lo <= 2.0 <= hi <= 3.0
    slope, icpt, n = S.fit_slope([0, 1, 2, 3, math.nan], [1, 3, 5, 7, 100])
    assert slope == pytest.approx(2.0) and icpt == pytest.approx(1.0) and n == 4
    assert math.isnan(S.fit_slope([1, 1], [0, 2])[0])
    with pytest.raises(ValueError, match="n_boot"):
        S.bootstrap_mean_ci([1.0], n_boot=0)
    with pytest.raises(ValueError, match="ci"):
        S.bootstrap_mean_ci([1.0], ci=1.5)


def test_relative_change_refuses_non_positive_baselines():
    assert S.relative_change(0.06, 0.04) == pytest.approx(0.5, abs=1e-12)
    for base in (0.0, -0.02, math.nan):
        with pytest.raises(ValueError, match="positive baseline"):
            S.relative_change(0.05, base)


def test_relative_bootstrap_against_a_backing_up_baseline_is_refused():
    # the baseline backs up (mean speed < 0): "+300 %" or "-300 %" would both be nonsense
    rng = np.random.default_rng(4)
    xb = rng.normal(-0.01, 0.002, 30)
    xa = xb + 0.03
    rows = rows_for({"a": xa, "b": xb})
    with pytest.raises(ValueError, match="positive baseline"):
        S.paired_bootstrap(rows, "speed_m_s", "a", "b", n_boot=200, relative=True)
    # zero baseline (e.g. no slip events at all) is refused too
    with pytest.raises(ValueError, match="positive baseline"):
        S.paired_bootstrap(rows_for({"a": xa, "b": np.zeros(30)}), "speed_m_s", "a", "b", n_boot=200,
                           relative=True)
    # a positive mean whose resamples can reach <= 0 is not a usable relative baseline either
    xs = np.r_[np.full(29, -0.001), 0.5]
    with pytest.raises(ValueError, match="bootstrap baseline means"):
        S.paired_bootstrap(rows_for({"a": xs + 0.01, "b": xs}), "speed_m_s", "a", "b", n_boot=500, relative=True)
    # where relative change is reported, the absolute difference takes its place
    ch = S.paired_change(rows, "speed_m_s", "a", "b", n_boot=200)
    assert not ch.relative and ch.point == pytest.approx(0.03, abs=1e-12)
    cmp = S.compare_controllers(rows, "a", "b", metrics=("speed_m_s",), n_boot=200)
    assert not cmp["speed_m_s"].relative and cmp["speed_m_s"].lo == pytest.approx(0.03, abs=1e-12)
    # a positive baseline keeps the relative change
    ok = S.paired_change(rows_for({"a": 1.5 * (xb + 0.05), "b": xb + 0.05}), "speed_m_s", "a", "b", n_boot=200)
    assert ok.relative and ok.point == pytest.approx(0.5, abs=1e-12)


def test_holm_matches_a_hand_computed_example():
    # p = (0.01, 0.04, 0.03, 0.005), m = 4. Sorted: 0.005, 0.01, 0.03, 0.04, multiplied by
    # 4, 3, 2, 1: 0.02, 0.03, 0.06, 0.04; running maximum: 0.02, 0.03, 0.06, 0.06.
    adj = S.holm([0.01, 0.04, 0.03, 0.005])
    assert adj == pytest.approx([0.03, 0.06, 0.06, 0.02], abs=1e-15)
    # at alpha 0.05 Holm rejects the first and the last; Bonferroni (x4) only the last
    assert [a < 0.05 for a in adj] == [True, False, False, True]
    # capped at 1; NaN (a test that could not run) is not counted in m
    assert S.holm([0.5, math.nan, 0.6]) == pytest.approx([1.0, math.nan, 1.0], nan_ok=True)
    assert S.holm([0.02, math.nan]) == pytest.approx([0.02, math.nan], nan_ok=True)
    assert S.holm([]) == []
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        S.holm([1.2])


def test_sign_flip_p_exact_small_cases_and_monte_carlo_against_enumeration():
    import itertools

    # d = (1, 2, 3): of the 8 sign patterns only +++ and --- reach |mean| = 2
    assert S.paired_sign_flip_p([1.0, 2.0, 3.0]) == pytest.approx(0.25)
    # d = (1, -1): every pattern has |mean| >= 0
    assert S.paired_sign_flip_p([1.0, -1.0]) == 1.0
    assert math.isnan(S.paired_sign_flip_p([math.nan]))
    rng = np.random.default_rng(3)
    d = rng.normal(0.3, 1.0, 12)
    obs = abs(d.mean())
    hits = sum(abs(np.dot(s, d)) / d.size >= obs - 1e-12 for s in itertools.product((-1.0, 1.0), repeat=d.size))
    exact = hits / 2**d.size
    assert S.paired_sign_flip_p(d) == pytest.approx(exact, abs=1e-12)
    mc = S.paired_sign_flip_p(d, n_perm=20_000, seed=1, exact_max_n=0)  # forced Monte Carlo
    assert abs(mc - exact) < 4 * math.sqrt(exact * (1 - exact) / 20_000) + 1e-4


def _outcome_rows():
    """A Simpson's-paradox pair: a engages more over all pairs, less wherever outcomes agree."""
    spec = [  # (scenario, a success, a share, b success, b share, passable)
        ("p1", 1, 0.02, 1, 0.10, True), ("p2", 1, 0.04, 1, 0.12, True),  # both succeed: a − b = −0.08
        ("p3", 1, 0.10, 0, 0.30, True),                                     # only a: −0.20
        ("x1", 0, 0.90, 0, 0.95, False), ("x2", 0, 0.80, 0, 0.85, False),  # both fail (a pushes less): −0.05
        ("x3", 0, 0.85, 1, 0.05, False),                                    # only b: +0.80
    ]
    rows, groups = [], {}
    for sid, sa, fa, sb, fb, ok in spec:
        rows.append(dict(controller="a", scenario_id=sid, seed=0, success=float(sa), supervisor_fraction=fa))
        rows.append(dict(controller="b", scenario_id=sid, seed=0, success=float(sb), supervisor_fraction=fb))
        groups[(sid, 0)] = ok
    rows.append(dict(controller="a", scenario_id="lone", seed=0, success=1.0, supervisor_fraction=0.0))  # unpaired
    return rows, groups


def test_outcome_pairs_split_the_pairs_by_both_outcomes():
    rows, groups = _outcome_rows()
    got = S.outcome_pairs(rows, "a", "b", groups=groups)
    assert got["all"] == {(s, 0) for s in ("p1", "p2", "p3", "x1", "x2", "x3")}
    assert got["both_succeeded"] == {("p1", 0), ("p2", 0)}
    assert got["both_failed"] == {("x1", 0), ("x2", 0)}
    assert got["only_a_succeeded"] == {("p3", 0)} and got["only_b_succeeded"] == {("x3", 0)}
    assert got["group=True"] == {("p1", 0), ("p2", 0), ("p3", 0)}
    assert got["group=False"] == {("x1", 0), ("x2", 0), ("x3", 0)}
    # swapping the controllers swaps the one-sided strata
    sw = S.outcome_pairs(rows, "b", "a")
    assert sw["only_a_succeeded"] == {("x3", 0)} and "group=True" not in sw


def test_supervisor_share_strata_reverse_the_all_pairs_sign_by_hand():
    from snakeop.analysis.report import supervisor_share_strata

    rows, groups = _outcome_rows()
    rows += [dict(controller="f", scenario_id="p1", seed=0, success=1.0, supervisor_fraction=math.nan)]
    got = supervisor_share_strata(rows, "a", ["b", "f"], passable=groups, n_boot=300)
    assert set(got) == {"b"}  # f records no share: not compared
    assert supervisor_share_strata(rows, "f", ["a", "b"], n_boot=50) == {}  # nor as the focus
    d = got["b"]
    fa, fb = [0.02, 0.04, 0.10, 0.90, 0.80, 0.85], [0.10, 0.12, 0.30, 0.95, 0.85, 0.05]
    assert d["all"]["diff"] == pytest.approx(np.mean(fa) - np.mean(fb)) and d["all"]["diff"] > 0
    assert d["all"]["focus"] == pytest.approx(np.mean(fa)) and d["all"]["n"] == 6
    for name, diff in (("both_succeeded", -0.08), ("both_failed", -0.05), ("only_a_succeeded", -0.20),
                       ("only_b_succeeded", 0.80)):
        assert d[name]["diff"] == pytest.approx(diff)
    # a constant within-stratum shift has a degenerate interval at the shift
    assert d["both_succeeded"]["lo"] == pytest.approx(-0.08) and d["both_succeeded"]["hi"] == pytest.approx(-0.08)
    assert d["group=True"]["diff"] == pytest.approx((-0.08 - 0.08 - 0.20) / 3)
    assert d["group=False"]["baseline"] == pytest.approx((0.95 + 0.85 + 0.05) / 3)
