"""Fixed serpenoid gaits: the paper's fixed baseline, and a raw open-loop gait for experiments.

* `FixedSerpenoid` — the campaign baseline: the spec's open-space default gait (Eq. 1),
  never adapted, through the same supervisor and projection as every controller.
* `OpenLoopSerpenoid` — Eq. 1 sent straight to the servos (no supervisor, no
  projection), with any (A, f, φ): physics validation, gait sweeps, limit searches.
"""

from __future__ import annotations

import numpy as np

from snakeop.control.base import Command, Controller, Observation, SceneInfo
from snakeop.control.gait_controller import GaitController

__all__ = ["OpenLoopSerpenoid", "FixedSerpenoid"]


class OpenLoopSerpenoid(Controller):
    """q_i(t) = A sin(omega t + i phi), with the amplitude ramped in over ``ramp_s``.

    Args:
        amplitude_rad, frequency_hz, phase_lag_rad: override the spec's defaults
            (None keeps them): used for gait sweeps and the physical-limit search.
        ramp_s: amplitude ramp at the start, so the first command does not jump.
    """

    name = "open_loop"

    def __init__(self, *, amplitude_rad: float | None = None, frequency_hz: float | None = None,
                 phase_lag_rad: float | None = None, ramp_s: float = 1.0) -> None:
        self._over = (amplitude_rad, frequency_hz, phase_lag_rad)
        self.ramp_s = ramp_s

    def reset(self, info: SceneInfo, *, seed: int = 0) -> None:
        sp = info.spec
        g = sp.gait
        a, f, p = self._over
        self.spec = sp
        self.A = g.amplitude_rad if a is None else a
        self.omega = 2 * np.pi * (g.frequency_hz if f is None else f)
        self.phi = g.phase_lag_rad if p is None else p
        self._i = np.arange(sp.n_joints)
        self._k = np.full(sp.n_joints, sp.actuator.stiffness_nm_per_rad)
        self._c = np.full(sp.n_joints, sp.actuator.damping_nms_per_rad)
        self._t = 0.0

    def step(self, obs: Observation) -> Command:
        t = self._t
        ramp = min(1.0, t / self.ramp_s) if self.ramp_s > 0 else 1.0
        q = ramp * self.A * np.sin(self.omega * t + self._i * self.phi)
        self._t += self.spec.control_period_s
        return Command(q_target=q, stiffness=self._k, damping=self._c)


class FixedSerpenoid(GaitController):
    """The fixed serpenoid baseline: zero corrections, the shared safety pipeline."""

    name = "fixed"
