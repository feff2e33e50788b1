"""`DatasetReader`: read a dataset, verifying every chunk before its data is used."""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from snakeop.core.provenance import sha256_file
from snakeop.core.spec import SnakeSpec
from snakeop.operator.dataset.files import ChunkInfo, _check_chunk_file, _read_manifest
from snakeop.operator.dataset.schema import ACCEPT_KEY, DatasetError, DatasetSchema, MANIFEST_NAME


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

