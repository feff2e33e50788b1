"""Tests for snakeop.operator.dataset: round trip, validation, corruption, kill-and-resume, merge."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from snakeop.core.contract import Observation
from snakeop.core.spec import SnakeSpec
from snakeop.operator.dataset import (
    ACCEPT_KEY,
    MANIFEST_NAME,
    TARGET_ROWS,
    DatasetError,
    DatasetReader,
    DatasetSchema,
    DatasetWriter,
    FieldSpec,
    SchemaMismatchError,
    chunk_file_name,
    merge_datasets,
    observation_window,
    stack_samples,
    target_field_schema,
)

SPEC = SnakeSpec()
W, S = 3, 6
S_GRID = np.linspace(0.0, 1.0, S)
CONFIG = {"n_chunks": 6, "samples_per_chunk": 4, "teacher": {"horizon": 20}}
CODE = "snakeop test"


def small_schema(window_ticks: int = W) -> DatasetSchema:
    return target_field_schema(SPEC, window_ticks=window_ticks, s_grid=S_GRID, baseline_names=("serpenoid", "impedance"))


def make_samples(schema: DatasetSchema, chunk_id: int, n: int = 4) -> dict[str, np.ndarray]:
    """Deterministic samples for one chunk, in the caller's (often wider) dtypes."""
    rng = np.random.default_rng(1000 + chunk_id)
    out = {}
    for f in schema.fields:
        shape = (n, *f.shape)
        if f.dtype == "bool":
            out[f.name] = rng.random(shape) < 0.6
        elif f.dtype.startswith("S"):
            out[f.name] = np.array([f"c{chunk_id}s{i}" for i in range(n)])  # unicode in, bytes stored
        elif f.dtype.startswith("int"):
            out[f.name] = rng.integers(-3, 50, shape)  # int64 in
        else:
            out[f.name] = rng.standard_normal(shape)  # float64 in
    out["dagger_round"] = np.full(n, chunk_id % 2)
    return out


def expected(schema: DatasetSchema, chunk_ids, n: int = 4, accepted_only: bool = False) -> dict[str, np.ndarray]:
    """Independent reference: numpy casts of the generated samples, concatenated by id."""
    parts = [make_samples(schema, c, n) for c in chunk_ids]
    out = {}
    for f in schema.fields:
        arrs = [p[f.name] for p in parts]
        if f.dtype.startswith("S"):
            arrs = [np.array([s.encode() for s in a], dtype=f.dtype) for a in arrs]
        else:
            arrs = [a.astype(f.dtype) for a in arrs]
        cat = np.concatenate(arrs)
        if accepted_only:
            cat = cat[np.concatenate([p[ACCEPT_KEY] for p in parts])]
        out[f.name] = cat
    return out


def assert_arrays_equal(got, want):
    assert set(got) == set(want)
    for k in want:
        assert got[k].dtype == want[k].dtype, k
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)


def new_writer(path, **kw):
    kw.setdefault("schema", small_schema())
    kw.setdefault("spec", SPEC)
    kw.setdefault("config", CONFIG)
    kw.setdefault("code_version", CODE)
    return DatasetWriter(path, **kw)


# ------------------------------------------------------------------------------ schema


def test_standard_schema_shapes_follow_the_spec():
    schema = small_schema()
    nj, nl, ns = SPEC.n_joints, SPEC.n_links, len(SPEC.strip_names)
    assert schema["obs_q"].shape == (W, nj) and schema["obs_current"].shape == (W, nj)
    assert schema["obs_accel"].shape == (W, nl, 3)
    assert schema["obs_pressure"].shape == (W, ns)
    assert schema["obs_module_ok"].shape == (W, nl) and schema["obs_module_ok"].dtype == "bool"
    assert schema["target_u"].shape == (len(TARGET_ROWS), S)
    assert schema["check_progress_baseline_m"].shape == (2,)
    assert schema.constants["s_grid"] == S_GRID.tolist()
    assert schema.constants["strip_names"] == list(SPEC.strip_names)
    assert DatasetSchema.from_dict(json.loads(json.dumps(schema.to_dict()))) == schema


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"window_ticks": 0, "s_grid": S_GRID}, "window_ticks must be an integer >= 1"),
        ({"window_ticks": 2, "s_grid": [0.0, 0.5, 0.4]}, "s_grid must be a strictly increasing"),
        ({"window_ticks": 2, "s_grid": [0.0, 1.5]}, "s_grid must be a strictly increasing"),
        ({"window_ticks": 2, "s_grid": S_GRID, "baseline_names": ("a", "a")}, "baseline_names must be"),
    ],
)
def test_standard_schema_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        target_field_schema(SPEC, **kwargs)


