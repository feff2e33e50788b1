"""`SnakeSpec`: the one source of robot facts.

Every other part of snakeop (the MuJoCo rig, the Pinocchio model, the gait, the
projection bounds, the sensor models, the operator's normalisation) reads the robot
from here. The spec is frozen and validated; it loads from and saves to TOML or JSON,
and unknown keys are errors.

Units are SI throughout (metres, kilograms, seconds, radians, newtons, amperes, ohms,
kelvin); field names carry the unit where it is not obvious.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from dataclasses import dataclass, field, fields
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from snakeop.core.config import known_kwargs
from snakeop.core.provenance import short_hash
from snakeop.core.errors import SpecError, check_int as _check_int, check_range as _check_range

__all__ = ["SpecError", "ActuatorSpec", "SensorSpec", "GaitDefaults", "SnakeSpec"]


@dataclass(frozen=True)
class ActuatorSpec:
    """One joint module's drive: a geared DC motor (identical for all joints).

    Joint torque tau = gear_ratio * efficiency * torque_constant * i. Heating raises
    the winding resistance (copper coefficient) and lowers the torque constant
    (magnet coefficient) with a first-order thermal model.
    """

    continuous_torque_nm: float = 1.2
    peak_torque_nm: float = 2.5
    speed_limit_rad_s: float = 5.0
    gear_ratio: float = 200.0
    efficiency: float = 0.8
    torque_constant_nm_per_a: float = 0.0125
    winding_resistance_ohm: float = 2.6
    no_load_current_a: float = 0.06
    thermal_time_constant_s: float = 40.0
    thermal_resistance_k_per_w: float = 9.0
    resistance_tempco_per_k: float = 0.00393
    torque_constant_tempco_per_k: float = 0.0012
    ambient_temp_c: float = 25.0
    max_winding_temp_c: float = 125.0
    # Impedance channel: nominal and bounded stiffness / damping of the joint servo.
    stiffness_nm_per_rad: float = 10.0
    damping_nms_per_rad: float = 0.12
    stiffness_range_nm_per_rad: tuple[float, float] = (2.0, 25.0)
    damping_range_nms_per_rad: tuple[float, float] = (0.04, 0.4)
    joint_armature_kgm2: float = 0.002
    joint_friction_nm: float = 0.0

    def __post_init__(self) -> None:
        _check_range("actuator.continuous_torque_nm", self.continuous_torque_nm, 0.0, 100.0, lo_open=True)
        _check_range("actuator.peak_torque_nm", self.peak_torque_nm, self.continuous_torque_nm, 200.0)
        _check_range("actuator.speed_limit_rad_s", self.speed_limit_rad_s, 0.0, 50.0, lo_open=True)
        _check_range("actuator.gear_ratio", self.gear_ratio, 1.0, 5000.0)
        _check_range("actuator.efficiency", self.efficiency, 0.0, 1.0, lo_open=True)
        _check_range("actuator.torque_constant_nm_per_a", self.torque_constant_nm_per_a, 0.0, 10.0, lo_open=True)
        _check_range("actuator.winding_resistance_ohm", self.winding_resistance_ohm, 0.0, 1000.0, lo_open=True)
        _check_range("actuator.no_load_current_a", self.no_load_current_a, 0.0, 10.0)
        _check_range("actuator.thermal_time_constant_s", self.thermal_time_constant_s, 0.0, 1e5, lo_open=True)
        _check_range("actuator.thermal_resistance_k_per_w", self.thermal_resistance_k_per_w, 0.0, 1e3, lo_open=True)
        _check_range("actuator.resistance_tempco_per_k", self.resistance_tempco_per_k, 0.0, 0.1)
        _check_range("actuator.torque_constant_tempco_per_k", self.torque_constant_tempco_per_k, 0.0, 0.01)
        _check_range("actuator.ambient_temp_c", self.ambient_temp_c, -40.0, 80.0)
        _check_range("actuator.max_winding_temp_c", self.max_winding_temp_c, self.ambient_temp_c, 250.0)
        _check_range("actuator.stiffness_nm_per_rad", self.stiffness_nm_per_rad, *self.stiffness_range_nm_per_rad)
        _check_range("actuator.damping_nms_per_rad", self.damping_nms_per_rad, *self.damping_range_nms_per_rad)
        for nm, rng in (("stiffness_range_nm_per_rad", self.stiffness_range_nm_per_rad),
                        ("damping_range_nms_per_rad", self.damping_range_nms_per_rad)):
            if len(rng) != 2 or not (0 < rng[0] < rng[1]):
                raise SpecError(f"actuator.{nm} must be (lo, hi) with 0 < lo < hi, got {rng!r}")
        _check_range("actuator.joint_armature_kgm2", self.joint_armature_kgm2, 0.0, 1.0)
        _check_range("actuator.joint_friction_nm", self.joint_friction_nm, 0.0, 10.0)

    @property
    def torque_per_amp_nm(self) -> float:
        """Joint torque per motor ampere at ambient temperature (N m / A)."""
        return self.gear_ratio * self.efficiency * self.torque_constant_nm_per_a

    @property
    def peak_current_a(self) -> float:
        """Current at peak torque at ambient temperature: the drive's current limit."""
        return self.peak_torque_nm / self.torque_per_amp_nm + self.no_load_current_a


