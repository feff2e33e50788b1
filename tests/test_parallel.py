"""Tests for snakeop.experiments.parallel: local (inline and process pool) and Ray backends."""

from __future__ import annotations

import io
import os
import pickle
import threading
import time

import numpy as np
import pytest

from snakeop.experiments.parallel import (
    THREAD_ENV_VARS,
    Backend,
    LocalBackend,
    RayBackend,
    TaskError,
    TextProgress,
    make_backend,
    make_progress,
    task_label,
)

# Task functions live at module level: spawned workers import them by reference.


def square_task(task: dict) -> dict:
    """Echo the task id with an array result that depends on a per-task seed."""
    rng = np.random.default_rng(task["seed"])
    x = rng.standard_normal(task["n"])
    return {"task_id": task["task_id"], "sumsq": float(x @ x), "x": x}


def failing_task(task: dict) -> dict:
    if task["task_id"] == 3:
        raise ValueError("solver diverged at the wall")
    return {"task_id": task["task_id"]}


def env_task(task: dict) -> dict:
    import torch

    return {
        "task_id": task["task_id"],
        "pid": os.getpid(),
        "env": {var: os.environ.get(var) for var in THREAD_ENV_VARS},
        "torch_threads": torch.get_num_threads(),
    }


def marker_task(task: dict) -> dict:
    """Leave a file saying the task started, then take a while."""
    import time

    open(os.path.join(task["dir"], f"started_{task['task_id']}"), "w").close()
    time.sleep(0.3)
    return {"task_id": task["task_id"]}


def _tasks(n: int = 8) -> list[dict]:
    return [{"task_id": i, "seed": 100 + i, "n": 5 + i} for i in range(n)]


def _reference(tasks: list[dict]) -> dict[int, float]:
    """Independent serial computation of the expected results."""
    out = {}
    for t in tasks:
        x = np.random.default_rng(t["seed"]).standard_normal(t["n"])
        out[t["task_id"]] = float(np.sum(x * x))
    return out


@pytest.fixture(scope="module")
def pool2():
    backend = LocalBackend(workers=2)
    yield backend
    backend.close()


@pytest.mark.parametrize("workers", [1, 2])
def test_local_results_match_serial_reference(workers, pool2):
    backend = pool2 if workers == 2 else LocalBackend(workers=1)
    assert isinstance(backend, Backend)
    tasks = _tasks(9)
    results = list(backend.map_unordered(square_task, tasks))
    assert sorted(r["task_id"] for r in results) == list(range(9))
    ref = _reference(tasks)
    for r in results:
        assert r["sumsq"] == pytest.approx(ref[r["task_id"]], rel=1e-12)
        assert r["x"].shape == (5 + r["task_id"],)


def test_pool_uses_separate_processes_with_single_thread_numerics(pool2):
    results = list(pool2.map_unordered(env_task, [{"task_id": i} for i in range(4)]))
    assert all(r["pid"] != os.getpid() for r in results)
    for r in results:
        assert r["env"] == {var: "1" for var in THREAD_ENV_VARS}
        assert r["torch_threads"] == 1


def test_inline_runs_in_caller_without_touching_its_environment():
    before = {var: os.environ.get(var) for var in THREAD_ENV_VARS}
    results = list(LocalBackend(workers=1).map_unordered(env_task, [{"task_id": 0}]))
    assert results[0]["pid"] == os.getpid()
    assert {var: os.environ.get(var) for var in THREAD_ENV_VARS} == before


@pytest.mark.parametrize("workers", [1, 2])
def test_worker_exception_names_the_task(workers, pool2):
    backend = pool2 if workers == 2 else LocalBackend(workers=1)
    with pytest.raises(TaskError) as info:
        list(backend.map_unordered(failing_task, [{"task_id": i} for i in range(6)]))
    err = info.value
    assert err.index == 3 and err.label == "task_id=3"
    assert "task 3 (task_id=3)" in str(err) and "solver diverged at the wall" in str(err)
    assert isinstance(err.__cause__, ValueError)


def test_pool_still_usable_after_a_task_error(pool2):
    with pytest.raises(TaskError):
        list(pool2.map_unordered(failing_task, [{"task_id": 3}]))
    assert [r["task_id"] for r in pool2.map_unordered(failing_task, [{"task_id": 1}])] == [1]