def test_field_spec_validation():
    with pytest.raises(ValueError, match="dtype must be"):
        FieldSpec("x", "complex64")
    with pytest.raises(ValueError, match="shape entries must be integers >= 1"):
        FieldSpec("x", "float32", (0,))
    with pytest.raises(ValueError, match="identifier"):
        FieldSpec("bad name", "float32")
    with pytest.raises(ValueError, match="duplicate field names: x"):
        DatasetSchema((FieldSpec("x", "float32"), FieldSpec("x", "int32")))
    with pytest.raises(ValueError, match="must be a scalar bool"):
        DatasetSchema((FieldSpec(ACCEPT_KEY, "int32"),))


# --------------------------------------------------------------------------- round trip


def test_round_trip_out_of_order_chunks(tmp_path):
    schema = small_schema()
    with new_writer(tmp_path / "ds", schema=schema) as w:
        for cid in (2, 0, 1):
            info = w.write_chunk(cid, make_samples(schema, cid), meta={"seeds": [cid, cid + 10]})
            assert info.file == chunk_file_name(cid)
            assert info.n_accepted == int(make_samples(schema, cid)[ACCEPT_KEY].sum())
        assert w.done_chunk_ids() == {0, 1, 2}
    r = DatasetReader(tmp_path / "ds")
    assert [c.chunk_id for c in r.chunks] == [0, 1, 2]
    assert r.chunks[1].meta == {"seeds": [1, 11]}
    assert r.n_samples == 12
    assert_arrays_equal(r.arrays(accepted_only=False), expected(schema, [0, 1, 2]))
    assert_arrays_equal(r.arrays(accepted_only=True), expected(schema, [0, 1, 2], accepted_only=True))
    assert r.n_accepted == len(r.arrays([ACCEPT_KEY])[ACCEPT_KEY])
    sub = r.arrays(["target_u", "ctx_fixture"], accepted_only=False)
    assert set(sub) == {"target_u", "ctx_fixture"} and sub["target_u"].shape == (12, 3, S)
    np.testing.assert_array_equal(r.constant("s_grid"), S_GRID)
    assert r.constant("target_rows") == list(TARGET_ROWS)
    assert r.snake_spec() == SPEC
    assert r.config == CONFIG and r.code_version == CODE
    with pytest.raises(KeyError, match="no field 'nope'"):
        r.arrays(["nope"])


def test_empty_chunk_marks_work_done(tmp_path):
    schema = small_schema()
    with new_writer(tmp_path / "ds", schema=schema) as w:
        w.write_chunk(0, stack_samples([], schema))
        w.write_chunk(1, make_samples(schema, 1))
    r = DatasetReader(tmp_path / "ds")
    assert r.chunks[0].n_samples == 0
    assert_arrays_equal(r.arrays(accepted_only=False), expected(schema, [1]))


def test_empty_dataset_reads_as_zero_length(tmp_path):
    schema = small_schema()
    new_writer(tmp_path / "ds", schema=schema).close()
    a = DatasetReader(tmp_path / "ds").arrays(["obs_accel"])
    assert a["obs_accel"].shape == (0, W, SPEC.n_links, 3) and a["obs_accel"].dtype == np.float32


def test_rewriting_a_finished_chunk_is_a_noop_or_an_error(tmp_path):
    schema = small_schema()
    with new_writer(tmp_path / "ds", schema=schema) as w:
        first = w.write_chunk(0, make_samples(schema, 0))
        again = w.write_chunk(0, make_samples(schema, 5))  # different data, same id
        assert again == first
        with pytest.raises(DatasetError, match="chunk 0 .*already in"):
            w.write_chunk(0, make_samples(schema, 0), if_exists="error")
    assert_arrays_equal(DatasetReader(tmp_path / "ds").arrays(accepted_only=False), expected(schema, [0]))


