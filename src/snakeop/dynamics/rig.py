"""The simulated plant: a compiled scene with the robot's actuators, sensors and ground truth.

`Rig` owns one `mujoco.MjModel`/`MjData` pair built from a `Scene`. Each control tick:

1. `apply(command)`: the impedance servos get their target angles and gains (written
   into the model's actuator parameters, so the servo law tau = k (q* - q) - c qd acts
   at every physics substep), the torque limit follows the motor's temperature, the
   disturbances act, and ``spec.substeps`` physics steps run in one C call;
2. `observe()`: the sensor models turn the simulator state into an `Observation`
   (what a controller may read);
3. `truth()`: ground truth (pose, progress, transverse and longitudinal slip, floor
   and wall normal forces per link, energy), logged separately and never handed to a
   controller.

Sensor models: encoders are quantised (``encoder_bits``) with a slow per-joint drift;
velocity and current carry white noise; current follows the torque through
`MotorModel` (no-load current, heating); accelerometers are MuJoCo's site
accelerometers (link frame, including gravity) plus noise; pressure strips are MuJoCo
touch sensors over the strip's patch (normal contact force) plus a calibratable
offset, noise, and saturation at the maximum safe skin load.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any, Sequence

import mujoco
import numpy as np

from snakeop.core.contract import Command, Observation
from snakeop.dynamics.actuator import MotorModel
from snakeop.dynamics.disturbances import Disturbance
from snakeop.dynamics.scene import Scene


@dataclass
class RigState:
    """A snapshot of a `Rig` (see `Rig.get_state`); plain arrays and dicts, picklable."""

    physics: np.ndarray
    model_fields: dict[str, np.ndarray]
    rig: dict[str, Any]
    motor: dict[str, Any]
    disturbances: list[dict[str, Any]]

__all__ = ["Rig", "RigState"]


class Rig:
    """One simulated traversal rig.

    Args:
        scene: the built scene (its MJCF is compiled here).
        seed: seeds sensor noise, drift and offsets and the disturbances.
        disturbances: composable `Disturbance` objects.
        sensor_noise: False gives ideal sensors (quantisation and saturation stay).
    """

    def __init__(self, scene: Scene, *, seed: int = 0, disturbances: Sequence[Disturbance] = (),
                 sensor_noise: bool = True) -> None:
        self.scene = scene
        self.spec = scene.snake
        self.model = scene.compile()
        self.data = mujoco.MjData(self.model)
        self.disturbances = tuple(disturbances)
        self.sensor_noise = sensor_noise
        self.seed = int(seed)
        self.motor = MotorModel(self.spec.actuator, self.spec.n_joints)
        self.fault_state: dict = {}
        self._index()
        self.reset(seed=self.seed)

    # ---- set-up ------------------------------------------------------------------
    def _index(self) -> None:
        m, sp = self.model, self.spec
        jid = [m.joint(n).id for n in sp.joint_names]
        self.joint_ids = np.array(jid)
        self._jnt_range0 = m.jnt_range.copy()
        self.joint_qadr = m.jnt_qposadr[jid].copy()
        self.joint_dadr = m.jnt_dofadr[jid].copy()
        self.root_qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in ("root_x", "root_y", "root_z", "root_yaw")])
        self.link_body_ids = np.array([m.body(f"link{k}").id for k in range(sp.n_links)])
        self.link_geom_ids = np.array([m.geom(f"capsule{k}").id for k in range(sp.n_links)])
        self.geom_link = np.full(m.ngeom, -1, dtype=np.int64)
        self.geom_link[self.link_geom_ids] = np.arange(sp.n_links)
        self.geom_is_obstacle = (m.geom_priority > 0) & (m.geom_type != mujoco.mjtGeom.mjGEOM_PLANE)
        self.geom_is_floor = m.geom_type == mujoco.mjtGeom.mjGEOM_PLANE
        self.head_site = m.site("head_tip").id
        acc0 = m.sensor("acc0").id
        self.acc_slice = slice(m.sensor_adr[acc0], m.sensor_adr[acc0] + 3 * sp.n_links)
        if sp.strip_names:
            s0 = m.sensor(sp.strip_names[0]).id
            self.touch_slice = slice(m.sensor_adr[s0], m.sensor_adr[s0] + len(sp.strip_names))
        else:
            self.touch_slice = slice(0, 0)
        self.link_mass = m.body_mass[self.link_body_ids].copy()
        self._root_body = int(m.body_rootid[self.link_body_ids[0]])
        self._k = np.empty(sp.n_joints)
        self._c = np.empty(sp.n_joints)
        # Per-tick fast paths (docs/performance.md): contiguous index sets become slices,
        # and views into the model/data arrays written every tick are taken once (MjModel
        # and MjData build a fresh numpy view on every attribute access).
        self._qsl = _as_slice(self.joint_qadr)
        self._dsl = _as_slice(self.joint_dadr)
        self._bsl = _as_slice(self.link_body_ids)
        self._gain_k = m.actuator_gainprm[:, 0]
        self._bias_k = m.actuator_biasprm[:, 1]
        self._bias_c = m.actuator_biasprm[:, 2]
        self._frc_lo = m.actuator_forcerange[:, 0]
        self._frc_hi = m.actuator_forcerange[:, 1]
        self._quantum = 2 * math.pi / 2**sp.sensors.encoder_bits
        act = sp.actuator
        self._k_lo, self._k_hi = act.stiffness_range_nm_per_rad
        self._c_lo, self._c_hi = act.damping_range_nms_per_rad
        s = sp.sensors
        nj, nl, ns = sp.n_joints, sp.n_links, len(sp.strip_names)
        self._noise_scale = np.concatenate([np.full(nj, s.velocity_noise_rad_s), np.full(nj, s.current_noise_a),
                                            np.full(3 * nl, s.accel_noise_m_s2), np.full(ns, s.pressure_noise_n)])
        self._noise = np.empty_like(self._noise_scale)
        self._noise_accel_end = 2 * nj + 3 * nl
        self._p_safe = s.max_safe_skin_load_n
        self._head_body = int(self.link_body_ids[0])
        cls = np.where(self.geom_is_obstacle, 1, 0) | np.where(self.geom_is_floor, 2, 0)
        self._geom_class = None if cls[self.link_geom_ids].any() else cls

    def reset(self, *, seed: int | None = None) -> Observation:
        """Back to the initial state; re-seed noise, drift, offsets and disturbances."""
        if seed is not None:
            self.seed = int(seed)
        sp = self.spec
        self.rng = np.random.default_rng(self.seed)
        mujoco.mj_resetData(self.model, self.data)
        d = self.data
        self._ctrl = d.ctrl
        self._qpos, self._qvel, self._act_force = d.qpos, d.qvel, d.actuator_force
        self._sensordata = d.sensordata
        self.model.jnt_range[:] = self._jnt_range0
        self.motor.reset()
        self.motor.extra_heat_w[:] = 0.0
        self.fault_state.clear()
        self.t = 0.0
        self.n_ticks = 0
        s = sp.sensors
        self.enc_drift = self.rng.uniform(-1, 1, sp.n_joints) * s.encoder_drift_rad_per_s
        self.strip_offset = self.rng.uniform(0.5, 1.0, len(sp.strip_names)) * s.pressure_offset_n
        self.energy_j = 0.0
        act = sp.actuator
        self.set_gains(np.full(sp.n_joints, act.stiffness_nm_per_rad), np.full(sp.n_joints, act.damping_nms_per_rad))
        self.data.ctrl[:] = 0.0
        mujoco.mj_forward(self.model, self.data)
        self._last_cmd = np.zeros(sp.n_joints)
        return self.observe()

    # ---- actuation ---------------------------------------------------------------
    def set_gains(self, stiffness: np.ndarray, damping: np.ndarray) -> None:
        # minimum(maximum(.)) is np.clip's result (NaN included) without its Python wrapper
        np.minimum(np.maximum(stiffness, self._k_lo), self._k_hi, out=self._k)
        np.minimum(np.maximum(damping, self._c_lo), self._c_hi, out=self._c)
        self._gain_k[:] = self._k
        np.negative(self._k, out=self._bias_k)
        np.negative(self._c, out=self._bias_c)

    def apply(self, command: Command) -> None:
        """Send one command and advance the physics by one control period.

        The servo hardware enforces its own limits whatever it is sent: target angles
        are clipped to the joint range (NaN holds the last target), gains to their
        ranges, torque to the motor's current limit.
        """
        sp = self.spec
        nj = sp.n_joints
        lim = sp.joint_limit_rad
        q_t = np.array(command.q_target, dtype=float).reshape(nj)  # always a fresh copy
        all_finite = np.logical_and.reduce  # of np.isfinite: = .all(), without the method's wrapper
        if not all_finite(np.isfinite(q_t)):
            bad = ~np.isfinite(q_t)
            q_t[bad] = self._last_cmd[bad]
        np.minimum(np.maximum(q_t, -lim, out=q_t), lim, out=q_t)
        k = np.array(command.stiffness, dtype=float).reshape(nj)
        if not all_finite(np.isfinite(k)):
            k[~np.isfinite(k)] = sp.actuator.stiffness_nm_per_rad
        c = np.array(command.damping, dtype=float).reshape(nj)
        if not all_finite(np.isfinite(c)):
            c[~np.isfinite(c)] = sp.actuator.damping_nms_per_rad
        for dist in self.disturbances:
            dist.command(q_t, k, self, self.t)
        self.set_gains(k, c)
        motor = self.motor
        tl = motor.torque_limit_view()
        np.negative(tl, out=self._frc_lo)
        self._frc_hi[:] = tl
        self._ctrl[:] = q_t
        self._last_cmd = q_t
        if self.disturbances:
            self.data.xfrc_applied[:] = 0.0
            for dist in self.disturbances:
                dist.physics(self, self.t)
        mujoco.mj_step(self.model, self.data, nstep=sp.substeps)
        self.n_ticks += 1
        dt = sp.control_period_s
        self.t = self.n_ticks * dt
        # drive electrics and heating at the control rate
        power, i = motor.electrical_power(self._act_force, self._qvel[self._dsl])
        p_sum = float(np.add.reduce(power))  # = power.sum(), without the method's wrapper
        self.energy_j += p_sum * dt
        self._current = i
        self._elec_power = p_sum
        motor.advance(i, dt)

    @property
    def stiffness(self) -> np.ndarray:
        """The servo stiffness (N m/rad) in effect, after the hardware's clipping."""
        return self._k

    @property
    def damping(self) -> np.ndarray:
        """The servo damping (N m s/rad) in effect, after the hardware's clipping."""
        return self._c

    @property
    def commanded(self) -> np.ndarray:
        """The joint targets actually applied at the last tick (after the servo's clipping)."""
        return self._last_cmd

    # ---- sensing -----------------------------------------------------------------
    def observe(self) -> Observation:
        """The sensor streams at the current tick (never ground truth)."""
        sp = self.spec
        rng = self.rng
        q_true = self._qpos[self._qsl]
        qd_true = self._qvel[self._dsl]
        quantum = self._quantum
        q = np.multiply(self.enc_drift, self.t)
        q += q_true
        q /= quantum
        np.rint(q, out=q)  # = np.round(., 0): round half to even
        q *= quantum
        current = self.motor.current(self._act_force, qd_true)
        sd = self._sensordata
        accel = sd[self.acc_slice].reshape(sp.n_links, 3)
        pressure = np.add(sd[self.touch_slice], self.strip_offset)
        if self.sensor_noise:
            # One draw for the four channels: Generator.normal(0, s, n) is 0 + s * z with
            # z its standard normals, taken one after the other from the same stream.
            z = rng.standard_normal(out=self._noise)
            z *= self._noise_scale
            z += 0.0
            nj, na = sp.n_joints, self._noise_accel_end
            qd = np.add(qd_true, z[:nj])
            current += z[nj:2 * nj]
            accel = accel + z[2 * nj:na].reshape(accel.shape)
            pressure += z[na:]
        else:
            qd = qd_true.copy()
            accel = accel.copy()
        np.minimum(np.maximum(pressure, 0.0, out=pressure), self._p_safe, out=pressure)  # = np.clip, NaN included
        obs = Observation(t=self.t, q=q, qd=qd, current=current, accel=accel, pressure=pressure,
                          module_ok=np.ones(sp.n_links, dtype=bool))
        for dist in self.disturbances:
            dist.sensors(obs, sp, self.t, rng)
        return obs

    # ---- ground truth --------------------------------------------------------------
    def link_poses(self) -> np.ndarray:
        """(n_links, 3) world x, y of each link's front joint and its heading (rad)."""
        d, ids = self.data, self._bsl
        R = d.xmat[ids]
        out = np.empty((self.spec.n_links, 3))
        out[:, :2] = d.xpos[ids, :2]
        np.arctan2(R[:, 3], R[:, 0], out=out[:, 2])
        return out

    def _link_velocity(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World x, y velocity of every link centre (m/s) and the links' rotation matrices."""
        d, ids = self.data, self._bsl
        cv = d.cvel[ids]
        r = d.xipos[ids] - d.subtree_com[self._root_body]
        # planar: the angular velocity is about z only, so v = v0 + w_z e_z x r
        vx = cv[:, 3] - cv[:, 2] * r[:, 1]
        vy = cv[:, 4] + cv[:, 2] * r[:, 0]
        return vx, vy, d.xmat[ids]

    def slip_speed(self) -> np.ndarray:
        """Transverse floor slip speed of every link centre (m/s), ground truth."""
        vx, vy, R = self._link_velocity()
        return np.abs(vx * R[:, 1] + vy * R[:, 4])

    def long_slip_velocity(self) -> np.ndarray:
        """Signed longitudinal velocity of every link centre along its own axis (m/s), ground truth.

        v_long,k = v_k · x̂_k, with x̂_k the link's axis pointing towards the head (the link
        body's x axis: each link hangs behind its parent at −l along x). The robot travels
        head first, so along the body's own centreline positive is forward and **negative
        is backward**: the link slides tail-wards over its contacts.
        """
        vx, vy, R = self._link_velocity()
        return vx * R[:, 0] + vy * R[:, 3]

    def floor_forces(self) -> np.ndarray:
        """Normal force (N) on every link from the floor, ground truth."""
        return self._contact_normal(self.geom_is_floor)

    def wall_forces(self) -> np.ndarray:
        """Normal force (N) on every link from walls, supports and blocks, ground truth."""
        return self._contact_normal(self.geom_is_obstacle)

    def _contact_normal(self, other: np.ndarray) -> np.ndarray:
        """Summed normal force (N) per link over its contacts with geoms where ``other`` is True.

        The cone is elliptic (`snakeop.dynamics.scene`), so a contact's first constraint
        row (``efc_address``) is its normal force.
        """
        d, n = self.data, self.spec.n_links
        out = np.zeros(n)
        if d.ncon == 0:
            return out
        g = d.contact.geom
        adr = d.contact.efc_address
        l1, l2 = self.geom_link[g[:, 0]], self.geom_link[g[:, 1]]
        ob1, ob2 = other[g[:, 0]], other[g[:, 1]]
        link = np.where(l1 >= 0, l1, l2)
        sel = (link >= 0) & (ob1 | ob2) & (adr >= 0)
        if sel.any():
            # bincount adds in input order, as np.add.at does, at a fraction of its cost
            out += np.bincount(link[sel], weights=d.efc_force[adr[sel]], minlength=n)
        return out

    def _contact_normals(self) -> tuple[np.ndarray, np.ndarray]:
        """`wall_forces` and `floor_forces` from one pass over the contacts (the same sums).

        Each contact of a link with an obstacle (class 1) or the floor (class 2) goes to bin
        ``link + n_links * (class - 1)`` of one `np.bincount`, which adds every bin's
        weights in contact order, as the two separate sums do.
        """
        d, n = self.data, self.spec.n_links
        if d.ncon == 0:
            return np.zeros(n), np.zeros(n)
        if self._geom_class is None:  # a link geom is itself a floor or obstacle: the general path
            return self.wall_forces(), self.floor_forces()
        con = d.contact
        g = con.geom
        adr = con.efc_address
        L = self.geom_link[g]
        link = np.maximum(L[:, 0], L[:, 1])  # at most one of the pair is a link where it counts
        C = self._geom_class[g]
        code = C[:, 0] | C[:, 1]
        sel = (link >= 0) & (adr >= 0) & (code > 0)
        key = (code[sel] - 1) * n
        key += link[sel]
        both = np.bincount(key, weights=d.efc_force[adr[sel]], minlength=2 * n)
        return both[:n] + 0.0, both[n:] + 0.0  # = zeros(n) + sum, as the single-class path adds

    def truth(self) -> dict[str, np.ndarray | float]:
        """Ground truth at the current tick (for logs and referees only)."""
        d = self.data
        head = d.site_xpos[self.head_site, :2].copy()
        cl = self.scene.centreline
        s, lat, heading = cl.project_point(float(head[0]), float(head[1]))
        R0 = d.xmat[self._head_body]
        cur = getattr(self, "_current", None)
        vx, vy, R = self._link_velocity()
        wall, floor = self._contact_normals()
        return {
            "t": self.t,
            "head_xy": head,
            "head_s": float(s) - cl.s_start_head,
            "head_lat": float(lat),
            "head_heading_err": _wrap(math.atan2(R0[3], R0[0]) - heading),
            "q": self._qpos[self._qsl].copy(),
            "qd": self._qvel[self._dsl].copy(),
            "tau": self._act_force.copy(),
            "current": np.zeros(self.spec.n_joints) if cur is None else np.array(cur),
            "elec_power": getattr(self, "_elec_power", 0.0),
            "slip_speed": np.abs(vx * R[:, 1] + vy * R[:, 4]),  # = slip_speed()
            "long_slip": vx * R[:, 0] + vy * R[:, 3],  # = long_slip_velocity()
            "wall_force": wall,
            "floor_force": floor,
            "pressure": self._sensordata[self.touch_slice].copy(),
            "temp_c": np.array(self.motor.temp_c),  # a writeable copy
            "z": float(d.qpos[self.root_qadr[2]]),
        }

    @property
    def exit_distance_m(self) -> float:
        c = self.scene.centreline
        return c.s_exit - c.s_start_head


    # ---- state API ---------------------------------------------------------------
    _STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION  # physics, controls, applied forces, warm start

    def get_state(self) -> RigState:
        """Everything that determines the rig's future: restore it with `set_state`.

        MuJoCo's integration state (time, qpos, qvel, activations, controls, applied
        forces, the solver's warm start), the model fields the rig and disturbances
        change (servo gains, torque limits, joint ranges of jammed joints), the motor's
        thermal state, fault flags, sensor drift/offsets, the noise generator, the
        energy counter and every disturbance's own state.
        """
        m, d = self.model, self.data
        phys = np.empty(mujoco.mj_stateSize(m, self._STATE_SPEC))
        mujoco.mj_getState(m, d, phys, self._STATE_SPEC)
        return RigState(
            physics=phys,
            model_fields={"actuator_gainprm": m.actuator_gainprm.copy(), "actuator_biasprm": m.actuator_biasprm.copy(),
                          "actuator_forcerange": m.actuator_forcerange.copy(), "jnt_range": m.jnt_range.copy()},
            rig={"t": self.t, "n_ticks": self.n_ticks, "seed": self.seed, "energy_j": self.energy_j,
                 "last_cmd": self._last_cmd.copy(), "k": self._k.copy(), "c": self._c.copy(),
                 "enc_drift": self.enc_drift.copy(), "strip_offset": self.strip_offset.copy(),
                 "current": getattr(self, "_current", None), "elec_power": getattr(self, "_elec_power", 0.0),
                 "rng": self.rng.bit_generator.state, "fault_state": copy.deepcopy(self.fault_state)},
            motor=self.motor.get_state(),
            disturbances=[dist.get_state() for dist in self.disturbances],
        )

    def set_state(self, state: RigState) -> None:
        """Restore a `get_state` snapshot of this rig (same scene): the continuation is bit-identical."""
        m, d = self.model, self.data
        if state.physics.size != mujoco.mj_stateSize(m, self._STATE_SPEC):
            raise ValueError("state was taken from a rig of another model")
        for k, v in state.model_fields.items():
            getattr(m, k)[:] = v
        r = state.rig
        self.t, self.n_ticks, self.seed, self.energy_j = r["t"], r["n_ticks"], r["seed"], r["energy_j"]
        self._last_cmd = r["last_cmd"].copy()
        self._k[:], self._c[:] = r["k"], r["c"]
        self.enc_drift, self.strip_offset = r["enc_drift"].copy(), r["strip_offset"].copy()
        if r["current"] is not None:
            self._current = r["current"].copy()
        self._elec_power = r["elec_power"]
        self.rng.bit_generator.state = r["rng"]
        self.fault_state.clear()
        self.fault_state.update(copy.deepcopy(r["fault_state"]))
        self.motor.set_state(state.motor)
        for dist, st in zip(self.disturbances, state.disturbances):
            dist.set_state(st)
        mujoco.mj_setState(m, d, state.physics, self._STATE_SPEC)
        mujoco.mj_forward(m, d)  # derived quantities (sensors, contacts) for observe()/truth()
        # mj_forward leaves the warm start alone, but restore it again to be exact
        mujoco.mj_setState(m, d, state.physics, self._STATE_SPEC)


def _as_slice(idx: np.ndarray) -> slice | np.ndarray:
    """``idx`` as a slice when it is a contiguous ascending run (a view, no gather), else itself."""
    idx = np.asarray(idx)
    if idx.size and np.array_equal(idx, np.arange(idx[0], idx[0] + idx.size)):
        return slice(int(idx[0]), int(idx[0]) + idx.size)
    return idx


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi
