"""Tests of the safety supervisor: each cause, hysteresis, resumption, NaN handling."""

from __future__ import annotations

import math

import numpy as np
import pytest

from snakeop.control.supervisor import SafetySupervisor, SupervisorConfig, peak_strip_load
from snakeop.core.spec import SnakeSpec

SPEC = SnakeSpec()
NJ = SPEC.n_joints
NS = len(SPEC.strip_names)
DT = SPEC.control_period_s
CFG = SupervisorConfig()


def run(sup, n, *, t0=0.0, current=None, pressure=None, progress=None):
    """Feed n ticks; current/pressure/progress may be callables of t. Returns actions and times."""
    acts, ts = [], []
    for k in range(n):
        t = t0 + k * DT
        cur = current(t) if callable(current) else current
        pr = pressure(t) if callable(pressure) else pressure
        pg = progress(t) if callable(progress) else progress
        acts.append(sup.step(t, current_norm=cur, pressure_norm=pr, progress=pg))
        ts.append(t)
    return acts, np.array(ts)


def cur_at(joint, level, base=0.3):
    c = np.full(NJ, base)
    c[joint] = level
    return c


def test_current_trigger_timing_event_and_local_compliance():
    sup = SafetySupervisor(SPEC, CFG)
    acts, ts = run(sup, 40, current=cur_at(7, 0.5))
    assert not any(a.active for a in acts) and sup.events == []
    t0 = ts[-1] + DT
    acts, ts = run(sup, 200, t0=t0, current=cur_at(7, 0.97))
    first = next(k for k, a in enumerate(acts) if a.active)
    # the timer counts from the first tick above the threshold, so it fires after 0.25 s
    assert ts[first] - t0 == pytest.approx(CFG.current_time_s - DT, abs=DT + 1e-9)
    ev = sup.events[0]
    assert ev["cause"] == "current" and ev["action"] == "intervene" and ev["joints"] == [7]
    assert ev["t"] == pytest.approx(ts[first])
    assert sup.current_limit_triggers == 1
    final = acts[-1]
    assert np.allclose(final.amp_scale, CFG.amp_floor)
    s = final.stiffness_scale
    assert s[7] == pytest.approx(CFG.stiffness_floor)
    assert np.all(s[[6, 8]] < 1.0) and np.all(s[[6, 8]] > s[7])
    far = np.abs(np.arange(NJ) - 7) > CFG.neighbourhood_joints
    assert np.all(s[far] == 1.0)


def test_short_current_burst_does_not_trigger():
    sup = SafetySupervisor(SPEC, CFG)
    n_burst = int(CFG.current_time_s / DT) - 3
    for _ in range(5):
        run(sup, n_burst, t0=sup.t + DT if sup.t is not None else 0.0, current=cur_at(3, 1.2))
        run(sup, 10, t0=sup.t + DT, current=cur_at(3, 0.5))
    assert sup.events == [] and sup.current_limit_triggers == 0


def test_amplitude_ramps_smoothly_and_resumes():
    sup = SafetySupervisor(SPEC, CFG)
    acts, _ = run(sup, 200, current=cur_at(2, 1.0))
    acts2, ts2 = run(sup, 400, t0=200 * DT, current=cur_at(2, 0.2))
    allacts = acts + acts2
    amp = np.array([a.amp_scale[0] for a in allacts])
    stiff = np.array([a.stiffness_scale for a in allacts])
    # smoothstep slope <= 1.5, intensity rate = 1/ramp_s
    max_step = (1 - CFG.amp_floor) * 1.5 * DT / CFG.ramp_s
    assert np.max(np.abs(np.diff(amp))) <= max_step + 1e-12
    assert np.max(np.abs(np.diff(stiff, axis=0))) <= (1 - CFG.stiffness_floor) * 1.5 * DT / CFG.ramp_s + 1e-12
    # release: exit condition held min_hold_s, then ramps back to exactly 1
    rel = next(k for k, a in enumerate(acts2) if not a.active)
    assert ts2[rel] - 200 * DT == pytest.approx(CFG.min_hold_s - DT, abs=DT + 1e-9)
    assert [e["action"] for e in sup.events] == ["intervene", "resume"]
    assert np.all(acts2[-1].amp_scale == 1.0) and np.all(acts2[-1].stiffness_scale == 1.0)
    back = rel + int(CFG.ramp_s / DT) + 1
    assert np.all(amp[200 + back:] == 1.0)