def test_stack_samples_and_observation_window():
    schema = small_schema()
    chunk = make_samples(schema, 7, n=2)
    records = [{k: v[i] for k, v in chunk.items()} for i in range(2)]
    stacked = stack_samples(records, schema)
    for k in chunk:
        np.testing.assert_array_equal(stacked[k], chunk[k])
    with pytest.raises(SchemaMismatchError, match="unknown fields: extra"):
        stack_samples([{**records[0], "extra": 1}], schema)

    nj, nl, ns = SPEC.n_joints, SPEC.n_links, len(SPEC.strip_names)
    obs = [
        Observation(
            t=0.0125 * k,
            q=np.full(nj, k, float),
            qd=np.full(nj, -k, float),
            current=np.full(nj, 0.1 * k),
            accel=np.full((nl, 3), 9.81),
            pressure=np.full(ns, float(k)),
            module_ok=np.ones(nl, bool),
        )
        for k in range(W)
    ]
    win = observation_window(obs)
    assert win["obs_q"].shape == (W, nj) and win["obs_accel"].shape == (W, nl, 3)
    np.testing.assert_array_equal(win["obs_q"][:, 0], np.arange(W))
    np.testing.assert_allclose(win["obs_t"], 0.0125 * np.arange(W))
    # a window is one sample: it drops straight into a record
    record = {k: v[0] for k, v in chunk.items()} | win
    assert stack_samples([record], schema)["obs_pressure"].shape == (1, W, ns)


# --------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda s: s.pop("target_u"), "missing fields: target_u"),
        (lambda s: s.update(bogus=np.zeros(4)), "unknown fields: bogus"),
        (lambda s: s.update(target_u=np.zeros((4, 3, S + 1))), r"field 'target_u': expected shape \(n, 3, 6\)"),
        (lambda s: s.update(ctx_time_s=np.zeros(5)), "has 5 samples"),
        (lambda s: s.update(solver_iterations=np.ones(4) * 2.5), "cannot store float64 as int32"),
        (lambda s: s.update(solver_iterations=np.full(4, 2**40)), "outside the range of int32"),
        (lambda s: s.update(accepted=np.ones(4)), "cannot store float64 as bool"),
        (lambda s: s.update(ctx_fixture=np.array(["x" * 17] * 4)), "longer than the schema's 16 bytes"),
        (lambda s: s.update(ctx_fixture=np.array(["κ"] * 4)), "must be ASCII"),
    ],
)
def test_samples_not_matching_the_schema_are_rejected(tmp_path, mutate, match):
    schema = small_schema()
    samples = make_samples(schema, 0)
    mutate(samples)
    with new_writer(tmp_path / "ds", schema=schema) as w:
        with pytest.raises(SchemaMismatchError, match=match):
            w.write_chunk(0, samples)
        assert w.done_chunk_ids() == set()
    assert [p.name for p in (tmp_path / "ds").iterdir() if p.suffix == ".h5" or ".tmp." in p.name] == []


# ------------------------------------------------------------------------------ resume


def test_resume_keeps_chunks_and_checks_schema_spec_config(tmp_path):
    schema = small_schema()
    path = tmp_path / "ds"
    with new_writer(path, schema=schema) as w:
        w.write_chunk(0, make_samples(schema, 0))
        w.write_chunk(1, make_samples(schema, 1))
    with new_writer(path, schema=schema) as w:
        assert w.done_chunk_ids() == {0, 1}
        w.write_chunk(2, make_samples(schema, 2))
    assert_arrays_equal(DatasetReader(path).arrays(accepted_only=False), expected(schema, [0, 1, 2]))

    with pytest.raises(SchemaMismatchError, match=r"schema mismatch .*field 'obs_q': float32\[4, 15\] vs float32\[3, 15\]"):
        new_writer(path, schema=small_schema(window_ticks=4))
    with pytest.raises(DatasetError, match=r"config mismatch .*differs in: teacher.horizon"):
        new_writer(path, schema=schema, config={**CONFIG, "teacher": {"horizon": 30}})
    with pytest.raises(DatasetError, match=r"spec mismatch .*differs in: link_mass_kg"):
        new_writer(path, schema=schema, spec=SnakeSpec(link_mass_kg=0.4))
    with pytest.raises(DatasetError, match="already exists .*resume=True"):
        new_writer(path, schema=schema, resume=False)
    with pytest.warns(UserWarning, match="resuming .* written by 'snakeop test'"):
        new_writer(path, schema=schema, code_version="snakeop other").close()


def test_second_writer_is_locked_out(tmp_path):
    with new_writer(tmp_path / "ds"):
        with pytest.raises(DatasetError, match="another process is writing"):
            new_writer(tmp_path / "ds")
    new_writer(tmp_path / "ds").close()  # released on close


