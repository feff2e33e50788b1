"""Gait files: a `SerpenoidParams` as a small TOML file (what ``snakeop run --gait`` reads).

    amplitude_rad = 0.7
    frequency_hz = 0.5          # or omega_rad_s = 3.14159 (exactly one of the two)
    phase_lag_rad = -0.9
    offsets_rad = [0.0, ...]    # optional, one per joint

Unknown keys, a missing field, both or neither of ``omega_rad_s``/``frequency_hz`` and
out-of-range values are errors (`ValueError`) that name the file.
"""

from __future__ import annotations

import math
import os
import tomllib
from pathlib import Path

from snakeop.serpenoid.gait import SerpenoidParams

__all__ = ["load_gait", "save_gait"]

_KEYS = ("amplitude_rad", "omega_rad_s", "frequency_hz", "phase_lag_rad", "offsets_rad")


def load_gait(path: str | Path) -> SerpenoidParams:
    """Read a gait TOML file (see the module docstring) into a validated `SerpenoidParams`."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"gait file {path} does not exist") from None
    except IsADirectoryError:
        raise ValueError(f"gait file {path} is a directory") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"gait file {path} cannot be read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"gait file {path} is not valid TOML: {exc}") from None
    unknown = sorted(set(data) - set(_KEYS))
    if unknown:
        raise ValueError(f"gait file {path}: unknown key(s) {', '.join(unknown)} (valid: {', '.join(_KEYS)})")
    has_w, has_f = "omega_rad_s" in data, "frequency_hz" in data
    if has_w == has_f:
        raise ValueError(f"gait file {path}: give exactly one of omega_rad_s or frequency_hz")
    for k in ("amplitude_rad", "phase_lag_rad"):
        if k not in data:
            raise ValueError(f"gait file {path}: missing {k}")
    kw = {k: data[k] for k in ("amplitude_rad", "phase_lag_rad", "offsets_rad") if k in data}
    for k, v in [*kw.items(), *((k, data[k]) for k in ("omega_rad_s", "frequency_hz") if k in data)]:
        vals = v if k == "offsets_rad" and isinstance(v, list) else [v]
        if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in vals):
            raise ValueError(f"gait file {path}: {k} must be a number{' list' if k == 'offsets_rad' else ''}, "
                             f"got {v!r}")
    kw["omega_rad_s"] = float(data["omega_rad_s"]) if has_w else 2.0 * math.pi * float(data["frequency_hz"])
    try:
        return SerpenoidParams(**{k: (float(v) if k != "offsets_rad" else v) for k, v in kw.items()})
    except ValueError as exc:
        raise ValueError(f"gait file {path}: {exc}") from None


def save_gait(params: SerpenoidParams, path: str | Path) -> Path:
    """Write ``params`` as a gait TOML file (``omega_rad_s`` exactly, round-trips with `load_gait`)."""
    if not isinstance(params, SerpenoidParams):
        raise ValueError(f"params must be a SerpenoidParams, got {type(params).__name__}")
    lines = [f"amplitude_rad = {params.amplitude_rad!r}", f"omega_rad_s = {params.omega_rad_s!r}",
             f"phase_lag_rad = {params.phase_lag_rad!r}"]
    if params.offsets_rad is not None:
        lines.append("offsets_rad = [" + ", ".join(repr(float(b)) for b in params.offsets_rad) + "]")
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, path)
    return path