def test_inline_pickle_check_rejects_what_processes_would_reject():
    with pytest.raises(TaskError) as info:
        list(LocalBackend(workers=1).map_unordered(lambda t: t, [1]))
    assert isinstance(info.value.__cause__, (pickle.PicklingError, AttributeError))
    # with the check off, the same lambda runs inline
    assert list(LocalBackend(workers=1, check_picklable=False).map_unordered(lambda t: 2 * t, [1, 2])) == [2, 4]


def make_lock(_task):
    return threading.Lock()


@pytest.mark.parametrize("workers", [1, 2])
def test_unpicklable_result_is_reported_per_task(workers, pool2):
    backend = pool2 if workers == 2 else LocalBackend(workers=1)
    with pytest.raises(TaskError) as info:
        list(backend.map_unordered(make_lock, [{"task_id": 5}]))
    assert info.value.label == "task_id=5" and "pickle" in str(info.value)


def test_progress_callable_sees_every_completion(pool2):
    calls = []
    list(pool2.map_unordered(square_task, _tasks(5), progress=lambda d, t: calls.append((d, t))))
    assert calls == [(k, 5) for k in range(1, 6)]


def test_closing_the_iterator_early_cancels_the_rest():
    calls = []
    it = LocalBackend(workers=1).map_unordered(square_task, _tasks(6), progress=lambda d, t: calls.append(d))
    first = next(it)
    it.close()
    assert first["task_id"] == 0 and calls == [1]


def test_keyboard_interrupt_cancels_pending_tasks(tmp_path):
    backend = LocalBackend(workers=2)
    pool = backend._executor()
    tasks = [{"task_id": i, "dir": str(tmp_path)} for i in range(20)]

    def interrupt(done, total):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        list(backend.map_unordered(marker_task, tasks, progress=interrupt))
    assert backend._pool is None  # dropped, the next call starts a fresh pool
    pool.shutdown(wait=True)  # let already dispatched tasks finish; cancelled ones never start
    started = len(list(tmp_path.glob("started_*")))
    # 2 running + at most a few already handed to the workers' call queue, never all 20
    assert 2 <= started <= 6
    assert [r["task_id"] for r in backend.map_unordered(failing_task, [{"task_id": 0}])] == [0]
    backend.close()


def test_forkserver_start_method():
    with LocalBackend(workers=2, start_method="forkserver") as backend:
        got = {r["task_id"]: r["sumsq"] for r in backend.map_unordered(square_task, _tasks(3))}
    assert got == pytest.approx(_reference(_tasks(3)), rel=1e-12)


def test_text_progress_eta_extrapolates_mean_task_time():
    now = [10.0]
    stream = io.StringIO()
    meter = TextProgress(stream=stream, min_interval_s=0.0, clock=lambda: now[0], desc="solves")
    now[0] = 14.0  # 4 s for the first 2 of 10 tasks -> 2 s each, 8 left -> 16 s
    assert meter.eta_s(2, 10) == pytest.approx(16.0)
    meter(2, 10)
    assert stream.getvalue().strip() == "solves: 2/10 (20%) elapsed 0:00:04 eta 0:00:16"
    assert meter.eta_s(0, 10) == float("inf")


def test_text_progress_rate_limits_but_prints_the_last_line():
    now = [0.0]
    stream = io.StringIO()
    meter = TextProgress(stream=stream, min_interval_s=5.0, clock=lambda: now[0])
    for done in range(1, 5):
        now[0] += 1.0
        meter(done, 4)
    lines = stream.getvalue().strip().splitlines()
    assert len(lines) == 2 and lines[0].startswith("tasks: 1/4") and lines[1].startswith("tasks: 4/4")


def test_tqdm_progress_counts_tasks(capsys):
    meter = make_progress("tqdm", 3)
    for d in (1, 2, 3):
        meter.update(d)
    assert meter._bar.n == 3
    meter.close()


def test_task_label_forms():
    assert task_label({"chunk_id": 7, "seed": 1}) == "chunk_id=7"
    assert task_label({"a": 1, "b": 2}) == "dict with keys a, b"
    long = task_label("x" * 500)
    assert len(long) == 120 and long.endswith("...")


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"workers": 0}, "workers must be an integer >= 1"),
        ({"workers": 2.5}, "workers must be an integer >= 1"),
        ({"workers": 2, "start_method": "fork"}, "start_method must be one of spawn, forkserver"),
    ],
)
def test_local_backend_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        LocalBackend(**kwargs)