@dataclass(frozen=True)
class SensorSpec:
    """Sensor layout and noise models.

    Encoders and current sensing on every joint, an accelerometer on every link,
    pressure strips on every other link (left and right sides).
    """

    encoder_bits: int = 12
    encoder_drift_rad_per_s: float = 2e-4
    velocity_noise_rad_s: float = 0.02
    current_noise_a: float = 0.01
    accel_noise_m_s2: float = 0.08
    pressure_strip_every: int = 2
    pressure_strip_sides: tuple[str, ...] = ("left", "right")
    # the strip covers the whole module, rounded ends included (contacts with a straight
    # wall sit near the joints, where neighbouring links meet)
    pressure_strip_length_m: float = 0.14
    pressure_offset_n: float = 0.4
    pressure_noise_n: float = 0.05
    max_safe_skin_load_n: float = 25.0

    def __post_init__(self) -> None:
        _check_int("sensors.encoder_bits", self.encoder_bits, 6, 24)
        _check_range("sensors.encoder_drift_rad_per_s", self.encoder_drift_rad_per_s, 0.0, 0.1)
        _check_range("sensors.velocity_noise_rad_s", self.velocity_noise_rad_s, 0.0, 10.0)
        _check_range("sensors.current_noise_a", self.current_noise_a, 0.0, 10.0)
        _check_range("sensors.accel_noise_m_s2", self.accel_noise_m_s2, 0.0, 100.0)
        _check_int("sensors.pressure_strip_every", self.pressure_strip_every, 1, 16)
        sides = tuple(self.pressure_strip_sides)
        allowed = ("left", "right")
        if not sides or any(s not in allowed for s in sides) or len(set(sides)) != len(sides):
            raise SpecError(f"sensors.pressure_strip_sides must be a non-empty subset of {allowed}, got {sides!r}")
        _check_range("sensors.pressure_strip_length_m", self.pressure_strip_length_m, 0.0, 1.0, lo_open=True)
        _check_range("sensors.pressure_offset_n", self.pressure_offset_n, 0.0, 100.0)
        _check_range("sensors.pressure_noise_n", self.pressure_noise_n, 0.0, 100.0)
        _check_range("sensors.max_safe_skin_load_n", self.max_safe_skin_load_n, 0.0, 1e4, lo_open=True)


@dataclass(frozen=True)
class GaitDefaults:
    """The open-space default serpenoid gait every controller starts from (Eq. 1)."""

    amplitude_rad: float = 0.5
    frequency_hz: float = 0.5
    # Joints are indexed from the head (i = 0). With Eq. 1's  + i*phi, a negative
    # lag makes the wave travel head -> tail, so the snake moves head first.
    phase_lag_rad: float = -0.6

    def __post_init__(self) -> None:
        _check_range("gait.amplitude_rad", self.amplitude_rad, 0.0, 1.5)
        _check_range("gait.frequency_hz", self.frequency_hz, 0.0, 5.0, lo_open=True)
        _check_range("gait.phase_lag_rad", self.phase_lag_rad, -math.pi, math.pi)

    @property
    def omega_rad_s(self) -> float:
        return 2.0 * math.pi * self.frequency_hz


