"""Gait files: a nominal gait as a small TOML file (what ``snakeop run --gait`` reads).

    amplitude_rad = 0.7
    frequency_hz = 0.5          # or omega_rad_s = 3.14159 (exactly one of the two)
    phase_lag_rad = -0.9
    offsets_rad = [0.0, ...]    # optional, one per joint
    stiffness_nm_per_rad = 6.0  # optional: the constant servo stiffness of the gait

A file with ``stiffness_nm_per_rad`` is a `NominalGait` (Eq. 1's parameters plus the
constant impedance every correction is around: the pipeline's impedance map uses it as
its k0); a file without it is a plain `SerpenoidParams`, run at the spec's nominal servo
stiffness. Both round-trip exactly through `save_gait`/`load_gait`.

Unknown keys, a missing field, both or neither of ``omega_rad_s``/``frequency_hz`` and
out-of-range values are errors (`ValueError`) that name the file.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from snakeop.core.config import read_toml
from snakeop.core.errors import check_range
from snakeop.core.spec import SnakeSpec
from snakeop.serpenoid.gait import SerpenoidParams

__all__ = ["NominalGait", "gait_from_dict", "load_gait", "save_gait"]

_KEYS = ("amplitude_rad", "omega_rad_s", "frequency_hz", "phase_lag_rad", "offsets_rad", "stiffness_nm_per_rad")

#: Widest stiffness a gait may name (N m/rad); the spec's servo range is checked where it is used.
_MAX_STIFFNESS_NM_PER_RAD = 1e4


@dataclass(frozen=True)
class NominalGait(SerpenoidParams):
    """A nominal gait: Eq. 1's parameters plus a constant servo stiffness (frozen, validated).

    Attributes:
        stiffness_nm_per_rad: the constant joint stiffness k0 (N m/rad), in (0, 1e4]; the
            pipeline requires it inside the spec's servo range and maps the impedance
            corrections dk around it (k = k0 e^{alpha dk}).
    """

    stiffness_nm_per_rad: float = float("nan")

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "stiffness_nm_per_rad",
                           check_range("stiffness_nm_per_rad", self.stiffness_nm_per_rad, 0.0,
                                       _MAX_STIFFNESS_NM_PER_RAD, lo_open=True))

    @classmethod
    def from_spec(cls, spec: SnakeSpec) -> "NominalGait":
        """The spec's open-space default gait at the spec's nominal servo stiffness."""
        g = SerpenoidParams.from_spec(spec)
        return cls(amplitude_rad=g.amplitude_rad, omega_rad_s=g.omega_rad_s, phase_lag_rad=g.phase_lag_rad,
                   stiffness_nm_per_rad=spec.actuator.stiffness_nm_per_rad)

    @classmethod
    def of(cls, gait: SerpenoidParams, stiffness_nm_per_rad: float) -> "NominalGait":
        """``gait`` (any `SerpenoidParams`) with the constant stiffness ``stiffness_nm_per_rad``."""
        return cls(amplitude_rad=gait.amplitude_rad, omega_rad_s=gait.omega_rad_s, phase_lag_rad=gait.phase_lag_rad,
                   offsets_rad=gait.offsets_rad, stiffness_nm_per_rad=stiffness_nm_per_rad)

    def to_dict(self) -> dict[str, Any]:
        return {**super().to_dict(), "stiffness_nm_per_rad": self.stiffness_nm_per_rad}


def gait_from_dict(data: dict[str, Any]) -> SerpenoidParams:
    """A `NominalGait` from ``to_dict`` data with ``stiffness_nm_per_rad``, else a `SerpenoidParams`."""
    if not isinstance(data, dict):
        data = dict(data)
    return (NominalGait if "stiffness_nm_per_rad" in data else SerpenoidParams).from_dict(data)


def load_gait(path: str | Path) -> SerpenoidParams:
    """Read a gait TOML file (see the module docstring) into a validated `SerpenoidParams`."""
    path = Path(path)
    data = read_toml(path, "gait file")
    unknown = sorted(set(data) - set(_KEYS))
    if unknown:
        raise ValueError(f"gait file {path}: unknown key(s) {', '.join(unknown)} (valid: {', '.join(_KEYS)})")
    has_w, has_f = "omega_rad_s" in data, "frequency_hz" in data
    if has_w == has_f:
        raise ValueError(f"gait file {path}: give exactly one of omega_rad_s or frequency_hz")
    for k in ("amplitude_rad", "phase_lag_rad"):
        if k not in data:
            raise ValueError(f"gait file {path}: missing {k}")
    kw = {k: data[k] for k in ("amplitude_rad", "phase_lag_rad", "offsets_rad", "stiffness_nm_per_rad") if k in data}
    for k, v in [*kw.items(), *((k, data[k]) for k in ("omega_rad_s", "frequency_hz") if k in data)]:
        vals = v if k == "offsets_rad" and isinstance(v, list) else [v]
        if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in vals):
            raise ValueError(f"gait file {path}: {k} must be a number{' list' if k == 'offsets_rad' else ''}, "
                             f"got {v!r}")
    kw["omega_rad_s"] = float(data["omega_rad_s"]) if has_w else 2.0 * math.pi * float(data["frequency_hz"])
    cls = NominalGait if "stiffness_nm_per_rad" in kw else SerpenoidParams
    try:
        return cls(**{k: (float(v) if k != "offsets_rad" else v) for k, v in kw.items()})
    except ValueError as exc:
        raise ValueError(f"gait file {path}: {exc}") from None


def save_gait(params: SerpenoidParams, path: str | Path) -> Path:
    """Write ``params`` as a gait TOML file (``omega_rad_s`` exactly, round-trips with `load_gait`).

    A `NominalGait` also writes its ``stiffness_nm_per_rad``.
    """
    if not isinstance(params, SerpenoidParams):
        raise ValueError(f"params must be a SerpenoidParams, got {type(params).__name__}")
    lines = [f"amplitude_rad = {params.amplitude_rad!r}", f"omega_rad_s = {params.omega_rad_s!r}",
             f"phase_lag_rad = {params.phase_lag_rad!r}"]
    if params.offsets_rad is not None:
        lines.append("offsets_rad = [" + ", ".join(repr(float(b)) for b in params.offsets_rad) + "]")
    if isinstance(params, NominalGait):
        lines.append(f"stiffness_nm_per_rad = {params.stiffness_nm_per_rad!r}")
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, path)
    return path
