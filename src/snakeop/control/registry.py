"""Controllers by name: one explicit table of import paths and declared privileges.

Campaigns, the CLI, the demo and the conformance tests build controllers only through
this table. Each entry names a factory ``f(spec, **kwargs) -> Controller`` by import
path and declares whether the controller is *privileged* (sees the scene geometry:
a reference, never a competitor). Nothing registers itself on import; an entry whose
module or factory is missing fails loudly with its name, and a built controller whose
``privileged`` flag contradicts the table is refused.

Every factory's ``nominal=`` defaults to the shipped tuned gait
(`snakeop.control.nominal.shipped_nominal`, through `GaitPipeline`); only
``fixed_open_space`` runs the spec's open-space default.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass

from snakeop.core.contract import Controller
from snakeop.core.errors import SpecError
from snakeop.core.spec import SnakeSpec

__all__ = ["ControllerEntry", "REGISTRY", "CONTROLLERS", "controller_entry", "is_privileged", "make_controller"]


@dataclass(frozen=True)
class ControllerEntry:
    """One registry row: ``target`` is ``"module:factory"``; ``privileged`` is declared here.

    ``own_gait``: the controller runs a fixed gait of its own (a reference row) and takes
    no ``nominal=``; campaigns do not hand it theirs.
    """

    name: str
    target: str
    privileged: bool
    summary: str
    own_gait: bool = False


_ROWS = (
    ControllerEntry("fixed", "snakeop.control.fixed:fixed_serpenoid", False,
                    "the tuned nominal serpenoid and stiffness, never adapted (the fixed baseline)"),
    ControllerEntry("fixed_open_space", "snakeop.control.fixed:fixed_open_space", False,
                    "the spec's open-space default wave, never adapted (a reference row)", own_gait=True),
    ControllerEntry("impedance", "snakeop.control.impedance_baseline:impedance_adaptive", False,
                    "impedance-only adaptation of amplitude and stiffness"),
    ControllerEntry("steering", "snakeop.control.steering:steering", False,
                    "the turning channel's baseline: head pressure imbalance sets a travelling bend"),
    ControllerEntry("gano", "snakeop.operator.policies:gano", False, "the neural operator (width 48)"),
    ControllerEntry("gano_w24", "snakeop.operator.policies:gano_w24", False, "the neural operator (width 24)"),
    ControllerEntry("gano_w64", "snakeop.operator.policies:gano_w64", False, "the neural operator (width 64)"),
    ControllerEntry("gano_rwr", "snakeop.operator.policies:gano_rwr", False,
                    "the operator (w48) fine-tuned on Eq. 4's return in closed loop (RWR)"),
    ControllerEntry("gano_median", "snakeop.operator.policies:gano_median", False,
                    "the operator (w48) trained on the labels' conditional median (L1 imitation)"),
    ControllerEntry("gano_boundary", "snakeop.operator.policies:gano_boundary", False,
                    "the operator (w48) after a fourth DAgger round at the regime boundary (κ 1.3-1.5)"),
    ControllerEntry("recurrent_boundary", "snakeop.operator.policies:recurrent_boundary", False,
                    "the recurrent baseline trained on gano_boundary's data, same budget"),
    ControllerEntry("gano_boundary2", "snakeop.operator.policies:gano_boundary2", False,
                    "the operator (w48) after a fifth DAgger round at the regime boundary, gano_boundary driving"),
    ControllerEntry("recurrent_boundary2", "snakeop.operator.policies:recurrent_boundary2", False,
                    "the recurrent baseline trained on gano_boundary2's data, same budget"),
    ControllerEntry("gano_regimes", "snakeop.operator.policies:gano_regimes", False,
                    "the operator (w48) with a two-regime head that commits to one, gano_boundary2's data and budget"),
    ControllerEntry("recurrent_regimes", "snakeop.operator.policies:recurrent_regimes", False,
                    "the recurrent baseline with the same two-regime head, data and budget"),
    ControllerEntry("gano_scale", "snakeop.operator.policies:gano_scale", False,
                    "the operator (w48) on gano_boundary2's five rounds plus the 1 220-scene labels at scale"),
    ControllerEntry("recurrent_scale", "snakeop.operator.policies:recurrent_scale", False,
                    "the recurrent baseline on the same data (the labels at scale), same budget"),
    ControllerEntry("gano_envelope", "snakeop.operator.policies:gano_envelope", False,
                    "gano_scale's data and budget, its amplitude output the width-keeping ΔW (envelope coordinates)"),
    ControllerEntry("recurrent_envelope", "snakeop.operator.policies:recurrent_envelope", False,
                    "the recurrent baseline in the same envelope coordinates, data and budget"),
    ControllerEntry("gano_scale_dagger", "snakeop.operator.policies:gano_scale_dagger", False,
                    "the operator (w48) after a sixth DAgger round at κ 1.3-1.5 with gano_scale driving"),
    ControllerEntry("recurrent_scale_dagger", "snakeop.operator.policies:recurrent_scale_dagger", False,
                    "the recurrent baseline on gano_scale_dagger's data, same budget"),
    ControllerEntry("gano_ocp", "snakeop.operator.policies:gano_ocp", False,
                    "the operator (w48) on 200 scenes of two-stage labels: the CasADi OCP proposes, MuJoCo chooses"),
    ControllerEntry("recurrent_ocp", "snakeop.operator.policies:recurrent_ocp", False,
                    "the recurrent baseline on gano_ocp's data, same split, seed and budget"),
    ControllerEntry("gano_ocp_kappa", "snakeop.operator.policies:gano_ocp_kappa", False,
                    "gano_ocp's data and budget with the clearance head: κ̂ from the body field, read by the "
                    "correction head, trained on every window's scene clearance"),
    ControllerEntry("gano_ocp_kappa_width", "snakeop.operator.width:gano_ocp_kappa_width", False,
                    "gano_ocp_kappa with its wave's width bounded by the learned clearance estimator"),
    ControllerEntry("gano_ocp_steer", "snakeop.operator.policies:gano_ocp_steer", False,
                    "gano_ocp's corrections with the learned curvature channel b(s): steering DAgger from gano_ocp "
                    "with driver noise on the expert's round (DART)"),
    ControllerEntry("recurrent_ocp_steer", "snakeop.operator.policies:recurrent_ocp_steer", False,
                    "the recurrent baseline with the curvature channel from recurrent_ocp, on gano_ocp_steer's data"),
    ControllerEntry("gano_ocp_turns", "snakeop.operator.policies:gano_ocp_turns", False,
                    "gano_ocp_steer's steering DAgger continued by a round of right turns and S-bends (round 3)"),
    ControllerEntry("recurrent_ocp_turns", "snakeop.operator.policies:recurrent_ocp_turns", False,
                    "the recurrent baseline of the same run, rounds and budget (round 3)"),
    ControllerEntry("gano_ocp_turns_kappa_width", "snakeop.operator.width:gano_ocp_turns_kappa_width", False,
                    "gano_ocp_turns continued on the same rounds with gano_ocp_kappa's corrections and the clearance "
                    "head, its wave's width bounded by the learned clearance estimator"),
    ControllerEntry("gano_ocp_steer_width", "snakeop.operator.width:gano_ocp_steer_width", False,
                    "gano_ocp_steer with its wave's width bounded by the learned clearance estimator"),
    ControllerEntry("recurrent_ocp_steer_width", "snakeop.operator.width:recurrent_ocp_steer_width", False,
                    "recurrent_ocp_steer with the same clearance estimator bounding its wave's width"),
    ControllerEntry("gano_width", "snakeop.operator.width:gano_width", False,
                    "gano_scale with its wave's width bounded by the learned clearance estimator"),
    ControllerEntry("recurrent_width", "snakeop.operator.width:recurrent_width", False,
                    "recurrent_scale with the same clearance estimator bounding its wave's width"),
    ControllerEntry("gano_width_oracle", "snakeop.operator.width:gano_width_oracle", True,
                    "gano_scale with its wave's width bounded by the scene's true width (reference)"),
    ControllerEntry("recurrent_width_oracle", "snakeop.operator.width:recurrent_width_oracle", True,
                    "recurrent_scale with its wave's width bounded by the scene's true width (reference)"),
    ControllerEntry("gano_no_pressure", "snakeop.operator.policies:gano_no_pressure", False,
                    "GANO retrained without the pressure channels (the paper's ablation)"),
    ControllerEntry("gano_no_current", "snakeop.operator.policies:gano_no_current", False,
                    "GANO retrained without the current channel"),
    ControllerEntry("gano_no_inertial", "snakeop.operator.policies:gano_no_inertial", False,
                    "GANO retrained without the accelerometer channels"),
    ControllerEntry("gano_angles_only", "snakeop.operator.policies:gano_angles_only", False,
                    "GANO retrained on joint angles (curvature and its rate) only"),
    ControllerEntry("gano_masked_no_pressure", "snakeop.operator.policies:gano_masked_no_pressure", False,
                    "GANO (w48) with its pressure channels masked at run time (robustness row)"),
    ControllerEntry("gano_masked_no_current", "snakeop.operator.policies:gano_masked_no_current", False,
                    "GANO (w48) with its current channel masked at run time (robustness row)"),
    ControllerEntry("gano_masked_no_inertial", "snakeop.operator.policies:gano_masked_no_inertial", False,
                    "GANO (w48) with its accelerometer channels masked at run time (robustness row)"),
    ControllerEntry("gano_masked_angles_only", "snakeop.operator.policies:gano_masked_angles_only", False,
                    "GANO (w48) seeing only joint angles at run time (robustness row)"),
    ControllerEntry("recurrent", "snakeop.operator.policies:recurrent", False,
                    "the recurrent-policy baseline (GRU over the flattened fields)"),
    ControllerEntry("gano_steer", "snakeop.operator.policies:gano_steer", False,
                    "the operator (w48) with the learned curvature channel b(s): steering DAgger from gano_boundary"),
    ControllerEntry("gano_steer_dart", "snakeop.operator.policies:gano_steer_dart", False,
                    "the operator (w48) with the curvature channel alone on the nominal wave: steering DAgger "
                    "with driver noise on the expert's round (DART)"),
    ControllerEntry("gano_steer_bend", "snakeop.operator.policies:gano_steer_bend", False,
                    "gano_steer_dart refined on on-policy bend-teacher labels (bend gain, ΔA, Δφ, Δk scored in MuJoCo)"),
    ControllerEntry("recurrent_steer", "snakeop.operator.policies:recurrent_steer", False,
                    "the recurrent baseline with the curvature channel, trained on gano_steer's data, same budget"),
    ControllerEntry("recurrent_steer_dart", "snakeop.operator.policies:recurrent_steer_dart", False,
                    "the recurrent baseline with the curvature channel, trained on gano_steer_dart's data, same budget"),
    ControllerEntry("recurrent_steer_bend", "snakeop.operator.policies:recurrent_steer_bend", False,
                    "recurrent_steer_dart refined on gano_steer_bend's data, same budget"),
    ControllerEntry("gano_steer_width", "snakeop.operator.width:gano_steer_width", False,
                    "gano_steer_dart with its wave's width bounded by the learned clearance estimator"),
    ControllerEntry("recurrent_steer_width", "snakeop.operator.width:recurrent_steer_width", False,
                    "recurrent_steer_dart with the same clearance estimator bounding its wave's width"),
    ControllerEntry("gano_rule_steering", "snakeop.operator.policies:gano_rule_steering", False,
                    "gano_boundary's corrections with the steering baseline's b_0 rule (ablation of the learned channel)"),
    ControllerEntry("steering_privileged", "snakeop.experiments.steer_dagger:steering_privileged", True,
                    "the nominal wave with b_0 from the true centreline curvature at the head (reference)"),
    ControllerEntry("gano_steering_privileged", "snakeop.experiments.steer_dagger:gano_steering_privileged", True,
                    "gano_boundary's corrections with the privileged centreline b_0: the steering DAgger expert (reference)"),
    ControllerEntry("mpc_privileged", "snakeop.mpc_baselines.mpc:mpc_privileged", True,
                    "MPC re-planning from the plant state and the scene geometry (reference)"),
    ControllerEntry("mpc_proprio", "snakeop.mpc_baselines.mpc:mpc_proprio", False,
                    "MPC on a proprioceptive passage-width estimate"),
)

REGISTRY: dict[str, ControllerEntry] = {r.name: r for r in _ROWS}


def CONTROLLERS() -> list[str]:  # noqa: N802 - reads like a constant
    """Every registered controller name, sorted."""
    return sorted(REGISTRY)


def controller_entry(name: str) -> ControllerEntry:
    try:
        return REGISTRY[name]
    except KeyError:
        raise SpecError(f"unknown controller {name!r}: valid controllers are {', '.join(CONTROLLERS())}") from None


def is_privileged(name: str) -> bool:
    """The declared privilege of a registered controller (reports label references by this)."""
    return controller_entry(name).privileged


def make_controller(name: str, spec: SnakeSpec | None = None, **kw) -> Controller:
    """Build a registered controller; ``kw`` go to its factory (e.g. ``nominal``, ``checkpoint``)."""
    entry = controller_entry(name)
    if entry.own_gait and "nominal" in kw:
        raise SpecError(f"controller {name!r} runs its own fixed gait and takes no nominal=")
    mod_name, _, attr = entry.target.partition(":")
    try:
        factory = getattr(importlib.import_module(mod_name), attr)
    except (ImportError, AttributeError) as exc:
        raise RuntimeError(f"controller {name!r}: registry entry {entry.target} is broken ({exc})") from exc
    ctrl = factory(spec or SnakeSpec(), **kw)
    if bool(getattr(ctrl, "privileged", False)) != entry.privileged:
        raise RuntimeError(f"controller {name!r} declares privileged={ctrl.privileged} but the registry says "
                           f"{entry.privileged}")
    ctrl.name = name
    return ctrl
