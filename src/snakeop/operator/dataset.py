"""Target-field datasets: chunked HDF5 files plus a JSON manifest, resumable and verifiable.

A dataset is a directory::

    manifest.json        format, schema version, schema (fields, per-sample shapes, dtypes,
                         constants such as the s-grid), the robot spec, the generator
                         config, the code version, and the finished chunks (file, sha256,
                         size, sample count)
    chunk_00000.h5       one HDF5 file per chunk: one dataset per schema field, leading
    chunk_00001.h5       axis = samples
    ...

Why this layout: target generation (a teacher solve plus a MuJoCo check per sample) is
slow and runs for hours on many workers. Work is cut into chunks; a chunk becomes part of
the dataset only once its file is complete on disk (written under a temporary name,
fsync'ed, renamed) and the manifest naming it has been replaced the same way. A killed run
therefore leaves finished chunks intact, at worst a temporary file (removed on resume) or
a finished chunk not yet in the manifest (validated and adopted on resume); the generator
asks `DatasetWriter.done_chunk_ids` and only produces the rest, so nothing is duplicated.
A reader verifies every chunk's sha256, attributes and shapes against the manifest before
returning data, so a corrupt or truncated chunk is an error naming its file, never silent
garbage.

The standard schema for GANO targets is `target_field_schema`: per sample the raw
proprioceptive window (so fields can be recomputed with a different `FieldBuilder`), the
privileged context, the teacher's correction field u* (3, S) on an s-grid stored once in
the manifest, the solver status, the MuJoCo acceptance check and the DAgger round.
`merge_datasets` concatenates datasets with the same schema (e.g. DAgger rounds).

Only numpy, h5py and the standard library are used; a single process writes a dataset
(an advisory lock file enforces this where ``fcntl`` exists), while workers compute the
samples and send them back as arrays (see `snakeop.experiments.parallel`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import warnings
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from snakeop.core.config import known_kwargs
from snakeop.core.errors import SpecError
from snakeop.core.provenance import code_version, sha256_file, sha256_text
from snakeop.core.spec import SnakeSpec

try:  # advisory single-writer lock; not available on Windows
    import fcntl
except ImportError:  # pragma: no cover - platform dependent
    fcntl = None

__all__ = [
    "FORMAT",
    "SCHEMA_VERSION",
    "MANIFEST_NAME",
    "ACCEPT_KEY",
    "TARGET_ROWS",
    "DatasetError",
    "SchemaMismatchError",
    "FieldSpec",
    "DatasetSchema",
    "ChunkInfo",
    "DatasetWriter",
    "DatasetReader",
    "target_field_schema",
    "observation_window",
    "stack_samples",
    "merge_datasets",
    "chunk_file_name",
]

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


class DatasetError(Exception):
    """A dataset on disk is missing, corrupt, or inconsistent with what was asked."""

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


# ---------------------------------------------------------------------------------------
# manifest and files


@dataclass(frozen=True)
class ChunkInfo:
    """A finished chunk as recorded in the manifest.

    Attributes:
        chunk_id: integer id (the generator's unit of work).
        file: file name inside the dataset directory.
        sha256: hex digest of the file's bytes.
        size_bytes: file size.
        n_samples: samples in the chunk.
        n_accepted: samples with ``accepted`` true (= n_samples without that field).
        code_version: code that wrote the chunk.
        meta: free JSON metadata (e.g. the task seeds, the source of a merged chunk).
    """

    chunk_id: int
    file: str
    sha256: str
    size_bytes: int
    n_samples: int
    n_accepted: int
    code_version: str = ""
    meta: Mapping[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return _plain(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "ChunkInfo":
        try:
            kw = known_kwargs(cls, data)
        except SpecError as exc:
            raise DatasetError(f"manifest chunk entry: {exc}") from None
        return cls(**kw)


def chunk_file_name(chunk_id: int) -> str:
    """``chunk_00042.h5`` for chunk 42."""
    return f"chunk_{chunk_id:05d}.h5"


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


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # platforms where directories cannot be opened
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _tmp_path(final: Path) -> Path:
    return final.with_name(f".{final.name}{_TMP_MARK}{os.getpid()}")


def _replace_manifest(directory: Path, manifest: Mapping[str, Any]) -> None:
    """Atomically replace ``manifest.json`` (temp file, fsync, rename, fsync dir)."""
    final = directory / MANIFEST_NAME
    tmp = _tmp_path(final)
    with open(tmp, "w") as fh:
        json.dump(manifest, fh, indent=1, sort_keys=True)
        fh.write("\n")
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, final)
    _fsync_dir(directory)


def _read_manifest(directory: Path) -> dict[str, Any]:
    path = directory / MANIFEST_NAME
    if not directory.is_dir():
        raise DatasetError(f"no dataset at {directory}: the directory does not exist")
    if not path.is_file():
        raise DatasetError(
            f"no {MANIFEST_NAME} in {directory}: not a snakeop dataset, or its generation never started"
        )
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path}: unreadable manifest ({exc})") from exc
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise DatasetError(f"{path}: not a {FORMAT} manifest")
    if manifest.get("schema_version") != SCHEMA_VERSION:
        raise DatasetError(
            f"{path}: schema version {manifest.get('schema_version')!r}, this code reads version {SCHEMA_VERSION}"
        )
    return manifest


def _write_h5(path: Path, arrays: Mapping[str, np.ndarray], attrs: Mapping[str, Any], compression: str | None) -> None:
    """Write one chunk file: a dataset per field, attributes identifying the chunk."""
    with h5py.File(path, "w") as h5:
        for key, value in attrs.items():
            h5.attrs[key] = value
        for name, arr in arrays.items():
            kwargs: dict[str, Any] = {}
            if compression and arr.size:
                kwargs = {"compression": compression, "shuffle": True}
                if compression == "gzip":
                    kwargs["compression_opts"] = _GZIP_LEVEL
            h5.create_dataset(name, data=arr, **kwargs)


def _check_chunk_file(path: Path, info: ChunkInfo, schema: DatasetSchema, fingerprint: str) -> None:
    """Structure check of an open-able chunk file against its manifest entry and schema."""
    try:
        with h5py.File(path, "r") as h5:
            attrs = dict(h5.attrs)
            if int(attrs.get("chunk_id", -1)) != info.chunk_id:
                raise DatasetError(f"{path.name}: holds chunk {attrs.get('chunk_id')!r}, manifest says {info.chunk_id}")
            if attrs.get("schema_fingerprint") != fingerprint:
                raise SchemaMismatchError(f"{path.name}: written with a different schema")
            if int(attrs.get("n_samples", -1)) != info.n_samples:
                raise DatasetError(f"{path.name}: {attrs.get('n_samples')} samples, manifest says {info.n_samples}")
            extra = sorted(set(h5.keys()) - set(schema.names))
            if extra:
                raise SchemaMismatchError(f"{path.name}: fields not in the schema: {', '.join(extra)}")
            for f in schema.fields:
                if f.name not in h5:
                    raise SchemaMismatchError(f"{path.name}: field {f.name!r} is missing")
                ds = h5[f.name]
                want = (info.n_samples, *f.shape)
                if ds.shape != want or ds.dtype != np.dtype(f.dtype):
                    raise SchemaMismatchError(
                        f"{path.name}: field {f.name!r} is {ds.dtype}{ds.shape}, schema says {f.dtype}{want}"
                    )
    except DatasetError:
        raise
    except Exception as exc:  # h5py raises OSError/KeyError/RuntimeError on damaged files
        raise DatasetError(f"{path.name}: unreadable HDF5 chunk ({type(exc).__name__}: {exc})") from exc


# ---------------------------------------------------------------------------------------
# writer


class DatasetWriter:
    """Create or resume a dataset directory and add chunks to it atomically.

    Typical use (generation loop)::

        with DatasetWriter(path, schema=schema, spec=spec, config=cfg) as w:
            todo = [c for c in range(n_chunks) if c not in w.done_chunk_ids()]
            for result in backend.map_unordered(make_chunk, tasks_for(todo)):
                w.write_chunk(result["chunk_id"], result["samples"])

    Args:
        path: dataset directory (created with its parents if missing).
        schema: the per-sample layout (`target_field_schema` for GANO targets).
        spec: the robot (`SnakeSpec` or its dict), stored in the manifest.
        config: the generator configuration (dataclass or JSON-able mapping), stored in
            the manifest; resuming with a different config is an error.
        resume: if the directory already holds a dataset, continue it (True) or refuse (False).
        code_version: recorded in the manifest and per chunk (default: snakeop's version
            and git commit). Resuming under another code version only warns.
        compression: HDF5 filter for chunk datasets: ``"gzip"`` (default), ``"lzf"`` or None.
        repair: on resume, drop manifest entries whose chunk file is missing or has the
            wrong size (the file is moved aside as ``*.rejected``) instead of raising.

    Raises:
        DatasetError: the dataset exists and ``resume`` is False; another writer holds it;
            the existing manifest is unreadable; a listed chunk is missing or truncated.
        SchemaMismatchError: resuming with a different schema; also spec/config mismatches
            raise DatasetError naming what differs.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        schema: DatasetSchema,
        spec: Any,
        config: Any,
        resume: bool = True,
        code_version: str | None = None,
        compression: str | None = "gzip",
        repair: bool = False,
    ):
        if not isinstance(schema, DatasetSchema):
            raise ValueError(f"schema must be a DatasetSchema, got {type(schema).__name__}")
        if compression not in ("gzip", "lzf", None):
            raise ValueError(f"compression must be 'gzip', 'lzf' or None, got {compression!r}")
        self.path = Path(path)
        self.schema = schema
        self.compression = compression
        self.code_version = code_version if code_version is not None else code_version()
        self._fingerprint = schema.fingerprint()
        spec_d, config_d = json.loads(_canonical(spec)), json.loads(_canonical(config))
        self.path.mkdir(parents=True, exist_ok=True)
        self._lock_fh = self._acquire_lock()
        try:
            if (self.path / MANIFEST_NAME).exists():
                if not resume:
                    raise DatasetError(
                        f"a dataset already exists at {self.path}; pass resume=True to continue it "
                        "or choose a new path"
                    )
                self._manifest = self._open_existing(spec_d, config_d, repair=repair)
            else:
                self._manifest = {
                    "format": FORMAT,
                    "schema_version": SCHEMA_VERSION,
                    "schema": schema.to_dict(),
                    "schema_fingerprint": self._fingerprint,
                    "spec": spec_d,
                    "config": config_d,
                    "code_version": self.code_version,
                    "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                    "chunks": [],
                }
                self._remove_temp_files()
                _replace_manifest(self.path, self._manifest)
            self._chunks = {c["chunk_id"]: ChunkInfo.from_dict(c) for c in self._manifest["chunks"]}
            self._adopt_orphans()
        except BaseException:
            self.close()
            raise

    # -- lifecycle ------------------------------------------------------------------------
    def __enter__(self) -> "DatasetWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        """Release the writer lock (chunks are already durable; nothing else to flush)."""
        fh, self._lock_fh = getattr(self, "_lock_fh", None), None
        if fh is not None:
            fh.close()

    def _acquire_lock(self) -> Any:
        fh = open(self.path / ".lock", "a")
        if fcntl is not None:
            try:
                fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                fh.close()
                raise DatasetError(f"another process is writing the dataset at {self.path}") from exc
        return fh

    def _open_existing(self, spec_d: Any, config_d: Any, *, repair: bool) -> dict[str, Any]:
        manifest = _read_manifest(self.path)
        stored = DatasetSchema.from_dict(manifest["schema"])
        if stored.fingerprint() != self._fingerprint:
            raise SchemaMismatchError(
                f"schema mismatch with the dataset at {self.path}: " + "; ".join(self.schema.diff(stored) or ["?"])
            )
        if manifest["spec"] != spec_d:
            keys = _diff_keys(manifest["spec"], spec_d)
            raise DatasetError(f"spec mismatch with the dataset at {self.path} (differs in: {', '.join(keys)})")
        if manifest["config"] != config_d:
            keys = _diff_keys(manifest["config"], config_d)
            raise DatasetError(f"config mismatch with the dataset at {self.path} (differs in: {', '.join(keys)})")
        if manifest.get("code_version") != self.code_version:
            warnings.warn(
                f"resuming {self.path} written by {manifest.get('code_version')!r} with {self.code_version!r}; "
                "each chunk records its own code version",
                stacklevel=3,
            )
        self._remove_temp_files()
        kept, dropped = [], []
        for entry in manifest["chunks"]:
            info = ChunkInfo.from_dict(entry)
            file = self.path / info.file
            if file.is_file() and file.stat().st_size == info.size_bytes:
                kept.append(entry)
                continue
            why = "missing" if not file.is_file() else f"{file.stat().st_size} bytes, manifest says {info.size_bytes}"
            if not repair:
                raise DatasetError(
                    f"{info.file}: chunk file {why}; pass repair=True to drop it and regenerate the chunk"
                )
            if file.exists():
                os.replace(file, file.with_name(file.name + ".rejected"))
            dropped.append(info.chunk_id)
        if dropped:
            manifest["chunks"] = kept
            _replace_manifest(self.path, manifest)
            warnings.warn(f"dropped damaged chunks {dropped} from {self.path}", stacklevel=3)
        return manifest

    def _remove_temp_files(self) -> None:
        """Delete temporary files a killed writer left (never part of the dataset)."""
        for p in self.path.iterdir():
            if p.name.startswith(".") and _TMP_MARK in p.name:
                p.unlink(missing_ok=True)

    def _adopt_orphans(self) -> None:
        """Register complete chunk files that a killed writer renamed but never listed.

        Such a file was fsync'ed before its rename, so it is whole; it is adopted when its
        structure matches the schema, otherwise moved aside as ``*.rejected``.
        """
        listed = {c.file for c in self._chunks.values()}
        for p in sorted(self.path.iterdir()):
            m = _CHUNK_RE.match(p.name)
            if not m or p.name in listed:
                continue
            chunk_id = int(m.group(1))
            try:
                with h5py.File(p, "r") as h5:
                    attrs = dict(h5.attrs)
                    acc = np.asarray(h5[ACCEPT_KEY]) if ACCEPT_KEY in h5 else None
                n = int(attrs["n_samples"])
                info = ChunkInfo(
                    chunk_id=chunk_id,
                    file=p.name,
                    sha256=sha256_file(p),
                    size_bytes=p.stat().st_size,
                    n_samples=n,
                    n_accepted=int(acc.sum()) if acc is not None else n,
                    code_version=str(attrs.get("code_version", "")),
                    meta=json.loads(str(attrs.get("meta", "{}"))),
                )
                _check_chunk_file(p, info, self.schema, self._fingerprint)
            except Exception as exc:  # anything wrong: keep it out of the dataset, keep the bytes
                warnings.warn(f"{p.name} is not a valid chunk of {self.path} ({exc}); moved aside", stacklevel=3)
                os.replace(p, p.with_name(p.name + ".rejected"))
                continue
            self._register(info)

    # -- queries --------------------------------------------------------------------------
    def done_chunk_ids(self) -> set[int]:
        """Ids of the chunks already in the dataset (skip these when generating)."""
        return set(self._chunks)

    @property
    def chunks(self) -> tuple[ChunkInfo, ...]:
        """Finished chunks in id order."""
        return tuple(self._chunks[k] for k in sorted(self._chunks))

    # -- writing --------------------------------------------------------------------------
    def write_chunk(
        self,
        chunk_id: int,
        samples: Mapping[str, Any],
        *,
        if_exists: str = "skip",
        meta: Mapping[str, Any] | None = None,
    ) -> ChunkInfo:
        """Write one chunk atomically and record it in the manifest.

        Args:
            chunk_id: integer >= 0 identifying the unit of work.
            samples: ``{field: array (n, *shape)}`` with exactly the schema's fields
                (n may be 0: the chunk is then done but contributes nothing).
            if_exists: for an id that is already finished: ``"skip"`` (no-op, returns the
                existing entry; generation stays idempotent) or ``"error"``.
            meta: JSON metadata stored in the chunk's manifest entry and file.

        Returns:
            The chunk's manifest entry.

        Raises:
            SchemaMismatchError: samples do not match the schema.
            DatasetError: the chunk exists and ``if_exists="error"``.
        """
        if isinstance(chunk_id, bool) or not isinstance(chunk_id, (int, np.integer)) or chunk_id < 0:
            raise ValueError(f"chunk_id must be an integer >= 0, got {chunk_id!r}")
        if if_exists not in ("skip", "error"):
            raise ValueError(f"if_exists must be 'skip' or 'error', got {if_exists!r}")
        if self._lock_fh is None:
            raise DatasetError("the writer is closed")
        chunk_id = int(chunk_id)
        if chunk_id in self._chunks:
            if if_exists == "error":
                raise DatasetError(f"chunk {chunk_id} ({chunk_file_name(chunk_id)}) is already in {self.path}")
            return self._chunks[chunk_id]
        arrays, n = self.schema.coerce(samples)
        meta_d = json.loads(_canonical(meta or {}))
        final = self.path / chunk_file_name(chunk_id)
        tmp = _tmp_path(final)
        attrs = {
            "format": FORMAT,
            "chunk_id": chunk_id,
            "n_samples": n,
            "schema_fingerprint": self._fingerprint,
            "code_version": self.code_version,
            "meta": _canonical(meta_d),
        }
        try:
            _write_h5(tmp, arrays, attrs, self.compression)
            _fsync_file(tmp)
            info = ChunkInfo(
                chunk_id=chunk_id,
                file=final.name,
                sha256=sha256_file(tmp),
                size_bytes=tmp.stat().st_size,
                n_samples=n,
                n_accepted=int(arrays[ACCEPT_KEY].sum()) if ACCEPT_KEY in arrays else n,
                code_version=self.code_version,
                meta=meta_d,
            )
            os.replace(tmp, final)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        _fsync_dir(self.path)
        self._register(info)
        return info

    def _register(self, info: ChunkInfo) -> None:
        self._chunks[info.chunk_id] = info
        self._manifest["chunks"] = [self._chunks[k].to_dict() for k in sorted(self._chunks)]
        _replace_manifest(self.path, self._manifest)


def _diff_keys(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Dotted paths where two JSON values differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(a.keys() | b.keys()):
            out += _diff_keys(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [prefix.rstrip(".") or "<root>"]


# ---------------------------------------------------------------------------------------
# reader


class DatasetReader:
    """Read a dataset, verifying every chunk before its data is used.

    Args:
        path: dataset directory.
        verify: check each chunk's sha256 (once per reader) besides its structure.

    Attributes:
        schema, spec (dict), config (dict), code_version, chunks (ChunkInfo, id order).

    Raises:
        DatasetError: no directory or no manifest, or an unreadable/foreign manifest.
    """

    def __init__(self, path: str | os.PathLike, *, verify: bool = True):
        self.path = Path(path)
        self.verify_sha = bool(verify)
        manifest = _read_manifest(self.path)
        self._manifest = manifest
        self.schema = DatasetSchema.from_dict(manifest["schema"])
        self._fingerprint = self.schema.fingerprint()
        if manifest.get("schema_fingerprint", self._fingerprint) != self._fingerprint:
            raise DatasetError(f"{self.path / MANIFEST_NAME}: schema fingerprint does not match its schema")
        self.spec: dict[str, Any] = manifest["spec"]
        self.config: dict[str, Any] = manifest["config"]
        self.code_version: str = manifest.get("code_version", "")
        infos = [ChunkInfo.from_dict(c) for c in manifest["chunks"]]
        self.chunks: tuple[ChunkInfo, ...] = tuple(sorted(infos, key=lambda c: c.chunk_id))
        self._verified: set[int] = set()

    def __repr__(self) -> str:
        return f"DatasetReader({str(self.path)!r}, chunks={len(self.chunks)}, samples={self.n_samples})"

    @property
    def n_samples(self) -> int:
        return sum(c.n_samples for c in self.chunks)

    @property
    def n_accepted(self) -> int:
        return sum(c.n_accepted for c in self.chunks)

    def constant(self, name: str) -> Any:
        """A schema constant; numeric lists come back as numpy arrays (e.g. ``s_grid``)."""
        if name not in self.schema.constants:
            raise KeyError(f"no constant {name!r}; constants are: {', '.join(self.schema.constants)}")
        value = self.schema.constants[name]
        if isinstance(value, list) and value and all(isinstance(v, (int, float)) for v in value):
            return np.asarray(value, dtype=float)
        return value

    def snake_spec(self) -> Any:
        """The robot as a `SnakeSpec` (rebuilt from the manifest)."""
        return SnakeSpec.from_dict(self.spec)

    def verify(self) -> None:
        """Check every chunk (sha256 if enabled, attributes, shapes); raise on the first bad one."""
        for info in self.chunks:
            self._check(info)

    def _check(self, info: ChunkInfo) -> Path:
        file = self.path / info.file
        if info.chunk_id in self._verified:
            return file
        if not file.is_file():
            raise DatasetError(f"{info.file}: chunk file is missing from {self.path}")
        if self.verify_sha:
            size = file.stat().st_size
            if size != info.size_bytes:
                raise DatasetError(f"{info.file}: truncated or altered ({size} bytes, manifest says {info.size_bytes})")
            if sha256_file(file) != info.sha256:
                raise DatasetError(f"{info.file}: sha256 does not match the manifest (corrupt chunk)")
        _check_chunk_file(file, info, self.schema, self._fingerprint)
        self._verified.add(info.chunk_id)
        return file

    def _keys(self, keys: Iterable[str] | None) -> list[str]:
        if keys is None:
            return list(self.schema.names)
        keys = [keys] if isinstance(keys, str) else list(keys)
        for k in keys:
            self.schema[k]  # KeyError naming the valid fields
        return keys

    def chunk_arrays(self, chunk_id: int, keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        """All samples of one chunk (accepted or not), verified first."""
        by_id = {c.chunk_id: c for c in self.chunks}
        if chunk_id not in by_id:
            raise KeyError(f"no chunk {chunk_id} in {self.path}")
        return self._read(by_id[chunk_id], self._keys(keys), accepted_only=False)

    def _read(self, info: ChunkInfo, keys: list[str], *, accepted_only: bool) -> dict[str, np.ndarray]:
        file = self._check(info)
        try:
            with h5py.File(file, "r") as h5:
                mask = np.asarray(h5[ACCEPT_KEY], dtype=bool) if accepted_only else None
                out = {}
                for k in keys:
                    arr = np.asarray(h5[k])
                    out[k] = arr[mask] if mask is not None else arr
        except Exception as exc:
            raise DatasetError(f"{info.file}: failed to read ({type(exc).__name__}: {exc})") from exc
        return out

    def iter_chunks(
        self, keys: Iterable[str] | None = None, *, accepted_only: bool = True
    ) -> Iterator[tuple[ChunkInfo, dict[str, np.ndarray]]]:
        """Yield ``(chunk, arrays)`` per chunk in id order (memory-friendly streaming)."""
        keys = self._keys(keys)
        if accepted_only and self.schema.get(ACCEPT_KEY) is None:
            raise ValueError(f"accepted_only=True needs an {ACCEPT_KEY!r} field; this schema has none")
        for info in self.chunks:
            yield info, self._read(info, keys, accepted_only=accepted_only)

    def arrays(self, keys: Iterable[str] | None = None, *, accepted_only: bool = True) -> dict[str, np.ndarray]:
        """Concatenate fields over all chunks (in chunk-id order).

        Args:
            keys: field names (default: all).
            accepted_only: keep only samples whose ``accepted`` flag is true.

        Returns:
            ``{key: array (n, *shape)}`` in the schema dtypes.

        Raises:
            DatasetError: a chunk is missing, corrupt (sha256), truncated or inconsistent
                with the schema; the message names the chunk file.
        """
        keys = self._keys(keys)
        parts: dict[str, list[np.ndarray]] = {k: [] for k in keys}
        for _, arrs in self.iter_chunks(keys, accepted_only=accepted_only):
            for k in keys:
                parts[k].append(arrs[k])
        out = {}
        for k in keys:
            f = self.schema[k]
            out[k] = np.concatenate(parts[k]) if parts[k] else np.zeros((0, *f.shape), dtype=f.dtype)
        return out


# ---------------------------------------------------------------------------------------
# merging


def merge_datasets(
    paths: Sequence[str | os.PathLike],
    out: str | os.PathLike,
    *,
    code_version: str | None = None,
    compression: str | None = "gzip",
) -> DatasetReader:
    """Concatenate datasets with one schema and spec (e.g. DAgger rounds) into ``out``.

    Every sample is kept (accepted or not); chunks are renumbered 0, 1, ... in input
    order and each records its source (``meta.source``, ``meta.source_chunk``). The merged
    config lists the inputs with their configs and code versions. Inputs are verified
    while copying. A merge interrupted part way is resumed by calling it again with the
    same arguments.

    Args:
        paths: input dataset directories (at least one).
        out: output directory (new, or a previous interrupted merge of the same inputs).

    Returns:
        A reader on the merged dataset.

    Raises:
        DatasetError / SchemaMismatchError: an input is damaged, or schemas/specs differ.
    """
    if len(paths) == 0:
        raise ValueError("paths must name at least one dataset")
    readers = [DatasetReader(p) for p in paths]
    first = readers[0]
    for r in readers[1:]:
        if r.schema.fingerprint() != first.schema.fingerprint():
            raise SchemaMismatchError(
                f"cannot merge {r.path} into {first.path}: " + "; ".join(r.schema.diff(first.schema))
            )
        if r.spec != first.spec:
            raise DatasetError(
                f"cannot merge {r.path}: robot spec differs from {first.path} "
                f"(in: {', '.join(_diff_keys(first.spec, r.spec))})"
            )
    config = {
        "merged_from": [
            {"path": str(Path(r.path).resolve()), "config": r.config, "code_version": r.code_version}
            for r in readers
        ]
    }
    with DatasetWriter(
        out, schema=first.schema, spec=first.spec, config=config, code_version=code_version, compression=compression
    ) as writer:
        new_id = 0
        for r in readers:
            for info in r.chunks:
                if new_id not in writer.done_chunk_ids():
                    meta = {"source": str(Path(r.path).resolve()), "source_chunk": info.chunk_id}
                    writer.write_chunk(new_id, r.chunk_arrays(info.chunk_id), meta=meta)
                new_id += 1
    return DatasetReader(out)
