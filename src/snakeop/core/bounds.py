"""The one bounds object for gait corrections: every layer reads its limits from here.

The operator's output scaling (``bound · tanh``), Eq. 3's clipping in `CorrectedGait`,
the impedance map's Δk clip, the Gym environment's action scaling and the gait
pipeline all take a `CorrectionBounds`; nothing else defines ΔA/Δφ/Δk limits. Physical
limits (joint range, speed, torque, clearance) belong to `SnakeSpec` and the projection.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Mapping

from snakeop.core.config import known_kwargs
from snakeop.core.errors import check_nonnegative, check_positive

__all__ = ["CorrectionBounds", "OutputScaling"]


@dataclass(frozen=True)
class CorrectionBounds:
    """Largest corrections a policy may apply, and how fast the applied ones may move.

    Attributes:
        amp_rad: |ΔA_i| bound (rad).
        phase_rad: |Δφ_i| bound (rad); wide enough to shorten the body wave to the
            ~1.5 rad lags a tight pipe needs from the 0.6 rad open-space default.
        impedance: |Δk_i| bound (dimensionless; Δk = ±1 scales stiffness by e^{±α}).
        amp_rate_rad_s, phase_rate_rad_s: rate limits of the applied amplitude and
            per-joint phase offsets (phase continuity), rad/s.
        head_offset_rad: |b_0| bound of the travelling curvature offset the policy sets at
            the head (rad per joint; a bend of b per joint is a mean-axis curvature of about
            b / (l J0(alpha)), see `snakeop.serpenoid.steering`). The gait further clips each
            joint's travelling offset to the room its joint range leaves beside the wave.
        head_offset_rate_rad_s: |db_0/dt| limit of the head offset, and of each joint's
            travelling offset (rad/s).
    """

    amp_rad: float = 0.45
    phase_rad: float = 1.2
    impedance: float = 1.0
    amp_rate_rad_s: float = 0.5
    phase_rate_rad_s: float = 1.5
    head_offset_rad: float = 0.4
    head_offset_rate_rad_s: float = 0.5

    def __post_init__(self) -> None:
        for nm in ("amp_rad", "phase_rad", "impedance", "head_offset_rad"):
            check_nonnegative(f"bounds.{nm}", getattr(self, nm))
        for nm in ("amp_rate_rad_s", "phase_rate_rad_s", "head_offset_rate_rad_s"):
            check_positive(f"bounds.{nm}", getattr(self, nm))

    @property
    def magnitudes(self) -> tuple[float, float, float]:
        """(ΔA, Δφ, Δk) bounds, the order of every correction triple in snakeop."""
        return (float(self.amp_rad), float(self.phase_rad), float(self.impedance))

    def to_dict(self) -> dict[str, float]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "CorrectionBounds":
        return cls(**known_kwargs(cls, data))


class OutputScaling:
    """For a model config with ``max_delta_amplitude_rad``, ``max_delta_phase_rad`` and
    ``max_delta_impedance`` fields (and optionally ``steer`` with ``max_head_offset_rad``):
    its output scaling per output channel and as the bounds object.

    A steering model (``steer`` True) has a fourth output channel, the curvature offset
    field b(s) (rad per joint) whose head value is the travelling offset b_0
    (`snakeop.serpenoid.steering`); its scale is ``max_head_offset_rad``.
    """

    @property
    def steers(self) -> bool:
        """True when the model has the curvature-offset channel (a fourth output)."""
        return bool(getattr(self, "steer", False))

    @property
    def bounds(self) -> tuple[float, ...]:
        """(ΔA max rad, Δφ max rad, Δk max) and, for a steering model, b max (rad)."""
        b = (float(self.max_delta_amplitude_rad), float(self.max_delta_phase_rad),  # type: ignore[attr-defined]
             float(self.max_delta_impedance))  # type: ignore[attr-defined]
        return b + (float(self.max_head_offset_rad),) if self.steers else b  # type: ignore[attr-defined]

    @property
    def n_outputs(self) -> int:
        """Output channels: 3, or 4 with the curvature-offset channel."""
        return 4 if self.steers else 3

    def correction_bounds(self) -> CorrectionBounds:
        """The output scaling as the pipeline's bounds object (rate limits: the defaults)."""
        a, p, k = self.bounds[:3]
        if self.steers:
            return CorrectionBounds(amp_rad=a, phase_rad=p, impedance=k, head_offset_rad=self.bounds[3])
        return CorrectionBounds(amp_rad=a, phase_rad=p, impedance=k)