def test_make_backend_validation():
    assert isinstance(make_backend("local", workers=1), LocalBackend)
    with pytest.raises(ValueError, match="backend name must be one of local, ray"):
        make_backend("dask")
    with pytest.raises(ValueError, match="address is only valid for the 'ray' backend"):
        make_backend("local", workers=1, address="auto")
    with pytest.raises(ValueError, match="progress must be"):
        list(LocalBackend(workers=1).map_unordered(square_task, [], progress="loud"))


def test_ray_missing_gives_install_hint(monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_ray(name, *args, **kwargs):
        if name == "ray":
            raise ImportError("No module named 'ray'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    with pytest.raises(ImportError, match=r"pip install snakeop\[ray\]"):
        make_backend("ray", workers=2)


def test_ray_backend_matches_reference_and_propagates_errors():
    ray = pytest.importorskip("ray")
    if ray.is_initialized():
        ray.shutdown()
    # Ray workers import `fn` by module name: make this test module importable there.
    pythonpath = os.pathsep.join([os.path.dirname(os.path.abspath(__file__)), os.environ.get("PYTHONPATH", "")])
    backend = RayBackend(
        workers=2,
        init_kwargs={"include_dashboard": False, "runtime_env": {"env_vars": {"PYTHONPATH": pythonpath}}},
    )
    try:
        assert ray.is_initialized()
        tasks = _tasks(6)
        ref = _reference(tasks)
        results = list(backend.map_unordered(square_task, tasks, progress=None))
        assert sorted(r["task_id"] for r in results) == list(range(6))
        for r in results:
            assert r["sumsq"] == pytest.approx(ref[r["task_id"]], rel=1e-12)
        with pytest.raises(TaskError) as info:
            list(backend.map_unordered(failing_task, [{"task_id": i} for i in range(5)]))
        assert info.value.index == 3 and "solver diverged at the wall" in str(info.value)
    finally:
        backend.close()
    assert not ray.is_initialized()


def test_probe_address_fails_fast_on_a_closed_port_and_names_it():
    import socket

    from snakeop.experiments.parallel import probe_address

    with socket.socket() as s:  # a port that was free a moment ago: nothing listens there
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.perf_counter()
    with pytest.raises(ConnectionError, match=f"no Ray cluster answers at 127.0.0.1:{port}"):
        probe_address(f"127.0.0.1:{port}", timeout_s=5.0)
    assert time.perf_counter() - t0 < 5.0
    with pytest.raises(ValueError, match="host:port"):
        probe_address("localhost")
    with socket.socket() as srv:  # a listening port passes
        srv.bind(("127.0.0.1", 0))
        srv.listen()
        probe_address(f"ray://127.0.0.1:{srv.getsockname()[1]}", timeout_s=5.0)


_KILLED_CALLER = """
import os, sys, time
from snakeop.experiments.parallel import LocalBackend
from test_parallel import pid_then_sleep_task
if __name__ == "__main__":
    be = LocalBackend(workers=2)
    it = be.map_unordered(pid_then_sleep_task, [{"task_id": i, "dir": sys.argv[1]} for i in range(2)])
    next(it)  # never returns: the tasks sleep; the test kills this process with SIGKILL
"""


def pid_then_sleep_task(task: dict) -> dict:
    """Record the worker's pid, then sleep far longer than the test waits."""
    with open(os.path.join(task["dir"], f"pid_{task['task_id']}"), "w") as fh:
        fh.write(str(os.getpid()))
    time.sleep(120)
    return {"task_id": task["task_id"]}


def test_pool_workers_end_when_the_caller_is_killed(tmp_path):
    import signal
    import subprocess
    import sys

    script = tmp_path / "caller.py"
    script.write_text(_KILLED_CALLER)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([os.path.dirname(__file__), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen([sys.executable, str(script), str(tmp_path)], env=env)
    deadline = time.monotonic() + 60
    while len(list(tmp_path.glob("pid_*"))) < 2 and time.monotonic() < deadline:
        time.sleep(0.1)
    pids = [int(p.read_text()) for p in tmp_path.glob("pid_*")]
    assert len(pids) == 2
    os.kill(proc.pid, signal.SIGKILL)  # no handler runs: the pool is never shut down
    proc.wait()

    def alive(pid):
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        # a zombie (exited, not yet reaped by init) counts as gone
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"

    t0 = time.monotonic()
    while any(alive(p) for p in pids) and time.monotonic() - t0 < 10:
        time.sleep(0.1)
    assert not any(alive(p) for p in pids), "workers still running 10 s after their caller was killed"
