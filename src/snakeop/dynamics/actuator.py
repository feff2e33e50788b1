"""The joint drive's electrical and thermal model (vectorised over joints).

A geared DC motor: joint torque tau = G * eta * Kt(T) * (i - i0 * sgn(qd)). Heating
follows a first-order thermal model, dT/dt = (P_cu * R_th - (T - T_amb)) / tau_th, with
copper loss P_cu = i^2 R(T); it raises the winding resistance R(T) = R0 (1 + a_R dT)
and lowers the torque constant Kt(T) = Kt0 (1 - a_K dT), so the torque available at
the drive's current limit falls as the motor warms.
"""

from __future__ import annotations

import numpy as np

from snakeop.core.spec import ActuatorSpec

__all__ = ["MotorModel"]

_SIGN_SMOOTH_RAD_S = 0.05  # qd scale over which the no-load current changes sign


class MotorModel:
    """Current, copper loss and winding temperature of every joint motor."""

    def __init__(self, act: ActuatorSpec, n_joints: int) -> None:
        self.act = act
        self.n = n_joints
        self.extra_heat_w = np.zeros(n_joints)
        self.reset()

    def reset(self) -> None:
        self.temp_c = np.full(self.n, self.act.ambient_temp_c)

    @property
    def delta_t(self) -> np.ndarray:
        return self.temp_c - self.act.ambient_temp_c

    def resistance_ohm(self) -> np.ndarray:
        return self.act.winding_resistance_ohm * (1.0 + self.act.resistance_tempco_per_k * self.delta_t)

    def torque_per_amp(self) -> np.ndarray:
        """Joint torque per motor ampere, derated by temperature (N m / A)."""
        a = self.act
        kt = a.torque_constant_nm_per_a * np.maximum(0.2, 1.0 - a.torque_constant_tempco_per_k * self.delta_t)
        return a.gear_ratio * a.efficiency * kt

    def current(self, tau: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Motor current (A, signed) that produces joint torque ``tau`` at speed ``qd``."""
        i0 = self.act.no_load_current_a * np.tanh(qd / _SIGN_SMOOTH_RAD_S)
        return tau / self.torque_per_amp() + i0

    def torque_limit(self) -> np.ndarray:
        """Torque available at the drive's current limit (peak current at ambient)."""
        i_lim = self.act.peak_current_a - self.act.no_load_current_a
        return np.minimum(self.act.peak_torque_nm, self.torque_per_amp() * i_lim)

    def electrical_power(self, tau: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Copper loss and positive mechanical power per joint (W), and the current."""
        i = self.current(tau, qd)
        copper = i * i * self.resistance_ohm()
        return copper + np.maximum(tau * qd, 0.0), i

    def advance(self, current: np.ndarray, dt: float) -> None:
        """Integrate the winding temperature over ``dt`` seconds (exact for constant loss)."""
        a = self.act
        p = current * current * self.resistance_ohm() + self.extra_heat_w
        t_inf = a.ambient_temp_c + p * a.thermal_resistance_k_per_w
        decay = np.exp(-dt / a.thermal_time_constant_s)
        self.temp_c = t_inf + (self.temp_c - t_inf) * decay
