"""Seeded, composable disturbances: sensor faults, actuator heating, impulses, module faults.

A disturbance is a frozen dataclass with up to three hooks, all optional:

* ``physics(rig, t)``: before the physics substeps of a tick, may write
  ``rig.data.xfrc_applied`` (impulses, pushes) or actuator settings;
* ``sensors(obs, spec, t, rng)``: edits the sensor arrays of an `Observation` in place
  (noise, dropout, spikes, drift, dead sensors);
* ``command(cmd_arrays, rig, t)``: edits the joint command (locked joints).

Randomness comes from the rig's seeded generator, so a disturbance list plus a seed
reproduces a trial bit for bit. Disturbances are plain data (``to_dict``/``from_dict``)
so campaigns can store them beside each result.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from snakeop.core.config import known_kwargs
from snakeop.core.spec import SpecError
from snakeop.core.state import Snapshot

if TYPE_CHECKING:  # pragma: no cover
    from snakeop.core.contract import Observation
    from snakeop.dynamics.rig import Rig
    from snakeop.core.spec import SnakeSpec

__all__ = [
    "Disturbance",
    "SensorNoise",
    "ChannelDropout",
    "Spikes",
    "BiasDrift",
    "ActuatorHeating",
    "YawImpulse",
    "LoadPush",
    "DisabledModule",
    "disturbance_from_dict",
    "CHANNELS",
]

CHANNELS = ("q", "qd", "current", "accel", "pressure")


def _chk_channel(ch: str) -> None:
    if ch not in CHANNELS:
        raise SpecError(f"unknown sensor channel {ch!r}: valid channels are {', '.join(CHANNELS)}")


def _chk(name: str, v: float, lo: float, hi: float) -> None:
    if not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
        raise SpecError(f"{name}={v!r} is outside its valid range [{lo}, {hi}]")


@dataclass(frozen=True)
class Disturbance(Snapshot):
    kind: ClassVar[str] = "base"
    start_s: float = 0.0
    end_s: float = math.inf

    def active(self, t: float) -> bool:
        return self.start_s <= t < self.end_s

    def physics(self, rig: "Rig", t: float) -> None:  # noqa: D401 - hook
        return None

    def sensors(self, obs: "Observation", spec: "SnakeSpec", t: float, rng: np.random.Generator) -> None:
        return None

    def command(self, q_target: np.ndarray, stiffness: np.ndarray, rig: "Rig", t: float) -> None:
        return None

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["kind"] = self.kind
        if math.isinf(d.get("end_s", 0.0)):
            d["end_s"] = None
        return d


@dataclass(frozen=True)
class SensorNoise(Disturbance):
    """Extra white noise on every channel, as a multiple of the spec's noise levels."""

    kind: ClassVar[str] = "sensor_noise"
    scale: float = 3.0

    def __post_init__(self) -> None:
        _chk("scale", self.scale, 0.0, 100.0)

    def sensors(self, obs, spec, t, rng):
        if not self.active(t):
            return
        s = spec.sensors
        obs.q += rng.normal(0, self.scale * 2 * math.pi / 2**s.encoder_bits, obs.q.shape)
        obs.qd += rng.normal(0, self.scale * s.velocity_noise_rad_s, obs.qd.shape)
        obs.current += rng.normal(0, self.scale * s.current_noise_a, obs.current.shape)
        obs.accel += rng.normal(0, self.scale * s.accel_noise_m_s2, obs.accel.shape)
        obs.pressure += rng.normal(0, self.scale * s.pressure_noise_n, obs.pressure.shape)


@dataclass(frozen=True)
class ChannelDropout(Disturbance):
    """Samples of a channel lost (set to zero or NaN) with probability ``prob`` per tick."""

    kind: ClassVar[str] = "dropout"
    channel: str = "pressure"
    prob: float = 0.2
    mode: str = "nan"

    def __post_init__(self) -> None:
        _chk_channel(self.channel)
        _chk("prob", self.prob, 0.0, 1.0)
        if self.mode not in ("nan", "zero"):
            raise SpecError(f"mode={self.mode!r} must be 'nan' or 'zero'")

    def sensors(self, obs, spec, t, rng):
        if not self.active(t):
            return
        arr = getattr(obs, self.channel)
        lost = rng.random(arr.shape) < self.prob
        arr[lost] = np.nan if self.mode == "nan" else 0.0


@dataclass(frozen=True)
class Spikes(Disturbance):
    """Single-sample spikes of ``magnitude`` (channel units) at ``rate_hz`` per element."""

    kind: ClassVar[str] = "spikes"
    channel: str = "pressure"
    rate_hz: float = 0.5
    magnitude: float = 50.0

    def __post_init__(self) -> None:
        _chk_channel(self.channel)
        _chk("rate_hz", self.rate_hz, 0.0, 80.0)
        _chk("magnitude", abs(self.magnitude), 0.0, 1e9)

    def sensors(self, obs, spec, t, rng):
        if not self.active(t):
            return
        arr = getattr(obs, self.channel)
        hit = rng.random(arr.shape) < self.rate_hz / spec.control_hz
        arr[hit] += self.magnitude * rng.choice((-1.0, 1.0), size=int(hit.sum()))


@dataclass(frozen=True)
class BiasDrift(Disturbance):
    """A bias growing linearly in time (channel units per second) on one channel."""

    kind: ClassVar[str] = "bias_drift"
    channel: str = "current"
    rate_per_s: float = 0.005

    def __post_init__(self) -> None:
        _chk_channel(self.channel)
        _chk("rate_per_s", abs(self.rate_per_s), 0.0, 1e6)

    def sensors(self, obs, spec, t, rng):
        if self.active(t):
            arr = getattr(obs, self.channel)
            arr += self.rate_per_s * (t - self.start_s)


