"""Dataset schema: the per-sample fields, the standard GANO target schema, stacking samples."""

from __future__ import annotations

import dataclasses
import json
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from snakeop.core.config import known_kwargs
from snakeop.core.provenance import sha256_text


FORMAT = "snakeop.target_field_dataset"
SCHEMA_VERSION = 1
MANIFEST_NAME = "manifest.json"
ACCEPT_KEY = "accepted"
# Rows of the correction field u*(s): amplitude change ΔA (rad), phase-lag change Δφ (rad),
# offset-curvature change Δk (rad), in that order.
TARGET_ROWS = ("dA", "dphi", "dk")

_CHUNK_RE = re.compile(r"^chunk_(\d{5,})\.h5$")
_TMP_MARK = ".tmp."
_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_GZIP_LEVEL = 4  # a balance of file size and write time for float32 sensor windows


class DatasetError(ValueError):
    """A dataset on disk is missing, corrupt, or inconsistent with what was asked.

    A `ValueError`: it is bad input, which the CLI reports on one line."""

class SchemaMismatchError(DatasetError, ValueError):
    """Samples or an existing dataset do not match the schema (names, shapes, dtypes)."""

# ---------------------------------------------------------------------------------------
# schema


@dataclass(frozen=True)
class FieldSpec:
    """One per-sample field of a dataset.

    Attributes:
        name: identifier (letters, digits, underscore).
        dtype: numpy dtype name: a float (``float32``/``float64``), integer, ``bool``,
            or fixed-length ASCII bytes ``S<n>`` for short strings.
        shape: per-sample shape (the stored array is ``(n_samples, *shape)``); () = scalar.
        doc: meaning and unit.
    """

    name: str
    dtype: str
    shape: tuple[int, ...] = ()
    doc: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _NAME_RE.match(self.name):
            raise ValueError(f"field name must be an identifier, got {self.name!r}")
        try:
            dt = np.dtype(self.dtype)
        except TypeError as exc:
            raise ValueError(f"field {self.name!r}: unknown dtype {self.dtype!r}") from exc
        if dt.kind not in "fiubS" or (dt.kind == "S" and dt.itemsize == 0):
            raise ValueError(
                f"field {self.name!r}: dtype must be a float, integer, bool or S<n> bytes, got {self.dtype!r}"
            )
        object.__setattr__(self, "dtype", dt.str.lstrip("<>|=") if dt.kind == "S" else dt.name)
        shape = tuple(self.shape)
        if any(isinstance(d, bool) or not isinstance(d, (int, np.integer)) or d < 1 for d in shape):
            raise ValueError(f"field {self.name!r}: shape entries must be integers >= 1, got {self.shape!r}")
        object.__setattr__(self, "shape", tuple(int(d) for d in shape))

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "dtype": self.dtype, "shape": list(self.shape), "doc": self.doc}


