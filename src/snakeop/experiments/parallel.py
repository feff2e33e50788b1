"""Parallel execution backends for embarrassingly parallel work (target generation, campaigns).

One interface, two implementations:

* `LocalBackend` — a `concurrent.futures.ProcessPoolExecutor` on this machine, using the
  ``spawn`` (default) or ``forkserver`` start method: MuJoCo, CasADi/IPOPT and torch hold
  threads and native state that do not survive ``fork``. ``workers=1`` runs every task
  inline in the calling process (no subprocesses), which is what tests and debuggers want.
* `RayBackend` — Ray remote tasks, for when the work outgrows one machine
  (``ray.init(address=...)``). Ray is optional: ``pip install snakeop[ray]``.

The contract for tasks (the whole point of this module being small):

* ``fn`` is a module-level function (picklable by reference); a lambda or closure is not.
  Workers import it by module name, so its module must be importable there (part of an
  installed package; for Ray, installed on every node or shipped with ``runtime_env``).
* Every task and every result is **plain picklable data**: dicts of numpy arrays, numbers,
  strings — in particular MuJoCo models travel as MJCF strings (``Scene.xml`` /
  ``MjSpec.to_xml()``), never as ``MjModel``/``MjData`` objects. A worker rebuilds its model
  from the MJCF string (``mujoco.MjModel.from_xml_string``) and sends back arrays only.
* With ``spawn``/``forkserver`` a script that starts a pool must guard its entry point
  with ``if __name__ == "__main__":`` (workers re-import the main module).
* Results arrive in completion order, not submission order: ``fn`` should echo whatever
  identifies its task (a seed, a chunk id) in its result.
* Workers run single-threaded numerics (``OMP_NUM_THREADS=1`` and friends, torch threads 1):
  parallelism comes from processes, and oversubscribing cores with BLAS threads only slows
  every worker down.

A failing task raises `TaskError` in the caller, naming the task (its index and a short
label) and chaining the worker's exception (with the remote traceback for processes);
pending tasks are cancelled. ``KeyboardInterrupt`` cancels pending tasks as well.

Progress is pluggable and quiet by default: pass ``progress=None`` (quiet), a callable
``progress(done, total)``, ``"text"`` (a `TextProgress` line with an ETA on stderr) or
``"tqdm"`` / ``True`` (a tqdm bar, which shows its own ETA).
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
import pickle
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any, Protocol, TextIO, runtime_checkable

__all__ = [
    "Backend",
    "LocalBackend",
    "RayBackend",
    "TaskError",
    "TextProgress",
    "make_backend",
    "make_progress",
    "task_label",
    "limit_threads",
    "probe_address",
    "BACKENDS",
    "THREAD_ENV_VARS",
]

BACKENDS = ("local", "ray")
START_METHODS = ("spawn", "forkserver")

# Environment variables read by the BLAS/OpenMP runtimes numpy, scipy, CasADi/IPOPT and torch
# link against; each worker sets them to "1" before its task code imports those libraries.
THREAD_ENV_VARS = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "NUMEXPR_NUM_THREADS",
)

_LABEL_KEYS = ("task_id", "id", "chunk_id", "name", "seed")
_LABEL_MAX_CHARS = 120

ProgressArg = None | bool | str | Callable[[int, int], Any]


class TaskError(RuntimeError):
    """A task raised in a worker. ``__cause__`` is the worker's exception.

    Attributes:
        index: position of the failing task in the submitted sequence.
        label: short description of the task (see `task_label`).
    """

    def __init__(self, index: int, label: str, cause: BaseException):
        self.index = index
        self.label = label
        super().__init__(f"task {index} ({label}) failed: {type(cause).__name__}: {cause}")


@runtime_checkable
class Backend(Protocol):
    """What target generation and campaigns need from an executor."""

    def map_unordered(
        self, fn: Callable[[Any], Any], tasks: Iterable[Any], *, progress: ProgressArg = None
    ) -> Iterator[Any]:
        """Run ``fn(task)`` for every task; yield the results as they complete."""
        ...

    def close(self) -> None:
        """Release workers (idempotent)."""
        ...


# --------------------------------------------------------------------------------------
# helpers shared by the backends


def task_label(task: Any) -> str:
    """A short, human-readable identity for ``task`` used in error messages.

    Dict tasks are named by their first key among ``task_id, id, chunk_id, name, seed``;
    anything else by its ``repr`` cut to 120 characters.
    """
    if isinstance(task, dict):
        for key in _LABEL_KEYS:
            if key in task:
                return f"{key}={task[key]!r}"
        text = "dict with keys " + ", ".join(map(str, task))
    else:
        try:
            text = repr(task)
        except Exception:  # a broken __repr__ must not hide the real error
            text = f"<{type(task).__name__}>"
    return text if len(text) <= _LABEL_MAX_CHARS else text[: _LABEL_MAX_CHARS - 3] + "..."


def limit_threads() -> None:
    """Make the current (worker) process run single-threaded numerics.

    Sets `THREAD_ENV_VARS` to ``"1"`` (read by OpenMP/BLAS when the library is first
    loaded, so this must run before task code imports them) and, when torch is already
    imported, ``torch.set_num_threads(1)``. Called in every worker, never in the caller.
    """
    for var in THREAD_ENV_VARS:
        os.environ[var] = "1"
    torch = sys.modules.get("torch")
    if torch is not None and torch.get_num_threads() != 1:
        torch.set_num_threads(1)


#: how often a pool worker checks that the process that started it is alive (s)
PARENT_POLL_S = 1.0


def _exit_with_parent(parent_pid: int, poll_s: float) -> None:
    while True:
        time.sleep(poll_s)
        if os.getppid() != parent_pid:  # re-parented: the caller died (kill -9, or no handler ran)
            os._exit(1)


def init_worker(parent_pid: int | None = None, poll_s: float = PARENT_POLL_S) -> None:
    """Pool-worker initialiser: single-threaded numerics (`limit_threads`), and a daemon
    thread that ends the worker when the process that started the pool dies, however it
    dies, so a killed run leaves no worker computing into the void."""
    limit_threads()
    ppid = os.getppid() if parent_pid is None else parent_pid
    threading.Thread(target=_exit_with_parent, args=(ppid, poll_s), daemon=True,
                     name="snakeop-exit-with-parent").start()


def _run_task(fn: Callable[[Any], Any], task: Any) -> Any:
    """Worker-side wrapper: re-check thread limits (the task may have imported torch)."""
    try:
        return fn(task)
    finally:
        torch = sys.modules.get("torch")
        if torch is not None and torch.get_num_threads() != 1:
            torch.set_num_threads(1)


class TextProgress:
    """A plain text progress meter with an ETA, usable as ``progress(done, total)``.

    The ETA extrapolates the mean time per finished task: ``eta = elapsed / done *
    (total - done)`` seconds.

    Args:
        stream: where lines go (default ``sys.stderr``).
        min_interval_s: minimum seconds between printed lines (the last line always prints).
        clock: a monotonic clock in seconds (injectable for tests).
        desc: prefix of each line.
    """

    def __init__(
        self,
        *,
        stream: TextIO | None = None,
        min_interval_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
        desc: str = "tasks",
    ):
        if min_interval_s < 0:
            raise ValueError(f"min_interval_s must be >= 0, got {min_interval_s}")
        self.stream = stream
        self.min_interval_s = float(min_interval_s)
        self.clock = clock
        self.desc = desc
        self._t0 = clock()
        self._last_print = -float("inf")

    def eta_s(self, done: int, total: int) -> float:
        """Estimated seconds left after ``done`` of ``total`` tasks (inf before the first)."""
        if done <= 0:
            return float("inf")
        return (self.clock() - self._t0) / done * max(total - done, 0)

    def format(self, done: int, total: int) -> str:
        """The line printed for ``done`` of ``total`` tasks."""
        elapsed = self.clock() - self._t0
        eta = self.eta_s(done, total)
        eta_text = "?" if eta == float("inf") else _hms(eta)
        pct = 100.0 * done / total if total else 100.0
        return f"{self.desc}: {done}/{total} ({pct:.0f}%) elapsed {_hms(elapsed)} eta {eta_text}"

    def __call__(self, done: int, total: int) -> None:
        now = self.clock()
        if done < total and now - self._last_print < self.min_interval_s:
            return
        self._last_print = now
        stream = self.stream if self.stream is not None else sys.stderr
        print(self.format(done, total), file=stream, flush=True)


def _hms(seconds: float) -> str:
    seconds = int(round(seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h:d}:{m:02d}:{s:02d}"


class _Meter:
    """Adapts every accepted ``progress`` argument to ``update(done)`` / ``close()``."""

    def __init__(self, progress: ProgressArg, total: int):
        self.total = total
        self._callback: Callable[[int, int], Any] | None = None
        self._bar = None
        if progress is None or progress is False:
            pass
        elif progress is True or progress == "tqdm":
            from tqdm.auto import tqdm

            self._bar = tqdm(total=total, unit="task", dynamic_ncols=True)
        elif progress == "text":
            self._callback = TextProgress()
        elif callable(progress):
            self._callback = progress
        else:
            raise ValueError(
                f"progress must be None, True, 'tqdm', 'text' or a callable (done, total), got {progress!r}"
            )

    def update(self, done: int) -> None:
        if self._bar is not None:
            self._bar.update(done - self._bar.n)
        if self._callback is not None:
            self._callback(done, self.total)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


def make_progress(progress: ProgressArg, total: int) -> _Meter:
    """Build the progress meter for ``total`` tasks from a ``progress`` argument.

    Returns an object with ``update(done)`` and ``close()``; raises ValueError for an
    unsupported ``progress`` value.
    """
    return _Meter(progress, total)


def _check_workers(workers: int) -> int:
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    return workers


# --------------------------------------------------------------------------------------
# local process pool


class LocalBackend:
    """Run tasks in a local process pool (``workers > 1``) or inline (``workers == 1``).

    The pool is created on first use, kept across `map_unordered` calls (spawned workers
    pay the MuJoCo/torch import once) and rebuilt if a worker dies.

    Args:
        workers: number of worker processes (>= 1); default ``os.cpu_count()``.
        start_method: ``"spawn"`` (default, portable) or ``"forkserver"`` (POSIX only).
            ``fork`` is refused: MuJoCo and torch are not fork-safe once threads exist.
        check_picklable: inline mode only — pickle every task, ``fn`` and result on the
            way through, so code debugged with ``workers=1`` also works with processes.
    """

    def __init__(
        self, workers: int | None = None, *, start_method: str = "spawn", check_picklable: bool = True
    ):
        self.workers = _check_workers((os.cpu_count() or 1) if workers is None else workers)
        if start_method not in START_METHODS:
            raise ValueError(
                f"start_method must be one of {', '.join(START_METHODS)}, got {start_method!r} "
                "(fork is not safe with MuJoCo/torch threads)"
            )
        if start_method not in multiprocessing.get_all_start_methods():
            raise ValueError(f"start_method {start_method!r} is not available on this platform")
        self.start_method = start_method
        self.check_picklable = bool(check_picklable)
        self._pool: cf.ProcessPoolExecutor | None = None

    # context manager sugar
    def __enter__(self) -> "LocalBackend":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"LocalBackend(workers={self.workers}, start_method={self.start_method!r})"

    def _executor(self) -> cf.ProcessPoolExecutor:
        if self._pool is None:
            self._pool = cf.ProcessPoolExecutor(
                max_workers=self.workers,
                mp_context=multiprocessing.get_context(self.start_method),
                initializer=init_worker, initargs=(os.getpid(),),
            )
        return self._pool

    def map_unordered(
        self, fn: Callable[[Any], Any], tasks: Iterable[Any], *, progress: ProgressArg = None
    ) -> Iterator[Any]:
        """Run ``fn(task)`` for every task; yield results in completion order.

        Args:
            fn: a module-level function of one task.
            tasks: plain-data tasks (materialised into a list to know the total).
            progress: see the module docstring.

        Returns:
            An iterator over the results. Closing it early cancels the pending tasks.

        Raises:
            TaskError: a task raised; pending tasks are cancelled.
        """
        tasks = list(tasks)
        meter = make_progress(progress, len(tasks))
        try:
            if self.workers == 1:
                yield from self._inline(fn, tasks, meter)
            else:
                yield from self._pooled(fn, tasks, meter)
        finally:
            meter.close()

    def _inline(self, fn: Callable[[Any], Any], tasks: list[Any], meter: _Meter) -> Iterator[Any]:
        for index, task in enumerate(tasks):
            try:
                fn_, task_ = pickle.loads(pickle.dumps((fn, task))) if self.check_picklable else (fn, task)
                result = fn_(task_)
                if self.check_picklable:
                    result = pickle.loads(pickle.dumps(result))
            except Exception as exc:
                raise TaskError(index, task_label(task), exc) from exc
            meter.update(index + 1)
            yield result

    def _pooled(self, fn: Callable[[Any], Any], tasks: list[Any], meter: _Meter) -> Iterator[Any]:
        pool = self._executor()
        futures: dict[cf.Future, int] = {}
        try:
            for index, task in enumerate(tasks):
                futures[pool.submit(_run_task, fn, task)] = index
            done = 0
            for future in cf.as_completed(futures):
                index = futures[future]
                try:
                    result = future.result()
                except cf.process.BrokenProcessPool as exc:
                    self._discard_pool()
                    raise TaskError(index, task_label(tasks[index]), exc) from exc
                except Exception as exc:
                    raise TaskError(index, task_label(tasks[index]), exc) from exc
                done += 1
                meter.update(done)
                yield result
        except KeyboardInterrupt:
            # Ctrl-C also reaches the workers (same process group); drop the pool so the
            # next call starts clean instead of waiting on half-dead workers.
            self._cancel(futures)
            self._discard_pool(wait=False)
            raise
        finally:
            self._cancel(futures)

    @staticmethod
    def _cancel(futures: dict[cf.Future, int]) -> None:
        for future in futures:
            future.cancel()

    def _discard_pool(self, *, wait: bool = True) -> None:
        if self._pool is not None:
            pool, self._pool = self._pool, None
            pool.shutdown(wait=wait, cancel_futures=True)

    def close(self) -> None:
        """Shut the pool down (waits for running tasks; pending ones are cancelled)."""
        self._discard_pool(wait=True)


# --------------------------------------------------------------------------------------
# Ray


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as exc:
        raise ImportError(
            "the 'ray' backend needs Ray, which is not installed: pip install snakeop[ray]"
        ) from exc
    return ray


class RayBackend:
    """Run tasks as Ray remote tasks (one CPU each), on a local or remote Ray cluster.

    Ray itself sets ``OMP_NUM_THREADS`` to a task's ``num_cpus`` (1 here); each task also
    calls `limit_threads` before running.

    If Ray is not initialised yet, the backend calls ``ray.init(address=address, ...)`` and
    shuts Ray down again in `close`; an already initialised Ray is used as is and left running.

    Args:
        address: Ray cluster address (``"auto"``, ``"ray://host:10001"``); None starts a
            local instance (or joins the one named by ``RAY_ADDRESS``).
        workers: cap on tasks in flight; also ``num_cpus`` when a local instance is started.
            Default: the cluster's CPU count.
        init_kwargs: extra keyword arguments for ``ray.init`` (e.g. ``include_dashboard``).
        connect_timeout_s: an explicit ``host:port`` address must accept a TCP connection
            within this time, else `ConnectionError` (``ray.init`` itself may retry for minutes).
    """

    def __init__(
        self, address: str | None = None, *, workers: int | None = None, init_kwargs: dict[str, Any] | None = None,
        connect_timeout_s: float = 10.0,
    ):
        self._ray = _import_ray()
        if workers is not None:
            _check_workers(workers)
        self._owns_ray = False
        if not self._ray.is_initialized():
            kwargs = dict(init_kwargs or {})
            if address is None and workers is not None:
                kwargs.setdefault("num_cpus", workers)
            if address not in (None, "auto", "local"):
                probe_address(address, timeout_s=connect_timeout_s)
            try:
                self._ray.init(address=address, **kwargs)
            except BaseException:
                # a half-started local instance must not outlive the failed run
                if self._ray.is_initialized():
                    self._ray.shutdown()
                raise
            self._owns_ray = True
            self._prev_sigterm = _unwind_on_sigterm()
            # a kill -9 of this process runs no handler: a watchdog reaps what ray.init started
            self._reaper = reap_on_death(_descendants())
        elif init_kwargs:
            raise ValueError("init_kwargs given but Ray is already initialised; call ray.shutdown() first")
        self.address = address
        self.workers = workers
        self._remote = self._ray.remote(num_cpus=1)(_ray_task)

    def __enter__(self) -> "RayBackend":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"RayBackend(address={self.address!r}, workers={self.workers})"

    def _max_in_flight(self) -> int:
        if self.workers is not None:
            return self.workers
        cpus = int(self._ray.cluster_resources().get("CPU", 1))
        return max(2 * cpus, 1)

    def map_unordered(
        self, fn: Callable[[Any], Any], tasks: Iterable[Any], *, progress: ProgressArg = None
    ) -> Iterator[Any]:
        """Run ``fn(task)`` for every task on Ray; yield results in completion order.

        At most ``workers`` (default 2 × cluster CPUs) tasks are in flight, which keeps
        ``ray.wait`` cheap and memory bounded for long task lists. ``fn`` is shipped once
        through the object store.

        Raises:
            TaskError: a task raised; pending tasks are cancelled.
        """
        ray = self._ray
        tasks = list(tasks)
        meter = make_progress(progress, len(tasks))
        fn_ref = ray.put(fn)
        pending: dict[Any, int] = {}
        next_index = 0
        limit = self._max_in_flight()
        done = 0
        try:
            while next_index < len(tasks) or pending:
                while next_index < len(tasks) and len(pending) < limit:
                    pending[self._remote.remote(fn_ref, tasks[next_index])] = next_index
                    next_index += 1
                ready, _ = ray.wait(list(pending), num_returns=1)
                ref = ready[0]
                index = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except Exception as exc:
                    cause = getattr(exc, "cause", None)
                    cause = cause if isinstance(cause, BaseException) else exc
                    raise TaskError(index, task_label(tasks[index]), cause) from exc
                done += 1
                meter.update(done)
                yield result
        finally:
            for ref in pending:
                try:
                    ray.cancel(ref)
                except Exception:  # already finished or gone; nothing to cancel
                    pass
            meter.close()

    def close(self) -> None:
        """Shut Ray down if this backend started it (idempotent)."""
        if self._owns_ray and self._ray.is_initialized():
            self._ray.shutdown()
        reaper = getattr(self, "_reaper", None)
        if reaper is not None:
            reaper.kill()
            reaper.wait()
            self._reaper = None
        if self._owns_ray and getattr(self, "_prev_sigterm", None) is not None:
            import signal

            signal.signal(signal.SIGTERM, self._prev_sigterm)
            self._prev_sigterm = None
        self._owns_ray = False


def _sigterm_to_interrupt(signum: int, frame: Any) -> None:  # noqa: ARG001 - signal handler signature
    raise KeyboardInterrupt(f"signal {signum}")


def _unwind_on_sigterm() -> Any:
    """After ``ray.init`` (whose core replaces the SIGTERM handler with one that just dies), make
    SIGTERM unwind like Ctrl-C again, so `close` runs and shuts down the Ray this run started.
    Returns the previous handler (None off the main thread, where handlers cannot be set)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGTERM, _sigterm_to_interrupt)


