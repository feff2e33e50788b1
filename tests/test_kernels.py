"""The compiled per-tick kernels against independent references.

Each kernel replaced numpy expressions on the control path (docs/performance.md); here
each is checked against an implementation written independently of it: MuJoCo's own
box-QP solver and the QP's KKT conditions, the numpy kinematics of
`projection.lateral_offsets`, scipy's Bessel J0, and plain per-element Python of the
field column and of Eq. 3's rate-limited update, on inputs that reach the rare branches
(NaN/inf, garbage, dead modules, saturation).
"""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
import pytest
from scipy.special import j0

from snakeop.control.kernels import box_qp, lateral_offsets_kernel, progress_mean_squares
from snakeop.control.projection import lateral_offsets
from snakeop.core.contract import Observation
from snakeop.core.spec import SnakeSpec
from snakeop.operator.fields import GARBAGE_LIMIT, GRAVITY_M_S2, FieldBuilder, butterworth_lowpass
from snakeop.operator.policies import asset_checkpoint
from snakeop.operator.runtime import OperatorRuntime
from snakeop.serpenoid import CorrectedGait, SerpenoidParams
from snakeop.serpenoid.corrected import sat, sat_derivative
from snakeop.serpenoid.steering import gait_speed_m_s


def _spd(rng, n):
    a = rng.normal(size=(n, n))
    return a @ a.T + 0.1 * np.eye(n)


def _kkt_residual(h, g, lo, hi, x):
    grad = h @ x + g
    free = (x > lo) & (x < hi)
    r = np.abs(grad[free]).max(initial=0.0)
    r = max(r, np.maximum(-grad[(x <= lo) & (lo < hi)], 0.0).max(initial=0.0))  # at lower: grad >= 0
    return max(r, np.maximum(grad[(x >= hi) & (lo < hi)], 0.0).max(initial=0.0))  # at upper: grad <= 0


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("n", [1, 5, 16])
def test_box_qp_agrees_with_mujoco_and_meets_kkt(seed, n):
    rng = np.random.default_rng(seed)
    h = _spd(rng, n)
    g = rng.normal(scale=3.0, size=n)
    lo = rng.uniform(-1.0, 0.0, n)
    hi = lo + rng.uniform(0.05, 1.0, n)
    x = np.clip(rng.normal(size=n), lo, hi)
    it = box_qp(h, g, lo, hi, x)
    assert it > 0
    ref = np.zeros(n)
    mujoco.mju_boxQP(ref, np.zeros(n * (n + 7)), np.zeros(n, np.int32), h, g, lo, hi)
    assert np.all((x >= lo) & (x <= hi))
    assert _kkt_residual(h, g, lo, hi, x) < 1e-9
    np.testing.assert_allclose(x, ref, atol=1e-7)  # MuJoCo's solver stops at its own tolerance
    assert 0.5 * x @ h @ x + g @ x <= 0.5 * ref @ h @ ref + g @ ref + 1e-12


def test_box_qp_holds_joints_whose_interval_is_a_point():
    rng = np.random.default_rng(3)
    n = 8
    h, g = _spd(rng, n), rng.normal(size=n)
    lo = rng.uniform(-1.0, 0.0, n)
    hi = lo + 0.5
    hi[[1, 4]] = lo[[1, 4]]  # pinned
    x = lo.copy()
    assert box_qp(h, g, lo, hi, x) > 0
    assert np.array_equal(x[[1, 4]], lo[[1, 4]])
    assert _kkt_residual(h, g, lo, hi, x) < 1e-9


def test_box_qp_refuses_an_indefinite_hessian():
    h = np.diag([1.0, -1.0])
    x = np.zeros(2)
    assert box_qp(h, np.array([0.1, 0.1]), np.full(2, -1.0), np.full(2, 1.0), x) == -1


