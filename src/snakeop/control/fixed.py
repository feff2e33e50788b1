"""Fixed serpenoid gaits: the paper's fixed baseline, and a raw open-loop gait for experiments.

* `fixed_serpenoid` — the campaign baseline: the nominal gait (Eq. 1), never adapted,
  through the same supervisor and projection as every controller (`ZeroPolicy` in
  the `GaitPipeline`).
* `OpenLoopSerpenoid` — Eq. 1 (`snakeop.serpenoid.joint_angles`) sent straight to the
  servos (no supervisor, no projection): physics validation, gait sweeps, limit searches.
"""

from __future__ import annotations

import numpy as np

from snakeop.control.pipeline import GaitPipeline, ZeroPolicy
from snakeop.core.contract import Command, Controller, Observation, SceneInfo
from snakeop.core.errors import check_nonnegative
from snakeop.serpenoid import SerpenoidParams, joint_angles

__all__ = ["OpenLoopSerpenoid", "fixed_serpenoid"]


def fixed_serpenoid(spec=None, **kw) -> GaitPipeline:
    """The fixed baseline: zero corrections through the shared pipeline (``kw``: `GaitPipeline` options)."""
    kw.setdefault("name", "fixed")
    return GaitPipeline(ZeroPolicy(), **kw)


class OpenLoopSerpenoid(Controller):
    """q_i(t) = ramp(t) · A sin(ω t + i φ) + b_i, at the spec's nominal servo gains.

    Args:
        gait: the gait (None: the spec's open-space default).
        amplitude_rad, frequency_hz, phase_lag_rad: override one field of ``gait``
            (None keeps it): gait sweeps and the physical-limit search.
        ramp_s: amplitude ramp at the start, so the first command does not jump.
    """

    name = "open_loop"

    def __init__(self, *, gait: SerpenoidParams | None = None, amplitude_rad: float | None = None,
                 frequency_hz: float | None = None, phase_lag_rad: float | None = None, ramp_s: float = 1.0) -> None:
        self._gait = gait
        self._over = (amplitude_rad, frequency_hz, phase_lag_rad)
        self.ramp_s = check_nonnegative("ramp_s", ramp_s)

    def reset(self, info: SceneInfo, *, seed: int = 0) -> None:
        sp = info.spec
        g = self._gait or SerpenoidParams.from_spec(sp)
        a, f, p = self._over
        self.params = SerpenoidParams(amplitude_rad=g.amplitude_rad if a is None else a,
                                      omega_rad_s=g.omega_rad_s if f is None else 2 * np.pi * f,
                                      phase_lag_rad=g.phase_lag_rad if p is None else p,
                                      offsets_rad=g.offsets_rad)
        self.spec = sp
        self._b = self.params.offsets(sp.n_joints)
        self._k = np.full(sp.n_joints, sp.actuator.stiffness_nm_per_rad)
        self._c = np.full(sp.n_joints, sp.actuator.damping_nms_per_rad)
        self._t = 0.0

    def step(self, obs: Observation) -> Command:
        t = self._t
        ramp = min(1.0, t / self.ramp_s) if self.ramp_s > 0 else 1.0
        q = ramp * (joint_angles(self.params, t, self.spec.n_joints) - self._b) + self._b
        self._t += self.spec.control_period_s
        return Command(q_target=q, stiffness=self._k, damping=self._c)

    def get_state(self) -> dict:
        return {"t": self._t}

    def set_state(self, state: dict) -> None:
        self._t = state["t"]