_REAPER_CODE = """
import os, signal, sys, time
parent, pids = int(sys.argv[1]), [int(x) for x in sys.argv[2:]]
while True:
    try:
        os.kill(parent, 0)
    except ProcessLookupError:
        break
    time.sleep(0.5)
for pid in pids:
    try:
        os.kill(pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
"""


def _descendants() -> list[int]:
    """PIDs of every process below this one (Linux ``/proc``; empty where it is unavailable)."""
    me = os.getpid()
    kids: dict[int, list[int]] = {}
    try:
        for d in os.listdir("/proc"):
            if d.isdigit():
                try:
                    with open(f"/proc/{d}/stat", encoding="ascii", errors="replace") as fh:
                        ppid = int(fh.read().rsplit(")", 1)[1].split()[1])
                except (OSError, ValueError, IndexError):
                    continue
                kids.setdefault(ppid, []).append(int(d))
    except OSError:
        return []
    out, todo = [], [me]
    while todo:
        for c in kids.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def reap_on_death(pids: Sequence[int]) -> subprocess.Popen | None:
    """A detached watchdog that SIGKILLs ``pids`` when this process dies, however it dies.

    Ray's local processes (GCS, raylet, dashboard) outlive a driver killed with ``kill -9``;
    the watchdog polls this process and reaps them. Kill the returned process on a normal
    shutdown. None when there is nothing to watch.
    """
    if not pids:
        return None
    return subprocess.Popen([sys.executable, "-c", _REAPER_CODE, str(os.getpid()), *map(str, pids)],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)