@pytest.mark.parametrize("seed", range(6))
def test_lateral_offsets_kernel_matches_the_numpy_kinematics(seed):
    rng = np.random.default_rng(seed)
    n = 15
    scale = [0.1, 0.5, 1.2][seed % 3]  # 1.2 rad a joint coils the body (the gap floor acts)
    q = rng.normal(scale=scale, size=n)
    y, jac = np.empty(n + 2), np.empty((n + 2, n))
    lateral_offsets_kernel(q, 0.07, 1e-3, y, jac)
    y_ref, jac_ref = lateral_offsets(q, 0.07)
    np.testing.assert_allclose(y, y_ref, rtol=0, atol=1e-14)
    np.testing.assert_allclose(jac, jac_ref, rtol=0, atol=1e-12)


def test_progress_mean_squares_skips_non_finite_joints():
    q = np.array([0.5, np.nan, -4.0, np.inf, 0.1])
    qp = np.array([0.2, 9.0, 0.3, 9.0, -0.4])
    n, mq, mc = progress_mean_squares(q, qp)
    assert n == 3
    assert mq == pytest.approx((0.25 + math.pi**2 + 0.01) / 3)  # -4 rad reads as -pi
    assert mc == pytest.approx((0.04 + 0.09 + 0.16) / 3)
    assert progress_mean_squares(np.full(3, np.nan), np.ones(3))[0] == 0


@pytest.mark.parametrize("amp, phi", [(0.3, -0.6), (0.6, -1.5), (0.2, -2.6), (0.4, 0.5)])
def test_gait_speed_uses_bessel_j0(amp, phi):
    n, omega, ell, slip = 15, 2 * math.pi * 0.5, 0.07, 0.4
    psi = np.arange(n) * phi
    got = gait_speed_m_s(np.full(n, amp), psi, omega, ell, slip)
    if phi > 0:  # the wave runs tail -> head: no forward travel
        assert got == 0.0
        return
    alpha = amp / (2 * abs(math.sin(phi / 2)))
    want = slip * ell * omega / abs(phi) * j0(alpha)
    assert got == pytest.approx(max(want, 0.0), rel=1e-13, abs=1e-15)


