"""The serpenoid gait: Eq. 1, the corrected gait of Eq. 3, offsets, impedance and gait design.

Public API (modules are split one concept each and re-exported here):

* `gait`: `SerpenoidParams`, `joint_angles` (Eq. 1), `body_curve`, `envelope_width`,
  `mean_axis_angle`, `waves_on_body`, `heading_amplitude`, `envelope_keeping_amplitude`
  (`EnvelopeKeeper` with the reference lag fixed), `phase_from_lag` / `lag_from_phase` (Eq. 3's
  phase corrections from a local phase-lag field and back), `WidthFit` (the amplitude whose wave fits a width),
  `axial_projection_factor`, `no_slip_speed`.
* `corrected`: `CorrectedGait` (Eq. 3 with a phase accumulator), `SaturationLimits`,
  `sat`, `sat_derivative`, `sample_field`, `FieldSampler`, `OffsetAdapter(Config)`,
  `joint_imbalance`.
* `impedance`: `ImpedanceMap`, `ImpedanceConfig`, `joint_inertia_kgm2`.
* `task`: `TaskCommand`, `WaveFamily`, `choose_nominal_gait`.
* `steering`: `TravellingOffset` (the follow-the-leader delay line of turning),
  `gait_speed_m_s`, `bend_radius_m`, `offset_for_radius`, `OPEN_GROUND_SLIP_FACTOR`.
"""

from snakeop.serpenoid.corrected import (
    CorrectedGait,
    FieldSampler,
    OffsetAdapter,
    OffsetAdapterConfig,
    SaturationLimits,
    joint_imbalance,
    sample_field,
    sat,
    sat_derivative,
)
from snakeop.serpenoid.gait import (
    BESSEL_J0_FIRST_ZERO,
    EnvelopeKeeper,
    WidthFit,
    SerpenoidParams,
    axial_projection_factor,
    body_curve,
    envelope_keeping_amplitude,
    lag_from_phase,
    phase_from_lag,
    envelope_width,
    heading_amplitude,
    joint_angles,
    mean_axis_angle,
    no_slip_speed,
    waves_on_body,
)
from snakeop.serpenoid.impedance import ImpedanceConfig, ImpedanceMap, joint_inertia_kgm2
from snakeop.serpenoid.steering import (
    OPEN_GROUND_SLIP_FACTOR,
    TravellingOffset,
    bend_radius_m,
    gait_speed_m_s,
    offset_for_radius,
)
from snakeop.serpenoid.task import DESIGN_HEADING_AMPLITUDE_RAD, TaskCommand, WaveFamily, choose_nominal_gait

__all__ = [
    "BESSEL_J0_FIRST_ZERO",
    "DESIGN_HEADING_AMPLITUDE_RAD",
    "EnvelopeKeeper",
    "WidthFit",
    "OPEN_GROUND_SLIP_FACTOR",
    "TravellingOffset",
    "bend_radius_m",
    "gait_speed_m_s",
    "offset_for_radius",
    "CorrectedGait",
    "FieldSampler",
    "ImpedanceConfig",
    "ImpedanceMap",
    "OffsetAdapter",
    "OffsetAdapterConfig",
    "SaturationLimits",
    "SerpenoidParams",
    "TaskCommand",
    "WaveFamily",
    "axial_projection_factor",
    "body_curve",
    "envelope_keeping_amplitude",
    "lag_from_phase",
    "phase_from_lag",
    "choose_nominal_gait",
    "envelope_width",
    "heading_amplitude",
    "joint_angles",
    "joint_imbalance",
    "joint_inertia_kgm2",
    "mean_axis_angle",
    "no_slip_speed",
    "sample_field",
    "sat",
    "sat_derivative",
    "waves_on_body",
]
