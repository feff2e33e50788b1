"""The robot's world: MuJoCo scenes (presets), the rig with sensors and disturbances,
Pinocchio and CasADi models, contact models. `SnakeSpec` lives in `snakeop.core`."""

from snakeop.core.spec import ActuatorSpec, GaitDefaults, SensorSpec, SnakeSpec, SpecError
from snakeop.dynamics.passage import WALL_KINDS, Arc, PassageParams, Straight, load_passage, save_passage
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import (
    CLEARANCE_LEVELS, FIXTURES, FRICTION_LEVELS, Centreline, Scene, SceneParams, build_scene, mjcf_hash,
)

__all__ = [
    "SnakeSpec", "ActuatorSpec", "SensorSpec", "GaitDefaults", "SpecError",
    "SceneParams", "Scene", "Centreline", "build_scene", "mjcf_hash",
    "FIXTURES", "CLEARANCE_LEVELS", "FRICTION_LEVELS", "Rig",
    "PassageParams", "Straight", "Arc", "WALL_KINDS", "load_passage", "save_passage",
]
