"""MPC baselines: CasADi teacher and MPC controllers, and the OSQP command projection."""

from .projection import (
    CommandProjector,
    ProjectionConfig,
    ProjectionResult,
    box_bounds,
    lateral_offsets,
)

__all__ = ["CommandProjector", "ProjectionConfig", "ProjectionResult", "box_bounds", "lateral_offsets"]
