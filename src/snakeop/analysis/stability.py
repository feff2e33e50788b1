"""Orbital stability of the closed-loop gait and the incremental gain of the bounded residual.

**Floquet multipliers (Poincaré map on the gait phase).** Every gait controller is
periodic in time with the gait period T = 2π/ω (80 Hz ticks, T = 2 s = 160 ticks at the
spec's defaults), so the stroboscopic map P: state(t0) -> state(t0 + T) is a Poincaré
map whose section is the gait phase. A periodic gait is a fixed point x* of P (a
*relative* fixed point when the motion drifts along a symmetry); its multipliers are
the eigenvalues of the Jacobian DP(x*), found here by central finite differences on
MuJoCo: from a point on the settled orbit, each reduced coordinate is perturbed by
±ε, the closed loop (plant, controller) runs one period, and the reduced state is
read back.

*Reduced coordinates* (configurable, see `parse_reduced`): the body's SHAPE (the
joint angles q_0..q_{n-1}) and VELOCITY (joint rates, and the head link's velocity in
its own body frame: forward, lateral, yaw rate) plus any of the pose coordinates
x (root_x, along the entry axis), y (root_y, lateral) and heading (root_yaw).
The vertical slide (z, z') is left out: the floor holds it in a stiff, strongly
damped contact, and it is carried along unperturbed like the controller's and the
motors' internal states.

*Neutral directions* are the coordinates along which the scene is symmetric; a
symmetry gives a multiplier of exactly 1 and must not be mistaken for marginal
stability:

* straight pipe: the axial translation x is neutral; the lateral offset y and the
  heading are NOT (the walls restore them), so ``reduced="auto"`` keeps
  ``y+heading+shape+velocity``;
* open ground (``SceneParams(walls=False)``): x, y and heading are all neutral, so
  ``"auto"`` keeps ``shape+velocity`` (velocities in the head's body frame make the
  reduced map invariant under planar rigid motions);
* other fixtures: nothing is neutral (and no periodic orbit need exist).

Including a neutral coordinate (e.g. ``reduced="x+y+heading+shape+velocity"``) is the
check: a symmetry does not feed back into the other coordinates, so DP is block
triangular, ``neutral_coupling`` (the largest |∂(non-neutral)/∂(neutral)|) is ~0 and
the neutral block's multipliers are ~1. ``max_abs_nonneutral`` is always the spectral
radius of the non-neutral block.

*Controller state.* The controller (gait phase accumulator, supervisor timers and
filters, previous command) is deep-copied together with the MuJoCo state
(``mj_getState``/``mj_setState``, mjSTATE_INTEGRATION, which includes the solver's
warm start) for every perturbed run, and is not itself perturbed. The multipliers are
those of the full closed loop when the controller's state is a function of time only
on and near the orbit (true for `OpenLoopSerpenoid`, and for `fixed_serpenoid` while its
supervisor and projection stay inactive: see ``supervisor_active_frac`` and
``projection_active_frac`` in the result). Sensor noise is off (``sensor_noise=False``);
encoder quantisation stays, which matters only where the controller uses q.

*Convergence.* ``orbit_residual`` = max |P(x*) - x*| over the non-neutral
coordinates. A converged orbit has it ~0; a large value means the settled motion is
not periodic, and the eigenvalues then describe the one-period linearisation of an
aperiodic trajectory (finite-time growth), not the stability of an orbit.

*Non-smoothness.* Contacts make P piecewise smooth; the default ε = (1e-5 rad or m,
1e-4 rad/s or m/s) is far above the solver's tolerance and small against contact
transitions, and the tests check that the multipliers barely move when ε changes 10x.

**Incremental gain of the bounded residual** (`incremental_gain_bound`): the Lipschitz
constant, per control tick, of the map from the correction field (ΔA(s), Δφ(s)) to the
projected joint command, as the product of the stages' Lipschitz constants computed
from the `CorrectedGait` formulas; `empirical_incremental_gain` measures it through the
real `CorrectedGait` + `CommandProjector`; `operator_lipschitz_estimate` estimates a
torch operator's local Lipschitz constant by power iteration on its Jacobian.
"""

from snakeop.analysis.floquet import (
    REDUCED_GROUPS, FloquetResult, RigPeriodMap, finite_difference_jacobian, floquet_from_jacobian,
    floquet_multipliers, parse_reduced,
)
from snakeop.analysis.gain import (
    EmpiricalGain, IncrementalGainBound, LipschitzEstimate, empirical_incremental_gain, incremental_gain_bound,
    operator_lipschitz_estimate,
)

__all__ = ["REDUCED_GROUPS", "parse_reduced", "finite_difference_jacobian", "floquet_from_jacobian", "RigPeriodMap",
           "FloquetResult", "floquet_multipliers", "IncrementalGainBound", "incremental_gain_bound", "EmpiricalGain",
           "empirical_incremental_gain", "LipschitzEstimate", "operator_lipschitz_estimate"]
