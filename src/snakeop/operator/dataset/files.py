"""Manifest and chunk files: atomic replacement, fsync, HDF5 chunk writing and structure checks."""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from snakeop.core.config import known_kwargs
from snakeop.core.errors import SpecError
from snakeop.operator.dataset.schema import (
    DatasetError, DatasetSchema, FORMAT, MANIFEST_NAME, SCHEMA_VERSION, SchemaMismatchError, _GZIP_LEVEL,
    _TMP_MARK, _plain,
)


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