# ---- the field column ------------------------------------------------------------
def _reference_column(fb: FieldBuilder, obs: Observation, lp_state: dict) -> np.ndarray:
    """The documented field column, element by element in plain Python."""
    sp, cal, norm = fb.spec, fb.calibration, fb.norm
    b, a = butterworth_lowpass(15.0, sp.control_hz)
    nj, nl = sp.n_joints, sp.n_links
    ok = np.asarray(obs.module_ok, bool)
    jv = np.zeros((nj, 3))
    jm = np.zeros((nj, 3), bool)
    for i in range(nj):
        cur = obs.current[i]
        dead = max(abs(cur) - cal.no_load_current_a[i], 0.0) if math.isfinite(cur) else float("nan")
        vals = ((obs.q[i] - cal.encoder_offset_rad[i]) / sp.joint_limit_rad,
                obs.qd[i] / sp.actuator.speed_limit_rad_s,
                math.copysign(dead, cur) / norm["current_scale_a"] if math.isfinite(cur) else float("nan"))
        for c, v in enumerate(vals):
            jm[i, c] = bool(math.isfinite(v) and abs(v) <= GARBAGE_LIMIT and ok[i + 1])
            jv[i, c] = v if jm[i, c] else 0.0
    z1, z2, yy, st = lp_state["z1"], lp_state["z2"], lp_state["y"], lp_state["started"]
    lv = np.zeros((nl, 1))
    lm = np.zeros((nl, 1), bool)
    for k in range(nl):
        good = True
        for c in range(3):
            x = obs.accel[k, c]
            valid = bool(math.isfinite(x) and abs(x) <= GARBAGE_LIMIT * GRAVITY_M_S2 and ok[k])
            if valid:
                if not st[k, c]:
                    z2[k, c] = (b[2] - a[2]) * x
                    z1[k, c] = (b[1] - a[1] + b[2] - a[2]) * x
                    st[k, c] = True
                y = b[0] * x + z1[k, c]
                z1[k, c], z2[k, c] = b[1] * x - a[1] * y + z2[k, c], b[2] * x - a[2] * y
                yy[k, c] = y
            good = good and valid and st[k, c]
        dyn = yy[k] - np.asarray(cal.accel_static_m_s2[k])
        lv[k, 0] = math.sqrt(float(dyn @ dyn)) / GRAVITY_M_S2
        lm[k, 0] = good and abs(lv[k, 0]) <= GARBAGE_LIMIT
    sides = sp.sensors.pressure_strip_sides
    inst = list(sp.instrumented_links)
    sv = np.zeros((len(inst), 2))
    sm = np.zeros((len(inst), 2), bool)
    pmax = norm["pressure_scale_n"]
    for r, link in enumerate(inst):
        vals = [obs.pressure[r * len(sides) + c] - cal.pressure_offset_n[r * len(sides) + c] for c in range(len(sides))]
        fine = [bool(math.isfinite(v) and abs(v) <= GARBAGE_LIMIT * pmax and ok[link]) for v in vals]
        vals = [v if f else 0.0 for v, f in zip(vals, fine)]
        sv[r, 0] = sum(vals) / pmax
        sm[r, 0] = all(fine) and ok[link] and abs(sv[r, 0]) <= GARBAGE_LIMIT
        if "left" in sides and "right" in sides:
            sv[r, 1] = (vals[sides.index("left")] - vals[sides.index("right")]) / pmax
            sm[r, 1] = sm[r, 0] and abs(sv[r, 1]) <= GARBAGE_LIMIT
    col = np.zeros((12, fb.n_s))

    def interp(ch0, values, mask, w):
        for c in range(values.shape[1]):
            for s in range(fb.n_s):
                den = sum(w[s, j] for j in range(values.shape[0]) if mask[j, c])
                num = sum(w[s, j] * values[j, c] for j in range(values.shape[0]) if mask[j, c])
                col[ch0 + c, s] = num / den if den > 1e-12 else 0.0
                col[ch0 + 6 + c, s] = den

    interp(0, jv, jm, fb._w_joint)
    interp(3, lv, lm, fb._w_link)
    interp(4, sv, sm, fb._w_strip)
    return col


def test_field_column_matches_a_plain_python_reference_under_faults():
    sp = SnakeSpec()
    fb = FieldBuilder(sp)
    rng = np.random.default_rng(5)
    nj, nl, ns = sp.n_joints, sp.n_links, len(sp.strip_names)
    state = {"z1": np.zeros((nl, 3)), "z2": np.zeros((nl, 3)), "y": np.zeros((nl, 3)),
             "started": np.zeros((nl, 3), bool)}
    for t in range(120):
        q, qd, cur = rng.normal(0, 0.4, nj), rng.normal(0, 2, nj), rng.normal(0, 0.5, nj)
        acc = rng.normal(0, 3, (nl, 3)) + [0, 0, GRAVITY_M_S2]
        prs = np.abs(rng.normal(0, 4, ns))
        ok = np.ones(nl, bool)
        if t % 5 == 0:
            q[rng.integers(nj)] = np.nan
            cur[rng.integers(nj)] = -np.inf
        if t % 7 == 0:
            acc[rng.integers(nl), rng.integers(3)] = np.inf if t < 60 else 1e9  # missing, then garbage
            prs[rng.integers(ns)] = np.nan
        if 30 <= t < 50:
            ok[4] = False  # a dead module
        obs = Observation(t=t / sp.control_hz, q=q, qd=qd, current=cur, accel=acc, pressure=prs, module_ok=ok)
        got = fb.update(obs)[:, :, -1].astype(float)
        want = _reference_column(fb, obs, state).astype(np.float32).astype(float)
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7, err_msg=f"tick {t}")


