"""The impedance channel: a dimensionless correction dk in [-1, 1] -> servo stiffness and damping.

    stiffness_i = clip(k0 * exp(alpha * dk_i) * scale_i,  stiffness_range)
    damping_i   = clip(2 zeta sqrt(stiffness_i * J),      damping_range)

k0 is the spec's nominal stiffness, ``scale`` an optional multiplier (the safety
supervisor's ``stiffness_scale``). J is the joint inertia the servo drives, taken as the
motor's reflected armature plus one distal link rotating about the joint axis
(``m (3 r^2 + l^2) / 12 + m (l / 2)^2``): the local mode the servo's own gains set,
not the whole tail chain. The target damping ratio zeta defaults to the spec's nominal
one, c0 / (2 sqrt(k0 J)), so dk = 0 gives exactly the spec's nominal gains.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

try:  # np.clip's own ufunc, without the Python dispatch around it (the same result, bit for bit)
    from numpy._core.umath import clip as _clip
except ImportError:  # numpy < 2
    from numpy.core.umath import clip as _clip

from snakeop.core.bounds import CorrectionBounds
from snakeop.core.errors import check_range
from snakeop.core.spec import SnakeSpec

__all__ = ["joint_inertia_kgm2", "ImpedanceConfig", "ImpedanceMap"]


def joint_inertia_kgm2(spec: SnakeSpec) -> float:
    """Armature plus one link about the joint axis at its end (kg m^2)."""
    m, r, ell = spec.link_mass_kg, spec.radius_m, spec.link_length_m
    return spec.actuator.joint_armature_kgm2 + m * (3.0 * r * r + ell * ell) / 12.0 + m * (0.5 * ell) ** 2


@dataclass(frozen=True)
class ImpedanceConfig:
    """Settings of the dk -> gains map.

    Attributes:
        alpha: log-stiffness gain per unit dk (dimensionless), in (0, 10]; with the
            default 1.0, dk = +-1 multiplies the stiffness by e^{+-1} (then clipped).
        damping_ratio: target zeta in (0, 5]; None = the spec's nominal ratio.
    """

    alpha: float = 1.0
    damping_ratio: float | None = None

    def __post_init__(self) -> None:
        if not (isinstance(self.alpha, (int, float)) and math.isfinite(self.alpha) and 0.0 < self.alpha <= 10.0):
            raise ValueError(f"alpha={self.alpha!r} is outside its valid range (0, 10]")
        z = self.damping_ratio
        if z is not None and not (isinstance(z, (int, float)) and math.isfinite(z) and 0.0 < z <= 5.0):
            raise ValueError(f"damping_ratio={z!r} is outside its valid range (0, 5]")


class ImpedanceMap:
    """Maps impedance corrections to bounded servo gains (vectorised, allocation-light).

    Args:
        spec: the robot (nominal gains, their ranges, link and armature inertia).
        config: settings.
        bounds: the correction bounds (|dk| limit).
        nominal_stiffness_nm_per_rad: the k0 the corrections are around (a nominal gait's
            constant stiffness; None: the spec's). Damping keeps the spec's damping ratio.
    """

    def __init__(self, spec: SnakeSpec, config: ImpedanceConfig = ImpedanceConfig(), *,
                 bounds: CorrectionBounds | None = None, nominal_stiffness_nm_per_rad: float | None = None) -> None:
        act = spec.actuator
        # |dk| bound: the one bounds object's impedance limit (1 by default)
        self.max_delta_k = float((CorrectionBounds() if bounds is None else bounds).impedance)
        self.spec = spec
        self.config = config
        self.k0 = act.stiffness_nm_per_rad
        self.c0 = act.damping_nms_per_rad
        self.k_range = tuple(float(x) for x in act.stiffness_range_nm_per_rad)
        self.c_range = tuple(float(x) for x in act.damping_range_nms_per_rad)
        self.inertia_kgm2 = joint_inertia_kgm2(spec)
        nominal = self.c0 / (2.0 * math.sqrt(self.k0 * self.inertia_kgm2))
        self.damping_ratio = nominal if config.damping_ratio is None else float(config.damping_ratio)
        if nominal_stiffness_nm_per_rad is not None:  # the ratio above stays the spec's
            self.k0 = check_range("nominal_stiffness_nm_per_rad", nominal_stiffness_nm_per_rad, *self.k_range)
        self._two_zeta_sqrt_j = 2.0 * self.damping_ratio * math.sqrt(self.inertia_kgm2)

    def gains(self, delta_k: np.ndarray | float, stiffness_scale: np.ndarray | float | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
        """Stiffness (N m/rad) and damping (N m s/rad) for the corrections.

        Args:
            delta_k: dk per joint, any shape (normally (n_joints,)); clipped to [-1, 1];
                NaN = 0 (nominal), +-inf = +-1.
            stiffness_scale: optional multiplier, broadcast against delta_k, clipped to
                [0, 1e3]; NaN/inf = 1.

        Returns:
            (stiffness, damping), float arrays of delta_k's shape, always finite and within
            the spec's ranges.
        """
        dk = np.asarray(delta_k, dtype=float)
        if dk.ndim == 0:  # a scalar: the plain formulas (the in-place ones below need arrays)
            dk = np.clip(np.where(np.isnan(dk), 0.0, dk), -self.max_delta_k, self.max_delta_k)
            k = self.k0 * np.exp(self.config.alpha * dk)
            if stiffness_scale is not None:
                sc = np.asarray(stiffness_scale, dtype=float)
                k = k * np.clip(np.where(np.isfinite(sc), sc, 1.0), 0.0, 1e3)
            k = np.clip(k, *self.k_range)
            return k, np.clip(self._two_zeta_sqrt_j * np.sqrt(k), *self.c_range)
        dk = np.where(np.isnan(dk), 0.0, dk)
        _clip(dk, -self.max_delta_k, self.max_delta_k, out=dk)
        dk *= self.config.alpha
        k = np.exp(dk, out=dk)
        k *= self.k0
        if stiffness_scale is not None:
            sc = np.asarray(stiffness_scale, dtype=float)
            sc = np.where(np.isfinite(sc), sc, 1.0)
            k = k * _clip(sc, 0.0, 1e3, out=sc)
        lo, hi = self.k_range
        _clip(k, lo, hi, out=k)
        c = np.sqrt(k)
        c *= self._two_zeta_sqrt_j
        _clip(c, *self.c_range, out=c)
        return k, c

    def damping_ratio_of(self, stiffness: np.ndarray, damping: np.ndarray) -> np.ndarray:
        """zeta = c / (2 sqrt(k J)) of given gains (dimensionless)."""
        return np.asarray(damping) / (2.0 * np.sqrt(np.asarray(stiffness) * self.inertia_kgm2))