@dataclass(frozen=True)
class ActuatorHeating(Disturbance):
    """Extra heat into every motor winding (W), e.g. a hot environment or a failing fan."""

    kind: ClassVar[str] = "heating"
    extra_heat_w: float = 4.0

    def __post_init__(self) -> None:
        _chk("extra_heat_w", self.extra_heat_w, 0.0, 1000.0)

    def physics(self, rig, t):
        rig.motor.extra_heat_w[:] = self.extra_heat_w if self.active(t) else 0.0


@dataclass(frozen=True)
class YawImpulse(Disturbance):
    """An impulsive yaw kick about the body's centre of mass, sized to turn it ``angle_deg``.

    At ``start_s`` the body gets, instantaneously, the rigid-body angular velocity
    omega0 about its CoM that transverse ground friction (liner mu, link weights) brakes
    to rest after turning ``angle_deg`` on open ground: omega0 = sqrt(2 theta a_f),
    a_f = mu g sum(m |r|) / sum(m r^2). Walls and the servos take part of it.
    """

    kind: ClassVar[str] = "yaw_impulse"
    start_s: float = 5.0
    end_s: float = 5.5
    angle_deg: float = 12.0

    def __post_init__(self) -> None:
        _chk("angle_deg", abs(self.angle_deg), 0.0, 90.0)
        if not self.end_s > self.start_s:
            raise SpecError("yaw impulse needs end_s > start_s")

    def physics(self, rig, t):
        key = ("yaw_impulse", self.start_s)
        if not self.active(t) or key in rig.fault_state:
            return
        rig.fault_state[key] = True
        d, m, ids = rig.data, rig.model, rig.link_body_ids
        com = d.subtree_com[ids[0]][:2]
        r = d.xipos[ids, :2] - com
        mass = m.body_mass[ids]
        rn = np.hypot(r[:, 0], r[:, 1])
        a_f = rig.scene.params.friction * (-m.opt.gravity[2]) * np.sum(mass * rn) / np.sum(mass * rn * rn)
        w0 = math.copysign(math.sqrt(2.0 * math.radians(abs(self.angle_deg)) * a_f), self.angle_deg)
        p0 = d.xpos[ids[0], :2] - com
        qx, qy, _, qyaw = (m.jnt_dofadr[m.joint(n).id] for n in ("root_x", "root_y", "root_z", "root_yaw"))
        d.qvel[qx] += -w0 * p0[1]
        d.qvel[qy] += w0 * p0[0]
        d.qvel[qyaw] += w0


@dataclass(frozen=True)
class LoadPush(Disturbance):
    """An external lateral push (N, world frame) on one link, e.g. a snagged cable."""

    kind: ClassVar[str] = "load_push"
    start_s: float = 5.0
    end_s: float = 5.5
    link: int = 8
    force_n: float = 6.0

    def __post_init__(self) -> None:
        _chk("force_n", abs(self.force_n), 0.0, 1000.0)

    def physics(self, rig, t):
        if not self.active(t):
            return
        bid = rig.link_body_ids[self.link]
        R = rig.data.xmat[bid].reshape(3, 3)
        rig.data.xfrc_applied[bid, :3] += self.force_n * R[:, 1]


@dataclass(frozen=True)
class DisabledModule(Disturbance):
    """A failed module: ``mode='locked'`` jams its joint at the angle it had when the fault
    started (the joint's range collapses onto it, as a seized gearbox would); ``mode='dead_sensor'`` reports NaN on all of its sensors and ``module_ok``
    False (the controller is told, as a real bus would)."""

    kind: ClassVar[str] = "disabled_module"
    link: int = 6
    mode: str = "dead_sensor"

    def __post_init__(self) -> None:
        if self.mode not in ("locked", "dead_sensor"):
            raise SpecError(f"mode={self.mode!r} must be 'locked' or 'dead_sensor'")
        if self.link < 0:
            raise SpecError(f"link={self.link} is outside its valid range [0, n_links)")

    def command(self, q_target, stiffness, rig, t):
        if self.mode != "locked" or not self.active(t):
            return
        j = min(self.link, rig.spec.n_joints - 1)
        key = ("locked_angle", self.link)
        if key not in rig.fault_state:
            # a jammed gearbox: the joint's range collapses onto its current angle
            a = float(rig.data.qpos[rig.joint_qadr[j]])
            rig.fault_state[key] = a
            jid = rig.joint_ids[j]
            rig.model.jnt_range[jid] = (a - 1e-4, a + 1e-4)
        q_target[j] = rig.fault_state[key]

    def sensors(self, obs, spec, t, rng):
        if self.mode != "dead_sensor" or not self.active(t):
            return
        spec = spec
        k = self.link
        obs.module_ok[k] = False
        obs.accel[k] = np.nan
        if k < spec.n_joints:
            obs.q[k] = obs.qd[k] = obs.current[k] = np.nan
        obs.pressure[np.asarray(spec.strip_links, dtype=int) == k] = np.nan


_KINDS = {c.kind: c for c in (SensorNoise, ChannelDropout, Spikes, BiasDrift, ActuatorHeating, YawImpulse,
                              LoadPush, DisabledModule)}


def disturbance_from_dict(d: dict[str, Any]) -> Disturbance:
    d = dict(d)
    kind = d.pop("kind", None)
    if kind not in _KINDS:
        raise SpecError(f"unknown disturbance kind {kind!r}: valid kinds are {', '.join(_KINDS)}")
    cls = _KINDS[kind]
    try:
        d = known_kwargs(cls, d)
    except SpecError as exc:
        raise SpecError(f"disturbance {kind!r}: {exc}") from None
    if d.get("end_s") is None and "end_s" in d:
        d["end_s"] = math.inf
    return cls(**d)