# ---- Eq. 3's update --------------------------------------------------------------
def _reference_gait_step(g: CorrectedGait, dt, da, dp, amp_scale, travel):
    """Eq. 3's rate-limited update on copies of the gait's state, element by element."""
    p, lim = g.params, g.limits
    amp, psi, off, trav = g.amp.copy(), g.psi.copy(), g.offsets.copy(), g.travel.copy()
    b_nom = p.offsets(g.n)
    x0 = lim.knee * lim.limit_rad
    clean = lambda v: v if math.isfinite(v) else 0.0  # noqa: E731
    for i in range(g.n):
        a_t = min(max(clean(da[i]), -g.max_delta_amp), g.max_delta_amp) + p.amplitude_rad
        if amp_scale is not None:
            s = float(np.broadcast_to(amp_scale, (g.n,))[i])
            a_t *= min(max(s if math.isfinite(s) else 1.0, 0.0), 1.0)
        a_t = min(max(a_t, 0.0), g.max_amplitude_rad)
        amp[i] += min(max(a_t - amp[i], -g.max_amp_rate * dt), g.max_amp_rate * dt)
        target = i * (min(max(clean(dp[i]), -g.max_delta_phase), g.max_delta_phase) + p.phase_lag_rad)
        err = (target - psi[i] + math.pi) % (2 * math.pi) - math.pi
        psi[i] += min(max(err, -g.max_phase_rate * dt), g.max_phase_rate * dt)
        off[i] += min(max(b_nom[i] - off[i], -g.max_offset_rate * dt), g.max_offset_rate * dt)
        room = max(x0 - amp[i] - abs(off[i]), 0.0)
        tt = min(max(clean(travel[i]), -room), room)
        trav[i] += min(max(tt - trav[i], -g.max_travel_rate * dt), g.max_travel_rate * dt)
    base = (g.base_phase + p.omega_rad_s * dt) % (2 * math.pi)
    x = np.array([math.sin(base + psi[i]) * amp[i] + off[i] + trav[i] for i in range(g.n)])
    q = sat(x, lim)
    qd = sat_derivative(x, lim) * amp * p.omega_rad_s * np.cos(base + psi)
    return q, qd


@pytest.mark.parametrize("amplitude", [0.3, 0.85])  # inside sat's knee, often beyond it
def test_gait_step_matches_a_plain_python_reference(amplitude):
    sp = SnakeSpec()
    n, dt = sp.n_joints, sp.control_period_s
    nominal = dataclasses.replace(SerpenoidParams.from_spec(sp), amplitude_rad=amplitude)
    g = CorrectedGait(sp, nominal)
    g.set_params(dataclasses.replace(nominal, offsets_rad=tuple(np.linspace(-0.2, 0.3, n))))  # offsets ramp in
    rng = np.random.default_rng(9)
    for t in range(400):
        da, dp, tr = rng.normal(0, 0.3, n), rng.normal(0, 0.6, n), rng.normal(0, 0.2, n)
        for v in (da, dp, tr):
            v[rng.random(n) < 0.05] = np.nan
        scale = (None, 0.7, rng.uniform(-0.2, 1.2, n))[t % 3]
        q_ref, qd_ref = _reference_gait_step(g, dt, da, dp, scale, tr)
        q = g.step(dt, da, dp, amp_scale=scale, travel_offsets=tr)
        np.testing.assert_allclose(q, q_ref, rtol=0, atol=1e-14)
        np.testing.assert_allclose(g.qd_ff, qd_ref, rtol=0, atol=1e-13)
        assert np.all(np.abs(q) < g.limits.limit_rad)


def test_gait_step_refuses_a_wrong_amp_scale_shape():
    sp = SnakeSpec()
    g = CorrectedGait(sp, SerpenoidParams.from_spec(sp))
    with pytest.raises(ValueError, match="amp_scale"):
        g.step(sp.control_period_s, amp_scale=np.ones(3))