def probe_address(address: str, *, timeout_s: float = 10.0) -> None:
    """Check that a Ray address (``host:port`` or ``ray://host:port``) accepts a TCP connection.

    Raises:
        ValueError: the address is not ``host:port``.
        ConnectionError: nothing answers there within ``timeout_s`` seconds.
    """
    hostport = address.split("://", 1)[1] if "://" in address else address
    host, sep, port = hostport.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"Ray address {address!r} must be host:port (or ray://host:port, or 'auto')")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            pass
    except OSError as exc:
        reason = "timed out" if isinstance(exc, TimeoutError) else (exc.strerror or str(exc))
        raise ConnectionError(f"no Ray cluster answers at {address} ({reason} within {timeout_s:g} s): start one "
                              "with `ray start --head` or leave --address out to run a local Ray") from None


def _ray_task(fn: Callable[[Any], Any], task: Any) -> Any:
    limit_threads()
    return _run_task(fn, task)


# --------------------------------------------------------------------------------------


def make_backend(name: str = "local", *, workers: int | None = None, address: str | None = None) -> Backend:
    """Build a backend by name (what the CLI's ``--backend`` flag maps to).

    Args:
        name: ``"local"`` (process pool; ``workers=1`` runs inline) or ``"ray"``.
        workers: local: process count (default ``os.cpu_count()``); ray: tasks in flight
            and ``num_cpus`` of a local instance (default: the cluster's CPUs).
        address: ray only — cluster address; None starts or joins a local instance.

    Raises:
        ValueError: unknown name, bad ``workers``, or an ``address`` for the local backend.
        ImportError: ``"ray"`` without Ray installed (``pip install snakeop[ray]``).
    """
    if name == "local":
        if address is not None:
            raise ValueError(f"address is only valid for the 'ray' backend, got address={address!r} with 'local'")
        return LocalBackend(workers)
    if name == "ray":
        return RayBackend(address, workers=workers)
    raise ValueError(f"backend name must be one of {', '.join(BACKENDS)}, got {name!r}")
