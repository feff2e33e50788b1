"""`DatasetWriter`: create or resume a dataset directory (single writer, advisory lock), add chunks atomically."""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Mapping
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from snakeop.core import provenance
from snakeop.core.provenance import sha256_file
from snakeop.operator.dataset import files as _files  # the write steps by module attribute (tests stall them)
from snakeop.operator.dataset.files import ChunkInfo, _check_chunk_file, _fsync_dir, _read_manifest, _tmp_path, chunk_file_name
from snakeop.operator.dataset.schema import (
    ACCEPT_KEY, DatasetError, DatasetSchema, FORMAT, MANIFEST_NAME, SCHEMA_VERSION, SchemaMismatchError,
    _CHUNK_RE, _TMP_MARK, _canonical,
)

try:  # advisory single-writer lock; not available on Windows
    import fcntl
except ImportError:  # pragma: no cover - platform dependent
    fcntl = None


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
        self.code_version = code_version if code_version is not None else provenance.code_version()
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
                _files._replace_manifest(self.path, self._manifest)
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
            _files._replace_manifest(self.path, manifest)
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
            _files._write_h5(tmp, arrays, attrs, self.compression)
            _files._fsync_file(tmp)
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
        _files._replace_manifest(self.path, self._manifest)


def _diff_keys(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Dotted paths where two JSON values differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(a.keys() | b.keys()):
            out += _diff_keys(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [prefix.rstrip(".") or "<root>"]

