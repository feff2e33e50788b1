"""The joint drive's electrical and thermal model (vectorised over joints).

A geared DC motor: joint torque tau = G * eta * Kt(T) * (i - i0 * sgn(qd)). Heating
follows a first-order thermal model, dT/dt = (P_cu * R_th - (T - T_amb)) / tau_th, with
copper loss P_cu = i^2 R(T); it raises the winding resistance R(T) = R0 (1 + a_R dT)
and lowers the torque constant Kt(T) = Kt0 (1 - a_K dT), so the torque available at
the drive's current limit falls as the motor warms.
"""

from __future__ import annotations

import numpy as np

from snakeop.core.state import Snapshot
from snakeop.core.spec import ActuatorSpec

__all__ = ["MotorModel"]

_SIGN_SMOOTH_RAD_S = 0.05  # qd scale over which the no-load current changes sign


class MotorModel(Snapshot):
    """Current, copper loss and winding temperature of every joint motor.

    The temperature-dependent quantities (winding resistance, torque per ampere, the
    torque limit) are computed once per temperature, when ``temp_c`` is replaced (by
    `advance`, `reset`, or a restored state), not on every call: ``temp_c`` is read-only
    and always replaced, never written in place.
    """

    def __init__(self, act: ActuatorSpec, n_joints: int) -> None:
        self.act = act
        self.n = n_joints
        self.extra_heat_w = np.zeros(n_joints)
        # constants of the per-tick arithmetic, in the order the formulas evaluate them
        self._gain = act.gear_ratio * act.efficiency
        self._i_lim = act.peak_current_a - act.no_load_current_a
        self._decay: dict[float, float] = {}
        self._buf = np.empty((4, n_joints))  # scratch of the per-tick arithmetic
        self.reset()

    def reset(self) -> None:
        self.temp_c = np.full(self.n, self.act.ambient_temp_c)
        self.temp_c.flags.writeable = False

    def _at_temp(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(resistance, torque per amp, torque limit) at the current ``temp_c`` (cached per temperature)."""
        if self.__dict__.get("_cache_temp") is not self.temp_c:
            a = self.act
            dt = self.temp_c - a.ambient_temp_c
            r = a.winding_resistance_ohm * (1.0 + a.resistance_tempco_per_k * dt)
            kt = a.torque_constant_nm_per_a * np.maximum(0.2, 1.0 - a.torque_constant_tempco_per_k * dt)
            tpa = self._gain * kt
            lim = np.minimum(a.peak_torque_nm, tpa * self._i_lim)
            self._cache = (r, tpa, lim)
            self._cache_temp = self.temp_c
        return self._cache

    @property
    def delta_t(self) -> np.ndarray:
        return self.temp_c - self.act.ambient_temp_c

    def resistance_ohm(self) -> np.ndarray:
        return self._at_temp()[0].copy()

    def torque_per_amp(self) -> np.ndarray:
        """Joint torque per motor ampere, derated by temperature (N m / A)."""
        return self._at_temp()[1].copy()

    def current(self, tau: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Motor current (A, signed) that produces joint torque ``tau`` at speed ``qd``."""
        i0 = np.tanh(np.divide(qd, _SIGN_SMOOTH_RAD_S, out=self._buf[0]), out=self._buf[0])
        i0 *= self.act.no_load_current_a  # scalar * array = array * scalar, bit for bit
        i = np.divide(tau, self._at_temp()[1])
        i += i0
        return i

    def torque_limit(self) -> np.ndarray:
        """Torque available at the drive's current limit (peak current at ambient)."""
        return self._at_temp()[2].copy()

    def torque_limit_view(self) -> np.ndarray:
        """`torque_limit` without the copy (read it, do not write it): the rig's per-tick path."""
        return self._at_temp()[2]

    def electrical_power(self, tau: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Copper loss and positive mechanical power per joint (W), and the current."""
        i = self.current(tau, qd)
        copper = np.multiply(i, i, out=self._buf[1])
        copper *= self._at_temp()[0]
        mech = np.multiply(tau, qd, out=self._buf[2])
        np.maximum(mech, 0.0, out=mech)
        return np.add(copper, mech), i

    def advance(self, current: np.ndarray, dt: float) -> None:
        """Integrate the winding temperature over ``dt`` seconds (exact for constant loss)."""
        a = self.act
        p = np.multiply(current, current, out=self._buf[1])
        p *= self._at_temp()[0]
        p += self.extra_heat_w
        p *= a.thermal_resistance_k_per_w
        t_inf = np.add(a.ambient_temp_c, p, out=self._buf[2])
        decay = self._decay.get(dt)
        if decay is None:
            decay = self._decay[dt] = np.exp(-dt / a.thermal_time_constant_s)
        x = np.subtract(self.temp_c, t_inf, out=self._buf[3])
        x *= decay
        temp = np.add(t_inf, x)
        temp.flags.writeable = False
        self.temp_c = temp
