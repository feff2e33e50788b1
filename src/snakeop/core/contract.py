"""The plant↔controller contract: the one interface every controller and policy implements.

This module is the bottom layer with `snakeop.core.spec` and `snakeop.core.bounds`:
the rig, the controllers, the Gym environment and the analysis all import it, and it
imports nothing of snakeop above the core.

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
from typing import Any, Protocol, runtime_checkable

import numpy as np

from snakeop.core.spec import SnakeSpec

__all__ = ["Observation", "Command", "SceneInfo", "Controller", "Corrections", "Policy"]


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
        privileged: scene geometry, only for controllers that declare ``privileged``
            (else None).
        nominal: the nominal gait (`snakeop.serpenoid.SerpenoidParams`) every
            correction is around; filled by the gait pipeline (None: the spec's default).
    """

    spec: SnakeSpec
    forward_speed_m_s: float = 0.05
    privileged: Any = None
    nominal: Any = None


@dataclass
class Corrections:
    """What a policy decides each tick: (ΔA, Δφ, Δk) per joint, before bounds and supervision.

    Attributes:
        amp, phase, impedance: (n_joints,) arrays; NaN entries count as 0.
        width_estimate_m: a passage-width estimate for the projection's clearance rows
            (None: the policy does not know it, the usual case).
        envelope_width_m: a passage width the wave must fit (m): the pipeline caps each
            joint's amplitude at the largest whose wave is no wider at its corrected lag
            (`snakeop.serpenoid.WidthFit`). None (or non-finite): no cap.
        head_offset_rad: b_0, the curvature offset (rad per joint) the policy sets at the
            head; the pipeline propagates it down the body as the body advances
            (`snakeop.serpenoid.steering.TravellingOffset`). None: no steering (straight).
        timing: seconds spent in the policy's parts this tick (e.g. ``field``, ``inference``).
    """

    amp: np.ndarray
    phase: np.ndarray
    impedance: np.ndarray
    width_estimate_m: float | None = None
    envelope_width_m: float | None = None
    head_offset_rad: float | None = None
    timing: dict[str, float] = field(default_factory=dict)


@runtime_checkable
class Policy(Protocol):
    """Observation -> `Corrections`. Wrapped by `snakeop.control.GaitPipeline`.

    A policy never reaches into the pipeline: it sees the sanitised observation only.
    ``privileged`` declares whether it needs `SceneInfo.privileged` (the scene).
    """

    name: str
    privileged: bool

    def reset(self, info: SceneInfo, *, seed: int = 0) -> None: ...

    def __call__(self, obs: Observation) -> Corrections: ...


class Controller(abc.ABC):
    """Observation in, command out, at the spec's control rate.

    ``privileged`` is declared by the controller (never inferred from its name): the
    loop hands the scene geometry in `SceneInfo.privileged` only when it is True, and
    reports label such controllers as references.
    """

    name: str = "controller"
    privileged: bool = False

    @abc.abstractmethod
    def reset(self, info: SceneInfo, *, seed: int = 0) -> None:
        """Start a new traversal."""

    @abc.abstractmethod
    def step(self, obs: Observation) -> Command:
        """One control tick. Must return finite commands within the spec's bounds."""

    def timing(self) -> dict[str, float]:
        """Seconds spent in this tick's parts (field update, inference, projection)."""
        return {}

    def get_state(self) -> Any:
        """Everything that determines the controller's future commands (for rewinding)."""
        raise NotImplementedError(f"{type(self).__name__} has no state API")

    def set_state(self, state: Any) -> None:
        """Restore a state returned by `get_state`."""
        raise NotImplementedError(f"{type(self).__name__} has no state API")
