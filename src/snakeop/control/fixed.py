"""Fixed serpenoid gaits: the paper's fixed baseline, and a raw open-loop gait for experiments.

* `fixed_serpenoid` — the campaign baseline: the nominal gait (Eq. 1 and its constant
  stiffness; by default the shipped tuned gait, `snakeop.control.nominal`), never
  adapted, through the same supervisor and projection as every controller
  (`ZeroPolicy` in the `GaitPipeline`).
* `fixed_open_space` — the same with the spec's open-space default wave and stiffness:
  a reference row, so numbers measured against the old baseline stay readable.
* `OpenLoopSerpenoid` — Eq. 1 (`snakeop.serpenoid.joint_angles`) sent straight to the
  servos (no supervisor, no projection): physics validation, gait sweeps, limit searches.
"""

from __future__ import annotations

import numpy as np

from snakeop.control.nominal import open_space_nominal
from snakeop.control.pipeline import GaitPipeline, ZeroPolicy
from snakeop.core.contract import Command, Controller, Observation, SceneInfo
from snakeop.core.errors import SpecError, check_nonnegative
from snakeop.serpenoid import SerpenoidParams, joint_angles
from snakeop.serpenoid.gait_file import NominalGait

__all__ = ["OpenLoopSerpenoid", "fixed_open_space", "fixed_serpenoid"]


def fixed_serpenoid(spec=None, **kw) -> GaitPipeline:
    """The fixed baseline: zero corrections through the shared pipeline (``kw``: `GaitPipeline` options)."""
    kw.setdefault("name", "fixed")
    return GaitPipeline(ZeroPolicy(), **kw)


def fixed_open_space(spec=None, **kw) -> GaitPipeline:
    """The spec's open-space default wave, never adapted (a reference row; ``kw``: `GaitPipeline` options)."""
    if "nominal" in kw:
        raise SpecError("fixed_open_space runs the spec's open-space default gait: use 'fixed' with nominal= instead")
    kw.setdefault("name", "fixed_open_space")
    return GaitPipeline(ZeroPolicy(), nominal=open_space_nominal(spec), **kw)


class OpenLoopSerpenoid(Controller):
    """q_i(t) = ramp(t) · A sin(ω t + i φ) + b_i, at the gait's constant stiffness.

    Args:
        gait: the gait (None: the spec's open-space default); a `NominalGait` sets the
            stiffness (damping at the spec's damping ratio), else the spec's nominal gains.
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
        act = sp.actuator
        k = g.stiffness_nm_per_rad if isinstance(g, NominalGait) else act.stiffness_nm_per_rad
        c = float(np.clip(act.damping_nms_per_rad * np.sqrt(k / act.stiffness_nm_per_rad),
                          *act.damping_range_nms_per_rad))
        self._k = np.full(sp.n_joints, k)
        self._c = np.full(sp.n_joints, c)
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
