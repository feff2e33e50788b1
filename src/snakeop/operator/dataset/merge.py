"""`merge_datasets`: concatenate datasets with one schema and spec (e.g. DAgger rounds)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from snakeop.operator.dataset.reader import DatasetReader
from snakeop.operator.dataset.schema import DatasetError, SchemaMismatchError
from snakeop.operator.dataset.writer import DatasetWriter, _diff_keys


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