def test_missing_chunk_on_resume_needs_repair(tmp_path):
    schema = small_schema()
    path = tmp_path / "ds"
    with new_writer(path, schema=schema) as w:
        for cid in range(3):
            w.write_chunk(cid, make_samples(schema, cid))
    (path / chunk_file_name(1)).unlink()
    with pytest.raises(DatasetError, match="chunk_00001.h5: chunk file missing; pass repair=True"):
        new_writer(path, schema=schema)
    with pytest.warns(UserWarning, match=r"dropped damaged chunks \[1\]"):
        with new_writer(path, schema=schema, repair=True) as w:
            assert w.done_chunk_ids() == {0, 2}
            w.write_chunk(1, make_samples(schema, 1))
    assert_arrays_equal(DatasetReader(path).arrays(accepted_only=False), expected(schema, [0, 1, 2]))


_CHILD = textwrap.dedent(
    """
    import sys, time, pathlib
    sys.path.insert(0, {tests_dir!r})
    import h5py
    import snakeop.operator.dataset.files as ds
    from test_dataset import new_writer, make_samples, small_schema

    path, mode, signal_file = sys.argv[1], sys.argv[2], pathlib.Path(sys.argv[3])

    def stall():
        signal_file.write_text("stalled")
        time.sleep(120)

    def partial_h5(tmp, arrays, attrs, compression):
        # start the chunk file for real, stop half way through its fields
        with h5py.File(tmp, "w") as h5:
            for i, (name, arr) in enumerate(arrays.items()):
                if i == len(arrays) // 2:
                    h5.flush()
                    stall()
                h5.create_dataset(name, data=arr)

    schema = small_schema()
    w = new_writer(path, schema=schema)
    for cid in range(6):
        if cid == 3:
            if mode == "h5":
                ds._write_h5 = partial_h5
            elif mode == "fsync":
                ds._fsync_file = lambda p: stall()
            elif mode == "manifest":
                ds._replace_manifest = lambda d, m: stall()
        w.write_chunk(cid, make_samples(schema, cid))
    """
)


@pytest.mark.parametrize("mode", ["h5", "fsync", "manifest"])
def test_sigkill_mid_write_then_resume_without_duplicates(tmp_path, mode):
    """A writer SIGKILLed while writing chunk 3 keeps chunks 0-2; resume finishes 3-5 once."""
    path, signal_file = tmp_path / "ds", tmp_path / "stalled"
    script = tmp_path / "child.py"
    script.write_text(_CHILD.format(tests_dir=str(Path(__file__).resolve().parent)))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, str(script), str(path), mode, str(signal_file)], env=env)
    try:
        deadline = time.monotonic() + 90
        while not signal_file.exists():
            assert proc.poll() is None, "child exited before stalling"
            assert time.monotonic() < deadline, "child never reached chunk 3"
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL

    listed = [c["chunk_id"] for c in json.loads((path / MANIFEST_NAME).read_text())["chunks"]]
    assert listed == [0, 1, 2]
    leftovers = sorted(p.name for p in path.iterdir() if ".tmp." in p.name)
    if mode == "manifest":  # renamed into place, never listed
        assert leftovers == [] and (path / chunk_file_name(3)).is_file()
    else:  # died before the rename: only a temp file
        assert leftovers == [f".{chunk_file_name(3)}.tmp.{proc.pid}"]
        assert not (path / chunk_file_name(3)).exists()
    with pytest.raises(KeyError, match="no chunk 3"):  # whatever chunk 3 left is no dataset member
        DatasetReader(path).chunk_arrays(3)

    schema = small_schema()
    with new_writer(path, schema=schema) as w:
        done = w.done_chunk_ids()
        assert done == ({0, 1, 2, 3} if mode == "manifest" else {0, 1, 2})
        assert not any(".tmp." in p.name for p in path.iterdir())
        for cid in range(6):
            if cid not in done:
                w.write_chunk(cid, make_samples(schema, cid))
    r = DatasetReader(path)
    assert [c.chunk_id for c in r.chunks] == list(range(6))
    assert r.n_samples == 24
    assert_arrays_equal(r.arrays(accepted_only=False), expected(schema, range(6)))


# -------------------------------------------------------------------------- corruption


def _three_chunks(path):
    schema = small_schema()
    with new_writer(path, schema=schema) as w:
        for cid in range(3):
            w.write_chunk(cid, make_samples(schema, cid))
    return path / chunk_file_name(1)


