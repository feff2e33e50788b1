"""Physics validation: the rig does what real snakes do, and not what they cannot.

Numbers measured here are reported in full by ``benchmarks/physics_validation.py``.
"""

import mujoco
import numpy as np
import pytest

from snakeop.control.fixed import OpenLoopSerpenoid
from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.core.spec import SnakeSpec
from snakeop.experiments.validation import energy_balance, fit_speed_exponents, open_ground_speed, passage_table


@pytest.mark.parametrize("amp", [0.12, 0.18])
def test_isotropic_friction_gives_no_propulsion(amp):
    """Liljebäck et al. (TAC 2011): with isotropic friction a planar snake cannot propel itself.

    Tolerance: below 5 % of the anisotropic speed of the same gait and below 5 mm/s.
    (Coulomb friction and inertia leave a small residual drift that grows with amplitude:
    ~3-4 % at these amplitudes, ~15 % at the nominal 0.5 rad.)
    """
    v_iso = open_ground_speed(amp, 0.5, isotropic=True)
    v_aniso = open_ground_speed(amp, 0.5)
    assert v_aniso > 0.02
    assert abs(v_iso) < 0.05 * v_aniso
    assert abs(v_iso) < 0.005


def test_wave_direction_sets_travel_direction():
    assert open_ground_speed(0.15, 0.5, phase_lag_rad=-0.6) > 0.02
    assert open_ground_speed(0.15, 0.5, phase_lag_rad=+0.6) < -0.02


def test_speed_grows_with_amplitude_and_frequency():
    """Averaged model (viscous friction): v ∝ A² ω. With Coulomb friction the amplitude
    dependence is steeper (measured ≈ 3) because the transverse force saturates at μN;
    the frequency exponent stays ≈ 1 (speed per cycle depends only on the wave shape)."""
    fit = fit_speed_exponents(amplitudes=(0.08, 0.12, 0.18), frequencies_hz=(0.4, 0.8))
    assert fit["r2"] > 0.98
    assert 0.85 < fit["frequency_exponent"] < 1.15
    assert 1.8 < fit["amplitude_exponent"] < 3.5


def test_speed_grows_with_the_friction_anisotropy():
    """Liljebäck et al. (TAC 2011), averaged model: the propulsive force of lateral
    undulation is proportional to (c_n − c_t), the drag of the body sliding along itself
    to c_t, so at a fixed gait the speed grows with the normal/tangential friction ratio
    (and vanishes at 1, see the isotropic test). Fixed open-loop gait on open ground.
    Measured (A 0.15 rad, 0.5 Hz): 0.011, 0.053, 0.13 m/s at ratios 1.5, 3, 5."""
    ratios = (1.5, 3.0, 5.0)
    v = [open_ground_speed(0.15, 0.5, cycles=2, spec=SnakeSpec(friction_anisotropy=r)) for r in ratios]
    assert v[0] > 0.0
    # strictly monotone with a margin far above the run-to-run noise (runs are deterministic)
    assert all(b > 1.5 * a for a, b in zip(v, v[1:])), v


def test_pipe_walls_are_touched_and_forces_fall_with_clearance():
    rows = passage_table(clearances=(1.1, 1.4, 1.8), amplitudes=(0.5,), cycles=2)
    force = [r["mean_wall_force_n"] for r in rows if r["clearance"] is not None]
    strips = [r["mean_strip_load_n"] for r in rows if r["clearance"] is not None]
    assert force[0] > force[1] > force[2] > 0.1
    assert strips[0] > strips[2] > 0.0  # the pressure strips read the wall contact
    open_ground = [r for r in rows if r["clearance"] is None][0]
    assert open_ground["mean_wall_force_n"] == 0.0
    # the open-space gait that is fast on open ground stalls or backs up in the narrow pipe
    narrow = [r for r in rows if r["clearance"] == 1.1][0]
    assert open_ground["speed_m_s"] > 0.1
    assert narrow["speed_m_s"] < 0.1 * open_ground["speed_m_s"]