def test_hysteresis_no_chattering_around_thresholds():
    # engaged, then a signal oscillating across the ENTER threshold but above EXIT: stays engaged
    sup = SafetySupervisor(SPEC, CFG)
    run(sup, 60, current=cur_at(5, 1.0))
    osc = lambda t: cur_at(5, 0.92 + 0.07 * math.sin(2 * math.pi * 3.0 * t))  # noqa: E731
    acts, _ = run(sup, 800, t0=60 * DT, current=osc)
    assert all(a.active for a in acts)
    assert [e["action"] for e in sup.events] == ["intervene"]
    # oscillating across the EXIT threshold faster than min_hold_s: no release
    osc2 = lambda t: cur_at(5, 0.80 + 0.05 * math.sin(2 * math.pi * 2.0 * t))  # noqa: E731
    acts, _ = run(sup, 800, t0=860 * DT, current=osc2)
    assert all(a.active for a in acts) and len(sup.events) == 1
    # not engaged: crossing the enter threshold for less than current_time_s each time never fires
    sup2 = SafetySupervisor(SPEC, CFG)
    osc3 = lambda t: cur_at(5, 0.95 + 0.05 * math.sin(2 * math.pi * 3.0 * t))  # noqa: E731 (above 1/6 s)
    acts, _ = run(sup2, 1600, current=osc3)
    assert not any(a.active for a in acts) and sup2.events == []


def test_pressure_causes_peak_and_share():
    sup = SafetySupervisor(SPEC, CFG)
    p = np.full(NS, 0.1)
    k_strip = SPEC.strip_names.index("strip6_left")
    p[k_strip] = 0.95
    acts, _ = run(sup, 3, pressure=p)
    n_need = int(round(CFG.pressure_time_s / DT))
    assert not acts[n_need - 2].active and acts[n_need - 1].active
    ev = sup.events[0]
    assert ev["cause"] == "pressure" and ev["joints"] == [5, 6]  # link 6 lies between joints 5 and 6
    # a single-sample spike does not trigger
    sup2 = SafetySupervisor(SPEC, CFG)
    spike = lambda t: p if abs(t - 0.5) < DT / 2 else np.full(NS, 0.1)  # noqa: E731
    acts, _ = run(sup2, 120, pressure=spike)
    assert not any(a.active for a in acts)
    # moderate load concentrated on one strip: share rule
    sup3 = SafetySupervisor(SPEC, CFG)
    q = np.full(NS, 0.01)
    q[0] = 0.5
    mx, share, k = peak_strip_load(q)
    assert (mx, k) == (0.5, 0) and share == pytest.approx(0.5 / (0.5 + 0.01 * (NS - 1)))
    acts, _ = run(sup3, 10, pressure=q)
    assert acts[-1].active and sup3.events[0]["joints"] == [0]
    # the same total spread evenly is no concentration
    sup4 = SafetySupervisor(SPEC, CFG)
    acts, _ = run(sup4, 200, pressure=np.full(NS, 0.6))
    assert not any(a.active for a in acts)