@dataclass(frozen=True)
class SnakeSpec:
    """The robot: 16 identical links, 15 actuated yaw joints, its drives and sensors.

    Geometry: each link is a capsule of diameter ``diameter_m`` whose joint-to-joint
    length is ``link_length_m`` (1.2–1.5 diameters, as typical snake modules are).
    With the default 0.08 m links and 0.06 m body, a link's corner sweeps a small
    sagitta in a bend: this decides which clearances and bend radii are passable.

    Physics timestep: 3.125 ms (exactly 4 substeps per 12.5 ms control period). The
    contact time constant (``contact_timeconst_s`` = 10 ms) spans 3.2 timesteps, above
    MuJoCo's stability floor of 2; the fastest servo mode (stiffness 25 N m/rad on a
    link's yaw inertia about its joint plus armature, 2.7e-3 kg m^2) has a period of
    65 ms, i.e. ~21 steps, which the implicit-in-velocity integrator resolves. Halving
    the step changed the open-ground speed (A = 0.3 rad) by 1.6 %
    (tests/test_physics.py asserts < 3 %).
    """

    n_links: int = 16
    link_length_m: float = 0.08
    diameter_m: float = 0.06
    link_mass_kg: float = 0.30
    # Floor friction across the body ÷ along it (skin anisotropy), >1 on real skins.
    friction_anisotropy: float = 3.0
    joint_limit_rad: float = 1.2
    control_hz: float = 80.0
    physics_dt_s: float = 0.003125
    contact_timeconst_s: float = 0.01
    contact_dampratio: float = 1.0
    actuator: ActuatorSpec = field(default_factory=ActuatorSpec)
    sensors: SensorSpec = field(default_factory=SensorSpec)
    gait: GaitDefaults = field(default_factory=GaitDefaults)

    def __post_init__(self) -> None:
        _check_int("n_links", self.n_links, 3, 64)
        _check_range("diameter_m", self.diameter_m, 0.0, 1.0, lo_open=True)
        ratio = self.link_length_m / self.diameter_m if self.diameter_m > 0 else float("nan")
        _check_range("link_length_m", self.link_length_m, 0.0, 2.0, lo_open=True)
        if not 1.0 < ratio <= 2.0:
            raise SpecError(
                f"link_length_m/diameter_m={ratio:.3f} is outside its valid range (1.0, 2.0] "
                "(typical snake modules are 1.2–1.5 diameters long)"
            )
        _check_range("link_mass_kg", self.link_mass_kg, 0.0, 100.0, lo_open=True)
        _check_range("friction_anisotropy", self.friction_anisotropy, 1.0, 50.0)
        _check_range("joint_limit_rad", self.joint_limit_rad, 0.0, math.pi / 2 + 0.2, lo_open=True)
        _check_range("control_hz", self.control_hz, 1.0, 2000.0)
        _check_range("physics_dt_s", self.physics_dt_s, 1e-5, 0.01)
        sub = self.control_period_s / self.physics_dt_s
        if abs(sub - round(sub)) > 1e-6:
            raise SpecError(
                f"physics_dt_s={self.physics_dt_s} must divide the control period "
                f"{self.control_period_s} s into an integer number of substeps"
            )
        _check_range("contact_timeconst_s", self.contact_timeconst_s, 2 * self.physics_dt_s, 1.0)
        _check_range("contact_dampratio", self.contact_dampratio, 0.1, 10.0)
        for nm, typ in (("actuator", ActuatorSpec), ("sensors", SensorSpec), ("gait", GaitDefaults)):
            if not isinstance(getattr(self, nm), typ):
                raise SpecError(f"{nm} must be a {typ.__name__}")
        if self.gait.amplitude_rad > self.joint_limit_rad:
            raise SpecError(
                f"gait.amplitude_rad={self.gait.amplitude_rad} exceeds joint_limit_rad={self.joint_limit_rad}"
            )

    # ---- derived facts -------------------------------------------------------------
    @property
    def n_joints(self) -> int:
        return self.n_links - 1

    @property
    def radius_m(self) -> float:
        return 0.5 * self.diameter_m

    @property
    def body_length_m(self) -> float:
        return self.n_links * self.link_length_m

    @property
    def total_mass_kg(self) -> float:
        return self.n_links * self.link_mass_kg

    @property
    def control_period_s(self) -> float:
        return 1.0 / self.control_hz

    @property
    def substeps(self) -> int:
        return int(round(self.control_period_s / self.physics_dt_s))

    @property
    def link_inertia_kgm2(self) -> tuple[float, float, float]:
        """Principal inertia of one link about its centre (solid cylinder along x)."""
        m, r, ell = self.link_mass_kg, self.radius_m, self.link_length_m
        ixx = 0.5 * m * r * r
        iyy = m * (3 * r * r + ell * ell) / 12.0
        return (ixx, iyy, iyy)

    @cached_property  # a derived tuple, read on the 80 Hz path: computed once per spec
    def joint_names(self) -> tuple[str, ...]:
        return tuple(f"joint{i}" for i in range(self.n_joints))

    @cached_property  # a derived tuple, read on the 80 Hz path: computed once per spec
    def instrumented_links(self) -> tuple[int, ...]:
        """Links that carry pressure strips (every other link, starting at the head)."""
        return tuple(range(0, self.n_links, self.sensors.pressure_strip_every))

    @cached_property  # a derived tuple, read on the 80 Hz path: computed once per spec
    def strip_names(self) -> tuple[str, ...]:
        return tuple(f"strip{k}_{side}" for k in self.instrumented_links for side in self.sensors.pressure_strip_sides)

    @cached_property  # a derived tuple, read on the 80 Hz path: computed once per spec
    def strip_links(self) -> tuple[int, ...]:
        """The link index of each pressure strip, in `strip_names` order (the one layout rule)."""
        return tuple(k for k in self.instrumented_links for _ in self.sensors.pressure_strip_sides)

    @cached_property  # a derived tuple, read on the 80 Hz path: computed once per spec
    def strip_sides(self) -> tuple[str, ...]:
        """The side of each pressure strip, in `strip_names` order."""
        return tuple(side for _ in self.instrumented_links for side in self.sensors.pressure_strip_sides)

    def strip_to_joint_matrix(self) -> "np.ndarray":
        """(n_joints, n_strips) 0/1 map: a strip on link k loads joints k-1 and k (where they exist)."""

        w = np.zeros((self.n_joints, len(self.strip_names)))
        for col, link in enumerate(self.strip_links):
            for j in (link - 1, link):
                if 0 <= j < self.n_joints:
                    w[j, col] = 1.0
        return w

    @property
    def joint_s(self) -> tuple[float, ...]:
        """Body coordinate s in [0, 1] (head = 0) of each joint."""
        return tuple((i + 1) / self.n_links for i in range(self.n_joints))

    @property
    def link_s(self) -> tuple[float, ...]:
        """Body coordinate s in [0, 1] (head = 0) of each link centre."""
        return tuple((k + 0.5) / self.n_links for k in range(self.n_links))

    # ---- serialisation -----------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return _to_plain(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "SnakeSpec":
        if not isinstance(data, dict):
            raise SpecError(f"a spec must be a mapping, got {type(data).__name__}")
        kwargs = _take(cls, data, "spec")
        for nm, typ in (("actuator", ActuatorSpec), ("sensors", SensorSpec), ("gait", GaitDefaults)):
            if nm in kwargs:
                sub = kwargs[nm]
                if not isinstance(sub, dict):
                    raise SpecError(f"spec.{nm} must be a table, got {type(sub).__name__}")
                kwargs[nm] = typ(**_take(typ, sub, f"spec.{nm}"))
        try:
            return cls(**kwargs)
        except TypeError as exc:  # pragma: no cover - _take already checks keys
            raise SpecError(str(exc)) from exc

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    def save(self, path: str | Path) -> Path:
        """Write the spec as TOML or JSON, by the file's suffix."""
        path = Path(path)
        if path.suffix == ".json":
            path.write_text(self.to_json())
        elif path.suffix == ".toml":
            path.write_text(_to_toml(self.to_dict()))
        else:
            raise SpecError(f"unknown spec file type {path.suffix!r}: use .toml or .json")
        return path

    @classmethod
    def load(cls, path: str | Path) -> "SnakeSpec":
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise SpecError(f"cannot read spec file {path}: {exc}") from exc
        try:
            if path.suffix == ".json":
                data = json.loads(text)
            elif path.suffix == ".toml":
                data = tomllib.loads(text)
            else:
                raise SpecError(f"unknown spec file type {path.suffix!r}: use .toml or .json")
        except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
            raise SpecError(f"malformed spec file {path}: {exc}") from exc
        return cls.from_dict(data)

    def hash(self) -> str:
        """16-hex-digit SHA-256 of `to_json` (checkpoints and caches key on it)."""
        return short_hash(self.to_json(), 16)


def _take(cls: type, data: dict[str, Any], where: str) -> dict[str, Any]:
    try:
        out = known_kwargs(cls, data)
    except SpecError as exc:
        raise SpecError(f"{where}: {exc}") from None
    for f in fields(cls):
        if f.name in out and isinstance(out[f.name], list):
            out[f.name] = tuple(out[f.name])
    return out


def _to_plain(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_to_plain(v) for v in obj]
    return obj


def _to_toml(data: dict[str, Any]) -> str:
    def val(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(v)

    lines = [f"{k} = {val(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for k, v in data.items():
        if isinstance(v, dict):
            lines.append(f"\n[{k}]")
            lines += [f"{kk} = {val(vv)}" for kk, vv in v.items()]
    return "\n".join(lines) + "\n"
