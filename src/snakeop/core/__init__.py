"""The bottom layer: the robot spec, the plant↔controller contract, the one bounds object,
the user-error type, validated configs and provenance. Imports nothing else of snakeop."""

from snakeop.core.bounds import CorrectionBounds
from snakeop.core.contract import Command, Controller, Corrections, Observation, Policy, SceneInfo
from snakeop.core.errors import SpecError
from snakeop.core.provenance import code_version, package_versions
from snakeop.core.spec import ActuatorSpec, GaitDefaults, SensorSpec, SnakeSpec

__all__ = ["CorrectionBounds", "Command", "Controller", "Corrections", "Observation", "Policy", "SceneInfo",
           "SpecError", "code_version", "package_versions", "SnakeSpec", "ActuatorSpec", "GaitDefaults",
           "SensorSpec"]