@dataclass(frozen=True)
class DatasetSchema:
    """The fields every sample has, plus constants stored once (e.g. the s-grid).

    Attributes:
        fields: the per-sample fields, in storage order; names unique.
        constants: JSON-serialisable values shared by all samples (lists, numbers, strings),
            e.g. ``s_grid`` (S,) for the target field.
    """

    fields: tuple[FieldSpec, ...]
    constants: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        fields_ = tuple(self.fields)
        if not fields_ or not all(isinstance(f, FieldSpec) for f in fields_):
            raise ValueError("fields must be a non-empty sequence of FieldSpec")
        names = [f.name for f in fields_]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"duplicate field names: {', '.join(dup)}")
        object.__setattr__(self, "fields", fields_)
        object.__setattr__(self, "constants", _plain(dict(self.constants)))
        acc = self.get(ACCEPT_KEY)
        if acc is not None and (acc.dtype != "bool" or acc.shape != ()):
            raise ValueError(f"field {ACCEPT_KEY!r} must be a scalar bool, got {acc.dtype} {acc.shape}")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.fields)

    def get(self, name: str) -> FieldSpec | None:
        """The field called ``name``, or None."""
        for f in self.fields:
            if f.name == name:
                return f
        return None

    def __getitem__(self, name: str) -> FieldSpec:
        f = self.get(name)
        if f is None:
            raise KeyError(f"no field {name!r}; fields are: {', '.join(self.names)}")
        return f

    def to_dict(self) -> dict[str, Any]:
        return {"fields": [f.to_dict() for f in self.fields], "constants": self.constants}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "DatasetSchema":
        d = known_kwargs(cls, data)
        fields_ = []
        for f in d["fields"]:
            f = known_kwargs(FieldSpec, f)
            fields_.append(FieldSpec(f["name"], f["dtype"], tuple(f.get("shape", ())), f.get("doc", "")))
        return cls(tuple(fields_), d.get("constants", {}))

    def fingerprint(self) -> str:
        """sha256 of the canonical JSON of fields (names, dtypes, shapes) and constants."""
        core = {
            "fields": [[f.name, f.dtype, list(f.shape)] for f in self.fields],
            "constants": self.constants,
        }
        return sha256_text(_canonical(core))

    def diff(self, other: "DatasetSchema") -> list[str]:
        """Human-readable differences from ``other`` (empty when the data layouts agree)."""
        out = []
        mine = {f.name: f for f in self.fields}
        theirs = {f.name: f for f in other.fields}
        for n in sorted(mine.keys() - theirs.keys()):
            out.append(f"field {n!r} only in this schema")
        for n in sorted(theirs.keys() - mine.keys()):
            out.append(f"field {n!r} only in the other schema")
        for n in sorted(mine.keys() & theirs.keys()):
            a, b = mine[n], theirs[n]
            if (a.dtype, a.shape) != (b.dtype, b.shape):
                out.append(f"field {n!r}: {a.dtype}{list(a.shape)} vs {b.dtype}{list(b.shape)}")
        if not out and self.names != other.names:
            out.append("field order differs")
        for k in sorted(self.constants.keys() | other.constants.keys()):
            if self.constants.get(k) != other.constants.get(k):
                out.append(f"constant {k!r}: {self.constants.get(k)!r} vs {other.constants.get(k)!r}")
        return out

    def coerce(self, samples: Mapping[str, Any]) -> tuple[dict[str, np.ndarray], int]:
        """Check ``samples`` against the schema and convert them to the stored dtypes.

        Args:
            samples: ``{name: array (n, *shape)}`` with exactly the schema's names.

        Returns:
            (arrays, n): contiguous arrays in the schema dtypes and the sample count.

        Raises:
            SchemaMismatchError: missing/unknown names, wrong shapes, inconsistent n, or a
                lossy dtype conversion (float→int, out-of-range ints, too-long strings).
        """
        if not isinstance(samples, Mapping):
            raise SchemaMismatchError(f"samples must be a mapping name -> array, got {type(samples).__name__}")
        missing = [n for n in self.names if n not in samples]
        unknown = sorted(set(samples) - set(self.names))
        if missing or unknown:
            parts = []
            if missing:
                parts.append("missing fields: " + ", ".join(missing))
            if unknown:
                parts.append("unknown fields: " + ", ".join(map(str, unknown)))
            raise SchemaMismatchError("samples do not match the schema (" + "; ".join(parts) + ")")
        out: dict[str, np.ndarray] = {}
        n = None
        for f in self.fields:
            arr = np.asarray(samples[f.name])
            if arr.ndim != 1 + len(f.shape) or tuple(arr.shape[1:]) != f.shape:
                raise SchemaMismatchError(
                    f"field {f.name!r}: expected shape (n, {', '.join(map(str, f.shape))}) "
                    f"per the schema, got {arr.shape}".replace("(n, )", "(n,)")
                )
            if n is None:
                n = arr.shape[0]
            elif arr.shape[0] != n:
                raise SchemaMismatchError(
                    f"field {f.name!r} has {arr.shape[0]} samples, field {self.fields[0].name!r} has {n}"
                )
            out[f.name] = _cast(f, arr)
        return out, int(n or 0)