# ---- the temporal encoder --------------------------------------------------------
def test_compiled_temporal_step_matches_the_numpy_and_torch_paths():
    ckpt = asset_checkpoint("gano_w48")
    compiled = OperatorRuntime(ckpt, backend="fast")
    assert compiled.fast._compiled
    plain = OperatorRuntime(ckpt, backend="fast")
    plain.fast._compiled = False
    ref = OperatorRuntime(ckpt, backend="torch")
    rng = np.random.default_rng(2)
    for _ in range(150):
        col = rng.normal(size=(compiled.config.n_channels, compiled.config.n_s)).astype(np.float32)
        a, b, c = compiled.step(col).copy(), plain.step(col).copy(), ref.step(col).copy()
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)
        np.testing.assert_allclose(a, c, rtol=0, atol=1e-5)


def test_a_wider_encoder_with_a_larger_kernel_streams_as_the_torch_forward(tmp_path):
    """`--temporal-width 32 --temporal-kernel 5`: the fast runtime (compiled and not) and the
    torch streaming path equal the torch forward of the window, once the window is full."""
    import torch

    from snakeop.operator.checkpoint import save_checkpoint
    from snakeop.operator.model import GaitOperator, OperatorConfig, dilations_for_window

    cfg = OperatorConfig(width=8, window=40, temporal_width=32, temporal_kernel=5,
                         temporal_dilations=dilations_for_window(40, 5))
    torch.manual_seed(0)
    model = GaitOperator(cfg)
    with torch.no_grad():  # leave the zero start: a random Q, so the output is not identically 0
        for prm in model.parameters():
            prm.copy_(torch.randn_like(prm) * 0.2)
    ck = save_checkpoint(model, tmp_path / "op", spec=SnakeSpec())
    compiled, plain, ref = (OperatorRuntime(ck, backend=b) for b in ("fast", "fast", "torch"))
    plain.fast._compiled = False
    rng = np.random.default_rng(4)
    cols = rng.normal(size=(60, cfg.n_channels, cfg.n_s)).astype(np.float32)
    for col in cols:
        a, b, c = compiled.step(col).copy(), plain.step(col).copy(), ref.step(col).copy()
    window = torch.from_numpy(np.ascontiguousarray(cols[-40:].transpose(1, 2, 0)))[None]
    full = model(window)[0].detach().numpy()
    for got in (a, b, c):  # float32 arithmetic in three orders
        np.testing.assert_allclose(got, full, rtol=0, atol=2e-5)
    assert np.abs(full).max() > 1e-3


def test_compiled_temporal_step_refuses_a_wrong_column_shape():
    rt = OperatorRuntime(asset_checkpoint("gano_w48"), backend="fast")
    with pytest.raises(ValueError, match="column must have shape"):
        rt.fast.step(np.zeros((3, 5), np.float32))


def test_projected_boxes_equal_the_numpy_box_bounds():
    """The compiled tick's boxes H, T, B against `box_bounds`, zero stiffness included."""
    from snakeop.control.projection import CommandProjector, box_bounds

    sp = SnakeSpec()
    pr = CommandProjector(sp)
    rng = np.random.default_rng(4)
    n = sp.n_joints
    for t in range(200):
        q_prev = rng.uniform(-1, 1, n) * sp.joint_limit_rad
        q, qd, q_des = rng.normal(0, 0.5, n), rng.normal(0, 2, n), rng.normal(0, 0.8, n)
        k, c = rng.uniform(0, 30, n), rng.uniform(0, 0.5, n)
        k[rng.random(n) < 0.1] = 0.0
        r = pr.project(q_des=q_des, q=q, qd=qd, q_prev=q_prev, stiffness=k, damping=c,
                       w_est=None if t % 2 else 0.12)
        want = box_bounds(q=q, qd=qd, q_prev=q_prev, stiffness=k, damping=c, angle_limit_rad=pr.angle_limit_rad,
                          rate_step_rad=pr.rate_step_rad, torque_max_nm=pr.torque_max_nm)
        for got, ref in zip((r.box_lo, r.box_hi, r.hard_lo, r.hard_hi, r.torque_lo, r.torque_hi), want):
            np.testing.assert_array_equal(got, ref)
        assert np.all((r.q_cmd >= r.box_lo) & (r.q_cmd <= r.box_hi))


