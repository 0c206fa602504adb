"""Executors: where per-scan tasks run.

- :class:`InProcess` (``--workers 1``): in this process, in order.
- :class:`LocalPool` (``--workers N``): N spawn-context worker processes, one scan per
  worker at a time, kept for the whole run so that imports and the FLAME model are paid
  once per worker. A worker that dies (killed, segfault, out of memory) fails only the task
  it was running; a fresh worker takes its place and the run goes on.
- :class:`RayExecutor` (``--executor ray [--address ADDR]``): the same task function as Ray
  remote tasks; with no address a local Ray instance is started. Results land in the same
  cache (the cache folder must be visible to every Ray worker).

Every executor yields results in task order, so summaries do not depend on the executor;
a task whose worker died yields :class:`Died`, one dropped by ``cancel`` yields None.

Threads: every executor runs every task under the same thread settings,
:func:`pinned_threads` with :data:`TASK_THREADS` (one) thread: the :data:`THREAD_VARS`
environment variables for libraries loaded later (OpenMP and OpenBLAS read them when they
load, libigl at its first parallel call), ``threadpoolctl`` for the BLAS / OpenMP libraries
already loaded in the process (numpy's OpenBLAS is, in the coordinator), and
``torch.set_num_threads`` when torch is loaded. Multi-threaded reductions sum in another
order, so without this ``--workers 1`` (in the coordinator, with the machine's default
threads) wrote other bytes than the pinned pool workers under the same cache key.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from multiprocessing.connection import wait as _wait_ready

from headprep.errors import HeadprepError

THREAD_VARS = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "NUMEXPR_NUM_THREADS",
    "IGL_NUM_THREADS",  # libigl reads it once, at its first parallel call
    # Mesa's llvmpipe (pyrender on OSMesa) starts one rasteriser thread per CPU (up to 16) when
    # its context is made: 16 workers on a 64-core node would run 256 of them. The pixels do
    # not depend on it (demo render: same bytes with 0, 1, 3, 8 and the default); the threads do.
    "LP_NUM_THREADS",
)
TASK_THREADS = 1  # threads of every library inside a task, whatever the executor


def pin_threads(n: int = TASK_THREADS) -> None:
    """Pin this whole process to ``n`` threads (a worker process, at its start)."""
    for var in THREAD_VARS:
        os.environ[var] = str(n)
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(n)
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=n)  # kept: not used as a context manager


@contextmanager
def pinned_threads(n: int = TASK_THREADS):
    """Run the body with ``n`` threads in every threaded library, then restore the
    process's settings (a library first loaded inside the body keeps ``n``).

    torch is limited only if it is already imported (never imported here: the coordinator
    of a run must not load it); imported inside the body it reads ``OMP_NUM_THREADS``.
    """
    from threadpoolctl import threadpool_limits

    saved_env = {var: os.environ.get(var) for var in THREAD_VARS}
    torch = sys.modules.get("torch")
    saved_torch = torch.get_num_threads() if torch is not None else None
    for var in THREAD_VARS:
        os.environ[var] = str(n)
    if torch is not None:
        torch.set_num_threads(n)
    try:
        with threadpool_limits(limits=n):
            yield
    finally:
        for var, value in saved_env.items():
            if value is None:
                os.environ.pop(var, None)
            else:
                os.environ[var] = value
        if saved_torch is not None:
            torch.set_num_threads(saved_torch)


def call_pinned(fn: Callable, task):
    """``fn(task)`` under :func:`pinned_threads` (what every executor runs)."""
    with pinned_threads(TASK_THREADS):
        return fn(task)


@dataclass(frozen=True)
class Died:
    """What ``map`` yields for a task whose process died (killed, segfault, out of memory)."""

    message: str


class InProcess:
    """``map`` yields ``fn(task)`` per task, in task order, a :class:`Died` for a task whose
    worker died, or None for a task dropped by :meth:`cancel` before it started."""

    name = "local"

    def __init__(self) -> None:
        self._cancelled = False

    def map(self, fn: Callable, tasks: Iterable) -> Iterator:
        self._cancelled = False
        for t in tasks:
            yield None if self._cancelled else call_pinned(fn, t)

    def cancel(self) -> None:
        """Drop the tasks of the current ``map`` that have not started (running ones finish)."""
        self._cancelled = True

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass(eq=False)
class _Worker:
    proc: mp.process.BaseProcess
    conn: object  # the coordinator's end of the worker's pipe


class LocalPool(InProcess):
    """``workers`` spawn-context processes, each fed one task at a time over its own pipe.

    The pool knows which task runs in which process, so a dead worker fails only its own
    task (:class:`Died`, with the signal or exit code) and is replaced; the other workers
    and the tasks not yet started carry on. (``concurrent.futures.ProcessPoolExecutor``
    breaks as a whole when one worker dies: every pending task fails and the healthy
    workers are terminated.) Workers start on demand, never more than there are tasks.
    """

    def __init__(self, workers: int) -> None:
        super().__init__()
        if workers < 1:
            raise ValueError(f"LocalPool needs at least one worker, not {workers}")
        self.workers = workers
        self._ctx = mp.get_context("spawn")
        self._idle: list[_Worker] = []
        self._busy: dict[_Worker, int] = {}  # worker -> index of its task in the current map
        self.replaced = 0  # workers that died and were replaced (for tests and logs)

    # -- workers
    def _start(self) -> _Worker:
        ours, theirs = self._ctx.Pipe(duplex=True)
        proc = self._ctx.Process(target=_worker_main, args=(theirs, TASK_THREADS), name="headprep-worker")
        proc.start()
        theirs.close()
        return _Worker(proc, ours)

    def _bury(self, w: _Worker) -> str:
        """Reap a dead (or broken) worker; returns what happened to it."""
        w.proc.join(timeout=5)
        if w.proc.is_alive():  # its pipe broke but it still runs: do not leave it behind
            w.proc.kill()
            w.proc.join(timeout=5)
        w.conn.close()
        code = w.proc.exitcode
        if code is not None and code < 0:
            try:
                how = f"killed by {signal.Signals(-code).name}"
            except ValueError:
                how = f"killed by signal {-code}"
            if code == -signal.SIGKILL:
                how += " (out of memory, or killed)"
        else:
            how = f"exited with code {code}"
        return f"worker process {w.proc.pid} {how}"

    # -- map
    def map(self, fn: Callable, tasks: Iterable) -> Iterator:
        self._cancelled = False
        for w in list(self._busy):  # still running tasks of an abandoned map: not ours
            w.proc.kill()
            self._bury(w)
        self._busy.clear()
        tasks = list(tasks)
        todo = deque(range(len(tasks)))
        results: dict[int, object] = {}
        nxt = 0
        while nxt < len(tasks):
            if self._cancelled:  # set by the consumer while we yielded
                results.update(dict.fromkeys(todo))
                todo.clear()
            self._dispatch(fn, tasks, todo)
            if nxt in results:
                value = results.pop(nxt)
                nxt += 1
                yield value
                continue
            self._collect(results)

    def _dispatch(self, fn: Callable, tasks: list, todo: deque) -> None:
        while todo and (self._idle or len(self._busy) < self.workers):
            w = self._idle.pop() if self._idle else self._start()
            if not w.proc.is_alive():  # died while idle (killed from outside)
                self._bury(w)
                self.replaced += 1
                continue
            i = todo.popleft()
            try:
                w.conn.send((fn, tasks[i]))
            except (OSError, EOFError):
                self._bury(w)
                self.replaced += 1
                todo.appendleft(i)  # it never started
                continue
            self._busy[w] = i

    def _collect(self, results: dict) -> None:
        """Wait until at least one busy worker sends its result or dies."""
        by_obj = {}
        for w in self._busy:
            by_obj[w.conn] = w
            by_obj[w.proc.sentinel] = w
        for obj in _wait_ready(list(by_obj)):
            w = by_obj[obj]
            if w not in self._busy:  # both its pipe and its sentinel were ready
                continue
            i = self._busy.pop(w)
            try:
                kind, value = w.conn.recv() if w.conn.poll() else (None, None)
            except Exception:  # noqa: BLE001 - EOF or a torn message: the worker died mid-send
                kind, value = None, None
            if kind is None:
                results[i] = Died(self._bury(w))
                self.replaced += 1
            elif kind == "ok":
                results[i] = value
                self._idle.append(w)
            else:  # the task raised (execute_chain never does for per-scan errors)
                results[i] = Died(f"worker task raised {value}")
                self._idle.append(w)

    def cancel(self) -> None:
        """Drop the tasks that have not started; running ones finish."""
        self._cancelled = True

    def close(self) -> None:
        for w in self._idle:
            try:
                w.conn.send(None)
            except (OSError, EOFError):
                pass
        for w in self._busy:  # only when a map was abandoned (an exception in the consumer)
            w.proc.kill()
        for w in [*self._idle, *self._busy]:
            w.proc.join(timeout=30)
            if w.proc.is_alive():
                w.proc.kill()
                w.proc.join()
            w.conn.close()
        self._idle, self._busy = [], {}


def _worker_main(conn, n_threads: int) -> None:
    """A pool worker: pinned, then one ``(fn, task)`` at a time until None or EOF."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C stops the coordinator, which ends us
    pin_threads(n_threads)
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):  # the coordinator is gone
            return
        if job is None:
            return
        fn, task = job
        try:
            out = ("ok", call_pinned(fn, task))
        except Exception as exc:  # noqa: BLE001 - reported to the coordinator as the task's result
            out = ("error", f"{type(exc).__name__}: {exc}")
        try:
            conn.send(out)
        except (OSError, EOFError):
            return
        except Exception as exc:  # noqa: BLE001 - the result would not pickle
            conn.send(("error", f"result not picklable: {type(exc).__name__}: {exc}"))


