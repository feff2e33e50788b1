"""The one controller interface every controller in snakeop implements.

Data flow each 12.5 ms control tick::

    Rig.observe() -> Observation -> Controller.step(obs) -> Command -> Rig.apply(command)

An `Observation` holds only what the robot senses (proprioception) plus the low-rate
task command; ground truth (pose, contact forces, slip, passage geometry) never
reaches a controller. The privileged MPC reference is the one exception and gets the
geometry through `SceneInfo.privileged`, which the loop fills only for it.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from snakeop.dynamics.spec import SnakeSpec

__all__ = ["Observation", "Command", "SceneInfo", "Controller"]


@dataclass
class Observation:
    """Proprioceptive sensor streams at one control tick (raw, uncalibrated units).

    Any channel may contain NaN (dropout) or garbage (spikes): controllers must cope.

    Attributes:
        t: controller time (s).
        q: encoder angles (n_joints,) rad, quantised, with drift.
        qd: encoder velocities (n_joints,) rad/s.
        current: motor currents (n_joints,) A (signed, includes no-load current).
        accel: link accelerometers (n_links, 3) m/s^2 in each link frame (includes gravity).
        pressure: pressure strips (n_strips,) N, ordered as ``SnakeSpec.strip_names``.
        module_ok: (n_links,) bool, False for a module reported dead/disabled.
    """

    t: float
    q: np.ndarray
    qd: np.ndarray
    current: np.ndarray
    accel: np.ndarray
    pressure: np.ndarray
    module_ok: np.ndarray


@dataclass
class Command:
    """Joint command for the impedance servos (all arrays (n_joints,)).

    The servo applies tau = stiffness * (q_target - q) - damping * qd, clipped to
    the actuator's torque limit.
    """

    q_target: np.ndarray
    stiffness: np.ndarray
    damping: np.ndarray
    info: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class SceneInfo:
    """What a controller is told at reset: the robot, the task, never the passage.

    Attributes:
        spec: the robot.
        forward_speed_m_s: the low-rate task command (desired forward speed).
        privileged: scene geometry, only for the privileged MPC reference (else None).
    """

    spec: SnakeSpec
    forward_speed_m_s: float = 0.05
    privileged: Any = None


class Controller(abc.ABC):
    """Observation in, command out, at the spec's control rate."""

    name: str = "controller"

    @abc.abstractmethod
    def reset(self, info: SceneInfo, *, seed: int = 0) -> None:
        """Start a new traversal."""

    @abc.abstractmethod
    def step(self, obs: Observation) -> Command:
        """One control tick. Must return finite commands within the spec's bounds."""

    def timing(self) -> dict[str, float]:
        """Seconds spent in this tick's parts (field update, inference, projection)."""
        return {}