def test_the_supervisors_signals_match_peak_strip_load_and_the_joint_rule():
    from snakeop.control.kernels import _pairwise_sum, current_signal, pressure_signal
    from snakeop.control.supervisor import SupervisorConfig, peak_strip_load

    sp = SnakeSpec()
    c = SupervisorConfig()
    w = sp.strip_to_joint_matrix() != 0
    rng = np.random.default_rng(8)
    off = np.zeros(sp.n_joints, bool)
    for t in range(600):
        p = rng.exponential(0.3, w.shape[1]) * (rng.random(w.shape[1]) < 0.7)
        cur = rng.normal(0.0, 0.6, sp.n_joints)
        if t % 4 == 0:
            p[rng.integers(len(p))] = [np.nan, np.inf, -0.5][t % 3]
            cur[rng.integers(len(cur))] = np.nan
        if t % 50 == 0:
            p[:] = np.nan
        has, enter, exit_ok = pressure_signal(p, c.pressure_enter, c.pressure_exit, c.share_min_load, c.share_enter,
                                              c.share_exit, w, off)
        pmax, share, k = peak_strip_load(p)
        assert has == (k >= 0)
        if has:
            assert enter == (pmax > c.pressure_enter or (pmax >= c.share_min_load and share > c.share_enter))
            assert exit_ok == (pmax < c.pressure_exit and (share < c.share_exit or pmax < c.share_min_load))
            hot = np.flatnonzero(np.where(np.isfinite(p), p, 0.0) > c.pressure_enter)
            assert np.array_equal(off, w[:, hot if hot.size else [k]].any(axis=1))
        has, enter, exit_ok = current_signal(cur, c.current_enter, c.current_exit, off)
        a = np.abs(cur)
        fin = np.isfinite(a)
        assert has and enter == (a[fin].max() > c.current_enter) and exit_ok == (a[fin].max() < c.current_exit)
        assert np.array_equal(off, fin & (np.where(fin, a, 0.0) > c.current_enter))
    for n in (3, 8, 16, 29, 128):  # numpy's pairwise float sum, bit for bit
        x = rng.exponential(1.0, n)
        assert _pairwise_sum(x) == np.add.reduce(x)


def test_clearance_head_kernel_matches_a_float64_reference():
    from snakeop.operator.kernels import clearance_head

    rng = np.random.default_rng(7)
    s, w, p, q = 32, 48, 32, 32
    h = rng.normal(0, 1.0, (s, w)).astype(np.float32)
    w1, b1 = rng.normal(0, 0.3, (2 * w, p)).astype(np.float32), rng.normal(0, 0.3, p).astype(np.float32)
    w2, b2 = rng.normal(0, 0.3, p).astype(np.float32), 0.2
    q1k = rng.normal(0, 1.0, q).astype(np.float32)
    z = rng.normal(0, 1.0, (s, q)).astype(np.float32)
    z0 = z.copy()
    kappa = clearance_head(h, w1, b1, w2, b2, q1k, 1.4, 0.4, np.zeros(p), z)
    # the same arithmetic written out in float64
    pooled = np.concatenate([h.mean(axis=0), h.max(axis=0)]).astype(np.float64)
    a = pooled @ w1.astype(np.float64) + b1
    zk = float((a / (1.0 + np.exp(-a))) @ w2.astype(np.float64) + b2)
    want = 1.0 + np.log1p(np.exp(zk))
    assert kappa == pytest.approx(want, rel=1e-6)
    np.testing.assert_allclose(z, z0 + ((want - 1.4) / 0.4) * q1k[None, :], rtol=1e-5, atol=1e-5)
    # past softplus's threshold the estimate is 1 + z itself, as torch's softplus
    big = clearance_head(h, w1, b1, w2, 50.0, q1k, 1.4, 0.4, np.zeros(p), z0.copy())
    assert big == pytest.approx(1.0 + zk - 0.2 + 50.0, rel=1e-6)