class RayExecutor(InProcess):
    name = "ray"

    def __init__(self, address: str | None = None, workers: int | None = None) -> None:
        super().__init__()
        try:
            import ray
        except ImportError as exc:
            raise HeadprepError("E903", "--executor ray needs Ray", "pip install 'headprep[ray]'") from exc
        self.ray = ray
        try:
            if not ray.is_initialized():
                kwargs = {"address": address} if address else {"num_cpus": workers or os.cpu_count()}
                ray.init(ignore_reinit_error=True, include_dashboard=False, log_to_driver=False, **kwargs)
        except Exception as exc:
            raise HeadprepError(
                "E904",
                f"cannot reach the Ray cluster at {address!r}: {exc}",
                "check the address (ray status) or leave --address out",
            ) from exc
        self._remote = {}

    def map(self, fn: Callable, tasks: Iterable) -> Iterator:
        """Yields in task order; after :meth:`cancel`, results not yet fetched are dropped
        (Ray tasks already scheduled may still run to the end and fill the cache)."""
        self._cancelled = False
        if fn not in self._remote:
            self._remote[fn] = self.ray.remote(num_cpus=1)(call_pinned)
        refs = [self._remote[fn].remote(fn, t) for t in tasks]
        for ref in refs:
            if self._cancelled:
                try:
                    self.ray.cancel(ref)  # a no-op for a finished task
                except Exception:  # noqa: BLE001 - a cancel that fails leaves the task to finish
                    pass
                yield None
                continue
            try:
                yield self.ray.get(ref)
            except Exception as exc:
                yield Died(f"Ray task died: {type(exc).__name__}: {exc}")

    def close(self) -> None:
        pass


EXECUTORS = ("local", "ray")
MAX_WORKERS = 1024


def check_executor_args(kind: str, workers: int) -> None:
    """E902 unless ``kind`` is an executor and ``workers`` is 1..:data:`MAX_WORKERS`."""
    if kind not in EXECUTORS:
        raise HeadprepError("E902", f"--executor {kind!r}: no such executor", "local or ray")
    if not 1 <= workers <= MAX_WORKERS:
        raise HeadprepError(
            "E902", f"--workers {workers}: expected 1 to {MAX_WORKERS}", "e.g. --workers 4 (one per core)"
        )


def make_executor(kind: str = "local", workers: int = 1, address: str | None = None):
    """``kind`` is ``"local"`` or ``"ray"``; ``workers`` 1..:data:`MAX_WORKERS` (E902 otherwise)."""
    check_executor_args(kind, workers)
    if kind == "ray":
        return RayExecutor(address, workers)
    if workers == 1:
        return InProcess()
    return LocalPool(workers)