def _cast(f: FieldSpec, arr: np.ndarray) -> np.ndarray:
    target = np.dtype(f.dtype)
    src = arr.dtype
    bad = SchemaMismatchError(f"field {f.name!r}: cannot store {src} as {f.dtype} without loss")
    if target.kind == "S":
        if src.kind == "U":
            try:
                arr = np.char.encode(arr, "ascii")
            except UnicodeEncodeError as exc:
                raise SchemaMismatchError(f"field {f.name!r}: strings must be ASCII") from exc
        elif src.kind != "S":
            raise bad
        if arr.size and int(np.char.str_len(arr).max()) > target.itemsize:
            raise SchemaMismatchError(
                f"field {f.name!r}: a string is longer than the schema's {target.itemsize} bytes"
            )
    elif target.kind == "b":
        if src.kind != "b":
            raise bad
    elif target.kind in "iu":
        if src.kind not in "biu":
            raise bad
        if arr.size and src.kind != "b":
            info = np.iinfo(target)
            if int(arr.min()) < info.min or int(arr.max()) > info.max:
                raise SchemaMismatchError(f"field {f.name!r}: values outside the range of {f.dtype}")
    elif target.kind == "f":
        if src.kind not in "fiub":
            raise bad
    return np.ascontiguousarray(arr, dtype=target)


def target_field_schema(
    spec: Any,
    *,
    window_ticks: int,
    s_grid: Sequence[float],
    baseline_names: Sequence[str] = ("serpenoid",),
) -> DatasetSchema:
    """The standard schema for GANO teacher targets.

    Args:
        spec: the robot (`SnakeSpec` or anything with ``n_links``, ``n_joints``,
            ``strip_names`` and ``control_hz``).
        window_ticks: W, control ticks of raw proprioception kept per sample (oldest
            first; the last row is the tick the target belongs to).
        s_grid: (S,) body coordinates of the target field, strictly increasing in [0, 1]
            (0 = head); stored once, as constant ``s_grid``.
        baseline_names: controllers the MuJoCo check compares the label against; columns
            of ``check_progress_baseline_m`` in this order.

    Returns:
        The schema; its constants hold ``s_grid``, ``target_rows`` (``TARGET_ROWS``),
        ``baseline_names``, ``window_ticks``, ``control_hz`` and ``strip_names``.
    """
    if isinstance(window_ticks, bool) or not isinstance(window_ticks, (int, np.integer)) or window_ticks < 1:
        raise ValueError(f"window_ticks must be an integer >= 1, got {window_ticks!r}")
    s = np.asarray(s_grid, dtype=float)
    if s.ndim != 1 or s.size < 2 or not np.all(np.isfinite(s)) or s[0] < 0 or s[-1] > 1 or np.any(np.diff(s) <= 0):
        raise ValueError("s_grid must be a strictly increasing 1-D grid of >= 2 points in [0, 1]")
    baselines = tuple(str(b) for b in baseline_names)
    if not baselines or len(set(baselines)) != len(baselines):
        raise ValueError(f"baseline_names must be non-empty and unique, got {baseline_names!r}")
    W, nj, nl = int(window_ticks), int(spec.n_joints), int(spec.n_links)
    strips = tuple(spec.strip_names)
    ns, S = len(strips), int(s.size)
    F = FieldSpec
    fields_ = (
        # raw proprioceptive window (Observation streams, raw uncalibrated units)
        F("obs_t", "float64", (W,), "controller time of each tick (s)"),
        F("obs_q", "float32", (W, nj), "encoder angles (rad)"),
        F("obs_qd", "float32", (W, nj), "encoder velocities (rad/s)"),
        F("obs_current", "float32", (W, nj), "motor currents (A)"),
        F("obs_accel", "float32", (W, nl, 3), "link accelerometers in link frames (m/s^2)"),
        F("obs_pressure", "float32", (W, ns), "pressure strips, columns = constant strip_names (N)"),
        F("obs_module_ok", "bool", (W, nl), "module reported healthy"),
        # privileged context (never shown to the student)
        F("ctx_fixture", "S16", (), "fixture name (snakeop.dynamics.scene.FIXTURES)"),
        F("ctx_clearance", "float64", (), "clearance ratio kappa = width / diameter (-)"),
        F("ctx_width_m", "float64", (), "passage width (m)"),
        F("ctx_friction", "float64", (), "liner friction coefficient (-)"),
        F("ctx_bend_radius_m", "float64", (), "elbow bend radius (m); NaN for fixtures without a bend"),
        F("ctx_payload_kg", "float64", (), "payload mass (kg)"),
        F("ctx_payload_link", "int32", (), "link carrying the payload (-1: none)"),
        F("ctx_payload_offset_m", "float64", (), "payload lateral offset (m)"),
        F("ctx_scene_seed", "int64", (), "scene seed"),
        F("ctx_initial_phase_rad", "float64", (), "initial gait phase (rad)"),
        F("ctx_scene_hash", "S64", (), "sha256 hex of the scene MJCF"),
        F("ctx_time_s", "float64", (), "time in the rollout at the sample (s)"),
        F("ctx_head_progress_m", "float64", (), "head progress along the centreline (m)"),
        # teacher label
        F("target_u", "float32", (len(TARGET_ROWS), S), "correction field u*(s); rows TARGET_ROWS (rad)"),
        F("solver_status", "S32", (), "solver return status"),
        F("solver_code", "int32", (), "solver status code (0 = success)"),
        F("solver_iterations", "int32", (), "solver iterations"),
        F("solver_objective", "float64", (), "optimal objective value"),
        F("solver_time_s", "float64", (), "solve wall time (s)"),
        # MuJoCo acceptance check of the label
        F(ACCEPT_KEY, "bool", (), "label accepted by the MuJoCo check"),
        F("check_progress_label_m", "float64", (), "progress with the label applied (m)"),
        F("check_progress_baseline_m", "float64", (len(baselines),), "progress of each baseline (m)"),
        F("dagger_round", "int32", (), "DAgger round (0 = teacher/expert rollouts)"),
    )
    constants = {
        "s_grid": s.tolist(),
        "target_rows": list(TARGET_ROWS),
        "baseline_names": list(baselines),
        "window_ticks": W,
        "control_hz": float(spec.control_hz),
        "strip_names": list(strips),
    }
    return DatasetSchema(fields_, constants)


