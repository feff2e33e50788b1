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

Modules: `schema` (fields, the standard target schema, stacking samples), `files`
(manifest and chunk files), `writer` (`DatasetWriter`), `reader` (`DatasetReader`),
`merge` (`merge_datasets`); everything public is re-exported here.
"""

from __future__ import annotations

from snakeop.operator.dataset.files import ChunkInfo, chunk_file_name
from snakeop.operator.dataset.merge import merge_datasets
from snakeop.operator.dataset.reader import DatasetReader
from snakeop.operator.dataset.schema import (
    ACCEPT_KEY, FORMAT, MANIFEST_NAME, SCHEMA_VERSION, TARGET_ROWS, DatasetError, DatasetSchema, FieldSpec,
    SchemaMismatchError, observation_window, stack_samples, target_field_schema,
)
from snakeop.operator.dataset.writer import DatasetWriter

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