def test_corrupt_chunk_is_named(tmp_path):
    victim = _three_chunks(tmp_path / "ds")
    data = bytearray(victim.read_bytes())
    data[len(data) // 2] ^= 0xFF
    victim.write_bytes(bytes(data))
    r = DatasetReader(tmp_path / "ds")
    with pytest.raises(DatasetError, match=r"chunk_00001\.h5: sha256 does not match"):
        r.arrays()
    r.chunk_arrays(0)  # the healthy chunks still read
    with pytest.raises(DatasetError, match=r"chunk_00001\.h5"):
        r.verify()


@pytest.mark.parametrize("verify", [True, False])
def test_truncated_chunk_is_named(tmp_path, verify):
    victim = _three_chunks(tmp_path / "ds")
    data = victim.read_bytes()
    victim.write_bytes(data[: len(data) // 3])
    with pytest.raises(DatasetError, match=r"chunk_00001\.h5"):
        DatasetReader(tmp_path / "ds", verify=verify).arrays()


def test_chunk_with_wrong_shapes_is_named(tmp_path):
    """A chunk whose contents disagree with the schema fails even when sha256 is skipped."""
    victim = _three_chunks(tmp_path / "ds")
    with h5py.File(victim, "r+") as h5:
        del h5["target_u"]
        h5.create_dataset("target_u", data=np.zeros((4, 3, S + 2), np.float32))
    with pytest.raises(SchemaMismatchError, match=r"chunk_00001\.h5: field 'target_u' is float32\(4, 3, 8\)"):
        DatasetReader(tmp_path / "ds", verify=False).arrays(["ctx_time_s"])


def test_missing_chunk_file_and_missing_manifest(tmp_path):
    victim = _three_chunks(tmp_path / "ds")
    victim.unlink()
    with pytest.raises(DatasetError, match=r"chunk_00001\.h5: chunk file is missing"):
        DatasetReader(tmp_path / "ds").arrays()
    (tmp_path / "ds" / MANIFEST_NAME).unlink()
    with pytest.raises(DatasetError, match="no manifest.json in .*generation never started"):
        DatasetReader(tmp_path / "ds")
    with pytest.raises(DatasetError, match="directory does not exist"):
        DatasetReader(tmp_path / "nowhere")


def test_orphan_chunk_from_another_schema_is_rejected(tmp_path):
    schema = small_schema()
    other = small_schema(window_ticks=4)
    with DatasetWriter(tmp_path / "other", schema=other, spec=SPEC, config=CONFIG, code_version=CODE) as w:
        w.write_chunk(5, make_samples(other, 5))
    with new_writer(tmp_path / "ds", schema=schema) as w:
        w.write_chunk(0, make_samples(schema, 0))
    os.replace(tmp_path / "other" / chunk_file_name(5), tmp_path / "ds" / chunk_file_name(5))
    with pytest.warns(UserWarning, match="chunk_00005.h5 is not a valid chunk"):
        with new_writer(tmp_path / "ds", schema=schema) as w:
            assert w.done_chunk_ids() == {0}
    assert (tmp_path / "ds" / (chunk_file_name(5) + ".rejected")).is_file()


# ------------------------------------------------------------------------------- merge


def test_merge_dagger_rounds(tmp_path):
    schema = small_schema()
    for name, ids in (("r0", [0, 1]), ("r1", [4])):
        with new_writer(tmp_path / name, schema=schema, config={**CONFIG, "round": name}) as w:
            for cid in ids:
                w.write_chunk(cid, make_samples(schema, cid))
    merged = merge_datasets([tmp_path / "r0", tmp_path / "r1"], tmp_path / "all", code_version=CODE)
    assert [c.chunk_id for c in merged.chunks] == [0, 1, 2]
    assert merged.chunks[2].meta == {"source": str((tmp_path / "r1").resolve()), "source_chunk": 4}
    assert [m["config"]["round"] for m in merged.config["merged_from"]] == ["r0", "r1"]
    assert_arrays_equal(merged.arrays(accepted_only=False), expected(schema, [0, 1, 4]))
    np.testing.assert_array_equal(merged.arrays(["dagger_round"], accepted_only=False)["dagger_round"], [0] * 4 + [1] * 4 + [0] * 4)
    again = merge_datasets([tmp_path / "r0", tmp_path / "r1"], tmp_path / "all", code_version=CODE)  # idempotent
    assert again.chunks == merged.chunks


def test_merge_refuses_different_schemas(tmp_path):
    a, b = small_schema(), small_schema(window_ticks=4)
    for name, schema in (("a", a), ("b", b)):
        with DatasetWriter(tmp_path / name, schema=schema, spec=SPEC, config=CONFIG, code_version=CODE) as w:
            w.write_chunk(0, make_samples(schema, 0))
    with pytest.raises(SchemaMismatchError, match="cannot merge .*field 'obs_q'"):
        merge_datasets([tmp_path / "a", tmp_path / "b"], tmp_path / "out")
    assert not (tmp_path / "out").exists()