def observation_window(observations: Sequence[Any]) -> dict[str, np.ndarray]:
    """Stack W `Observation` objects (oldest first) into one sample's ``obs_*`` arrays.

    Returns:
        ``{"obs_t": (W,), "obs_q": (W, nj), "obs_qd", "obs_current": (W, nj),
        "obs_accel": (W, n_links, 3), "obs_pressure": (W, n_strips), "obs_module_ok": (W, n_links)}``.
    """
    if len(observations) == 0:
        raise ValueError("observations must hold at least one Observation")
    return {
        "obs_t": np.array([o.t for o in observations], dtype=float),
        "obs_q": np.stack([np.asarray(o.q) for o in observations]),
        "obs_qd": np.stack([np.asarray(o.qd) for o in observations]),
        "obs_current": np.stack([np.asarray(o.current) for o in observations]),
        "obs_accel": np.stack([np.asarray(o.accel) for o in observations]),
        "obs_pressure": np.stack([np.asarray(o.pressure) for o in observations]),
        "obs_module_ok": np.stack([np.asarray(o.module_ok, dtype=bool) for o in observations]),
    }


def stack_samples(records: Iterable[Mapping[str, Any]], schema: DatasetSchema) -> dict[str, np.ndarray]:
    """Stack per-sample records ``{name: value with the field's shape}`` into chunk arrays.

    Zero records give zero-length arrays with the schema's shapes and dtypes.
    """
    records = list(records)
    out = {}
    for f in schema.fields:
        if records:
            try:
                out[f.name] = np.stack([np.asarray(r[f.name]) for r in records])
            except KeyError as exc:
                raise SchemaMismatchError(f"a record lacks field {f.name!r}") from exc
        else:
            out[f.name] = np.zeros((0, *f.shape), dtype=f.dtype)
    extra = {k for r in records for k in r} - set(schema.names)
    if extra:
        raise SchemaMismatchError("records have unknown fields: " + ", ".join(sorted(map(str, extra))))
    return out

def _plain(obj: Any) -> Any:
    """JSON-ready copy of ``obj`` (dataclasses, to_dict(), numpy, tuples, paths)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return _plain(dataclasses.asdict(obj))
    if hasattr(obj, "to_dict") and callable(obj.to_dict):
        return _plain(obj.to_dict())
    if isinstance(obj, Mapping):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _plain(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise TypeError(f"cannot store {type(obj).__name__} in a dataset manifest (JSON)")


def _canonical(obj: Any) -> str:
    return json.dumps(_plain(obj), sort_keys=True, separators=(",", ":"))

