"""The robot and its world: `SnakeSpec`, MuJoCo scenes and rig, disturbances, models."""

from snakeop.dynamics.scene import (
    CLEARANCE_LEVELS, FIXTURES, FRICTION_LEVELS, Centreline, Scene, SceneParams, build_scene, mjcf_hash,
)
from snakeop.dynamics.spec import ActuatorSpec, GaitDefaults, SensorSpec, SnakeSpec, SpecError

__all__ = [
    "SnakeSpec", "ActuatorSpec", "SensorSpec", "GaitDefaults", "SpecError",
    "SceneParams", "Scene", "Centreline", "build_scene", "mjcf_hash",
    "FIXTURES", "CLEARANCE_LEVELS", "FRICTION_LEVELS", "Rig",
]


def __getattr__(name):  # the rig imports the control interface; load it on first use
    if name == "Rig":
        from snakeop.dynamics.rig import Rig

        return Rig
    raise AttributeError(name)