def _independent_energy_budget(duration_s: float = 3.0, clearance: float = 1.4, amplitude_rad: float = 0.3) -> dict:
    """Work and dissipation measured contact by contact, not from MuJoCo's generalised forces.

    Per physics step: the actuator power is joint torque × joint velocity (the servo's
    damping term included); each contact's force and torque (`mj_contactForce`, contact
    frame) are rotated to world and dotted with the relative velocity of the two bodies
    at the contact point (from `mj_jac`); the mechanical energy is ½ vᵀM v (`mj_mulM`)
    plus Σ m g z of the bodies. Velocities are the step's mean, as in
    `snakeop.experiments.validation.energy_balance`, whose gait this repeats.
    """
    sp = SnakeSpec()
    rig = Rig(build_scene(SceneParams(fixture="straight", clearance=clearance), sp), sensor_noise=False)
    m, d = rig.model, rig.data
    dt, nv = m.opt.timestep, m.nv
    jac1, jr1, jac2, jr2 = (np.zeros((3, nv)) for _ in range(4))
    f6, Mv = np.zeros(6), np.zeros(nv)
    contact_types = (mujoco.mjtConstraint.mjCNSTR_CONTACT_ELLIPTIC, mujoco.mjtConstraint.mjCNSTR_CONTACT_PYRAMIDAL)

    def mechanical_energy() -> float:
        mujoco.mj_mulM(m, d, Mv, d.qvel)
        return 0.5 * float(d.qvel @ Mv) - float(m.body_mass @ (d.xipos @ m.opt.gravity))

    omega = 2 * np.pi * sp.gait.frequency_hz
    idx = np.arange(sp.n_joints)
    dof = rig.joint_dadr
    mujoco.mj_forward(m, d)
    e0 = mechanical_energy()
    w_act = w_damp = d_contact = 0.0
    other_constraint_rows = 0
    for k in range(int(round(duration_s / dt))):
        t = k * dt
        d.ctrl[:] = min(1.0, t) * amplitude_rad * np.sin(omega * t + idx * sp.gait.phase_lag_rad)
        mujoco.mj_forward(m, d)
        v0, tau = d.qvel.copy(), d.actuator_force.copy()
        other_constraint_rows += int(np.sum(~np.isin(d.efc_type, contact_types)))
        contacts = []
        for i in range(d.ncon):
            c = d.contact[i]
            if c.efc_address < 0:  # excluded or inactive
                continue
            mujoco.mj_contactForce(m, d, i, f6)
            R = c.frame.reshape(3, 3)  # rows: normal (geom1 -> geom2), two tangents, in world
            mujoco.mj_jac(m, d, jac1, jr1, c.pos, m.geom_bodyid[c.geom1])
            mujoco.mj_jac(m, d, jac2, jr2, c.pos, m.geom_bodyid[c.geom2])
            # the force acts on geom2's body, its reaction on geom1's: power on the slip velocity
            contacts.append((R.T @ f6[:3], R.T @ f6[3:], jac2 - jac1, jr2 - jr1))
        mujoco.mj_step(m, d)
        v = 0.5 * (v0 + d.qvel)
        w_act += float(tau @ v[dof]) * dt
        w_damp += float(m.dof_damping[dof] @ v[dof] ** 2) * dt
        for F, T, Jp, Jr in contacts:
            d_contact -= (float(F @ (Jp @ v)) + float(T @ (Jr @ v))) * dt
    mujoco.mj_forward(m, d)
    return {"actuator_work_j": w_act, "contact_dissipation_j": d_contact, "joint_damping_j": w_damp,
            "delta_energy_j": mechanical_energy() - e0, "other_constraint_rows": other_constraint_rows}


def test_energy_balance_closes_with_independently_measured_dissipation():
    b = _independent_energy_budget(duration_s=3.0)
    # only contacts constrain this run (no joint limit or joint friction rows), so the
    # contacts and the joints' own damping are the only dissipation
    assert b["other_constraint_rows"] == 0
    dissipated = b["contact_dissipation_j"] + b["joint_damping_j"]
    assert b["actuator_work_j"] > 1.0
    assert dissipated > 0.5 * b["actuator_work_j"]  # friction eats most of the work in a pipe
    residual = b["actuator_work_j"] - (dissipated + b["delta_energy_j"])
    # measured: W 3.0716 J, D 3.0632 J, ΔE 0.0081 J, residual 2.3e-4 J (7.4e-5 of W); the
    # residual is the integrator's (mean-velocity quadrature of a position-dependent M and
    # implicit servo damping), so 5e-4 of W leaves ~7x margin while a missing or
    # mis-signed contact term (~1 J) cannot pass
    assert abs(residual) < 5e-4 * b["actuator_work_j"]
    # MuJoCo's own generalised-force account agrees with the contact-by-contact one
    eb = energy_balance(duration_s=3.0)
    assert eb["actuator_work_j"] == pytest.approx(b["actuator_work_j"], rel=1e-9)
    assert eb["dissipated_j"] == pytest.approx(dissipated, rel=1e-6)
    assert eb["relative_error"] < 5e-4


def test_energy_balance_rejects_an_unconverged_contact_solve():
    """The balance has teeth for the speed levers: capping MuJoCo's Newton solver at 3
    iterations (2x faster, docs/performance.md) leaves a residual of 7e-2 of the work,
    two orders above the 5e-4 the as-built physics must meet (7.4e-5)."""
    eb = energy_balance(duration_s=3.0, options={"iterations": 3})
    assert eb["relative_error"] > 1e-2


def test_halving_the_timestep_keeps_the_speed():
    v = open_ground_speed(0.3, 0.5, cycles=3)
    v_fine = open_ground_speed(0.3, 0.5, cycles=3, spec=SnakeSpec(physics_dt_s=0.0015625))
    assert v_fine == pytest.approx(v, rel=0.03)


def test_same_seed_same_trajectory_bit_for_bit():
    def run(seed):
        rig = Rig(build_scene(SceneParams(fixture="rubble", clearance=1.2, seed=5)), seed=seed)
        return run_traversal(rig, OpenLoopSerpenoid(), config=LoopConfig(time_limit_s=2.0), seed=seed).log

    a, b, c = run(1), run(1), run(2)
    for key in ("q", "obs_q", "obs_current", "obs_pressure", "head_xy"):
        assert np.array_equal(a[key], b[key]), key
    assert not np.array_equal(a["obs_current"], c["obs_current"])  # noise is seeded