def test_progress_cause_is_a_timed_attempt_and_refires():
    cfg = SupervisorConfig(progress_time_s=2.0, progress_hold_s=1.0, ramp_s=0.25)
    sup = SafetySupervisor(SPEC, cfg)
    acts, ts = run(sup, int(7.5 / DT), progress=0.0)  # fires near 2 s and 5 s
    on = np.array([a.active for a in acts])
    enters = [e["t"] for e in sup.events if e["action"] == "intervene"]
    resumes = [e["t"] for e in sup.events if e["action"] == "resume"]
    assert len(enters) == 2 and len(resumes) == 2
    assert enters[0] == pytest.approx(2.0 - DT, abs=DT + 1e-9)
    assert resumes[0] - enters[0] == pytest.approx(1.0, abs=DT + 1e-9)
    assert enters[1] - resumes[0] == pytest.approx(2.0, abs=DT + 1e-9)
    assert sup.events[0]["joints"] == list(range(NJ))
    full = acts[int(2.9 / DT)]
    assert np.allclose(full.amp_scale, cfg.amp_floor) and np.allclose(full.stiffness_scale, cfg.stiffness_floor)
    assert on.sum() > 0
    # good progress never fires; missing progress (None/NaN) neither advances nor resets the timer
    sup2 = SafetySupervisor(SPEC, cfg)
    run(sup2, int(1.5 / DT), progress=0.0)
    run(sup2, int(5.0 / DT), t0=1.5, progress=None)
    run(sup2, int(0.4 / DT), t0=6.5, progress=float("nan"))
    assert sup2.events == []
    acts, _ = run(sup2, int(0.6 / DT), t0=6.9, progress=0.0)
    assert acts[-1].active
    sup3 = SafetySupervisor(SPEC, cfg)
    acts, _ = run(sup3, int(10 / DT), progress=0.8)
    assert not any(a.active for a in acts)


def test_nan_and_garbage_inputs_never_crash_or_leak():
    sup = SafetySupervisor(SPEC, CFG)
    rng = np.random.default_rng(3)
    for k in range(2000):
        cur = rng.uniform(0, 1.3, NJ)
        cur[rng.uniform(size=NJ) < 0.3] = np.nan
        if k % 7 == 0:
            cur[:] = np.nan
        pr = rng.uniform(-0.2, 1.5, NS)
        pr[rng.uniform(size=NS) < 0.3] = np.nan
        if k % 11 == 0:
            pr[:] = np.inf * np.sign(rng.normal())
        t = float("nan") if k % 13 == 0 else k * DT
        a = sup.step(t, current_norm=cur, pressure_norm=pr if k % 5 else None,
                     progress=float("nan") if k % 3 else rng.normal())
        assert np.all(np.isfinite(a.amp_scale)) and np.all(np.isfinite(a.stiffness_scale))
        assert np.all((a.amp_scale >= CFG.amp_floor - 1e-12) & (a.amp_scale <= 1.0))
        assert np.all((a.stiffness_scale >= CFG.stiffness_floor - 1e-12) & (a.stiffness_scale <= 1.0))
    for e in sup.events:
        assert set(e) == {"t", "cause", "joints", "action"} and math.isfinite(e["t"])
    # the NaN joint is not an offender, an all-NaN vector is "missing"
    s2 = SafetySupervisor(SPEC, CFG)
    c = cur_at(4, 1.0)
    c[9] = np.nan
    run(s2, 40, current=c)
    assert s2.events[0]["joints"] == [4]
    with pytest.raises(ValueError, match="current_norm"):
        s2.step(1.0, current_norm=np.zeros(3))


def test_config_validation_and_reset():
    with pytest.raises(ValueError, match="unknown key"):
        SupervisorConfig.from_dict({"current_enter": 0.9, "foo": 1})
    with pytest.raises(ValueError, match="current_exit"):
        SupervisorConfig(current_enter=0.8, current_exit=0.9)
    with pytest.raises(ValueError, match="amp_floor"):
        SupervisorConfig(amp_floor=1.0)
    with pytest.raises(ValueError, match="ramp_s"):
        SupervisorConfig(ramp_s=0.0)
    sup = SafetySupervisor(SPEC, CFG)
    run(sup, 40, current=cur_at(1, 1.0))
    assert sup.current_limit_triggers == 1
    sup.reset()
    assert sup.events == [] and sup.current_limit_triggers == 0 and not sup.active
