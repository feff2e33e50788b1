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

Tuning (`snakeop.control.tuning`, ``python -m snakeop.control.tuning``): a grid of
3 × 2 × 2 = 12 (g_k, g_a, L0) configurations on 6 validation scenes (seeds 10 001+,
never in a campaign design), 72 traversals of ≤ 25 s. The defaults below are the best
(g_k = 2, g_a = 0.8, L0 = 0.2: mean progress +1.8 cm, vs −6.8 cm for the worst); no
configuration reached the exit of any validation scene — without a phase change the
body wave stays too long for the passages.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from snakeop.control.base import Observation, SceneInfo
from snakeop.control.gait_controller import GaitController

__all__ = ["ImpedanceGains", "ImpedanceAdaptive"]


@dataclass(frozen=True)
class ImpedanceGains:
    """Admittance gains of the impedance-only baseline (dimensionless, ``tau_s`` in s)."""

    g_k: float = 2.0
    g_a: float = 0.8
    load_threshold: float = 0.2
    tau_s: float = 0.4

    def __post_init__(self) -> None:
        for nm in ("g_k", "g_a", "load_threshold", "tau_s"):
            v = getattr(self, nm)
            if not np.isfinite(v) or v < 0 or (nm == "tau_s" and v == 0):
                raise ValueError(f"{nm}={v!r} must be a non-negative finite number (tau_s > 0)")


class ImpedanceAdaptive(GaitController):
    name = "impedance"

    def __init__(self, *, gains: ImpedanceGains = ImpedanceGains(), **kw) -> None:
        super().__init__(**kw)
        self.gains_cfg = gains

    def reset_policy(self, info: SceneInfo, *, seed: int) -> None:
        sp = info.spec
        n = sp.n_joints
        self._dk = np.zeros(n)
        self._da = np.zeros(n)
        self._i_cont = sp.actuator.continuous_torque_nm / sp.actuator.torque_per_amp_nm
        # strip -> joint map: a strip loads the joints at both ends of its link
        W = np.zeros((n, len(sp.strip_names)))
        for col, name in enumerate(sp.strip_names):
            link = int(name[5:].split("_")[0])
            for j in (link - 1, link):
                if 0 <= j < n:
                    W[j, col] = 1.0
        self._strip_to_joint = W
        self._alpha = min(1.0, sp.control_period_s / self.gains_cfg.tau_s)

    def policy(self, obs: Observation):
        g = self.gains_cfg
        cur = np.abs(np.nan_to_num(np.asarray(obs.current, dtype=float), nan=0.0, posinf=0.0, neginf=0.0))
        pres = np.nan_to_num(np.asarray(obs.pressure, dtype=float), nan=0.0, posinf=0.0, neginf=0.0)
        p_j = (self._strip_to_joint @ np.clip(pres, 0.0, self._p_max)) / self._p_max
        load = np.maximum(np.clip(cur, 0.0, 1e6) / self._i_cont, p_j).clip(0.0, 5.0)
        load = np.convolve(load, [0.25, 0.5, 0.25], mode="same")
        excess = np.maximum(load - g.load_threshold, 0.0)
        A = self.spec.gait.amplitude_rad
        a = self._alpha
        self._dk += a * (-g.g_k * excess - self._dk)
        self._da += a * (-g.g_a * A * excess - self._da)
        return self._da, self._zeros, self._dk
