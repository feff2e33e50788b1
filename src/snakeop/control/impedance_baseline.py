"""Impedance-only adaptive baseline: compliance and amplitude in the gait's shape space.

In the spirit of shape-based compliant control (an admittance in the serpenoid's shape
parameters rather than in joint space): each joint's load

    L_j = max(|i_j| / i_cont, p_j / p_max)         (normalised current, nearby strip load)

drives first-order admittance laws, per joint, with a time constant ``tau_s``:

    dk_j/dt  = (-g_k * max(L_j - L0, 0) - dk_j) / tau_s      (lower local stiffness)
    dA_j/dt  = (-g_a * A * max(L_j - L0, 0) - dA_j) / tau_s   (lower local amplitude)

so the body yields where it is loaded and recovers where it is free. It never changes
the phase lag (that is what separates it from the operator). Spatial smoothing along
the body (a 3-tap kernel) keeps neighbouring joints consistent. Missing (NaN)
channels count as unloaded.

Tuning (`snakeop.experiments.tuning.tune_impedance_baseline`, ``python -m
snakeop.experiments.tuning``): a grid of 3 × 2 × 2 = 12 (g_k, g_a, L0) configurations on
6 validation scenes (seeds 10 001+, never in a campaign design), 72 traversals of ≤ 25 s,
around the nominal the baseline corrects — the shipped tuned gait
(`snakeop.control.nominal`, A 0.28 rad, φ −1.51 rad, 0.97 Hz, k0 25 N m/rad). The
defaults below are the best by the stated rank (success rate, then mean progress):
g_k = 0, g_a = 0.4, L0 = 0.4, success 3/6, mean progress +0.347 m. Every configuration
passed the same 3 of 6 scenes and the grid spans only +0.341 to +0.347 m, so the gains
are practically indistinguishable at this budget; with k0 at the top of the servo range
the stiffness law can only soften, and the search found no gain from it. (Around the
spec's open-space wave the same grid picked g_k = 2, g_a = 0.8, L0 = 0.2, +1.8 cm, no
scene passed.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from snakeop.control.pipeline import GaitPipeline
from snakeop.core.config import ConfigMixin
from snakeop.core.contract import Corrections, Observation, SceneInfo
from snakeop.core.errors import check_nonnegative, check_positive

__all__ = ["ImpedanceGains", "ImpedancePolicy", "impedance_adaptive"]


@dataclass(frozen=True)
class ImpedanceGains(ConfigMixin):
    """Admittance gains of the impedance-only baseline (dimensionless, ``tau_s`` in s)."""

    g_k: float = 0.0
    g_a: float = 0.4
    load_threshold: float = 0.4
    tau_s: float = 0.4

    def __post_init__(self) -> None:
        for nm in ("g_k", "g_a", "load_threshold"):
            check_nonnegative(nm, getattr(self, nm))
        check_positive("tau_s", self.tau_s)


class ImpedancePolicy:
    """The admittance laws above, as a policy for the shared `GaitPipeline`."""

    name = "impedance"
    privileged = False

    def __init__(self, gains: ImpedanceGains = ImpedanceGains()) -> None:
        self.gains = gains

    def reset(self, info: SceneInfo, *, seed: int = 0) -> None:
        sp = info.spec
        n = sp.n_joints
        self._zeros = np.zeros(n)
        self._dk = np.zeros(n)
        self._da = np.zeros(n)
        self._amp = info.nominal.amplitude_rad if info.nominal is not None else sp.gait.amplitude_rad
        self._i_cont = sp.actuator.continuous_torque_nm / sp.actuator.torque_per_amp_nm
        self._p_max = sp.sensors.max_safe_skin_load_n
        self._strip_to_joint = sp.strip_to_joint_matrix()
        self._alpha = min(1.0, sp.control_period_s / self.gains.tau_s)

    def __call__(self, obs: Observation) -> Corrections:
        g = self.gains
        cur = np.abs(np.nan_to_num(obs.current, nan=0.0, posinf=0.0, neginf=0.0))
        pres = np.nan_to_num(obs.pressure, nan=0.0, posinf=0.0, neginf=0.0)
        p_j = (self._strip_to_joint @ np.clip(pres, 0.0, self._p_max)) / self._p_max
        load = np.maximum(np.clip(cur, 0.0, 1e6) / self._i_cont, p_j).clip(0.0, 5.0)
        load = np.convolve(load, [0.25, 0.5, 0.25], mode="same")
        excess = np.maximum(load - g.load_threshold, 0.0)
        a = self._alpha
        self._dk += a * (-g.g_k * excess - self._dk)
        self._da += a * (-g.g_a * self._amp * excess - self._da)
        return Corrections(self._da.copy(), self._zeros, self._dk.copy())

    def get_state(self) -> dict:
        return {"dk": self._dk.copy(), "da": self._da.copy()}

    def set_state(self, state: dict) -> None:
        self._dk, self._da = state["dk"].copy(), state["da"].copy()


def impedance_adaptive(spec=None, *, gains: ImpedanceGains = ImpedanceGains(), **kw) -> GaitPipeline:
    """The impedance-only baseline behind the shared pipeline (``kw``: `GaitPipeline` options)."""
    kw.setdefault("name", "impedance")
    return GaitPipeline(ImpedancePolicy(gains), **kw)
