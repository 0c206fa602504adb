"""Executors: where per-scan tasks run.

- :class:`InProcess` (``--workers 1``): in this process, in order.
- :class:`LocalPool` (``--workers N``): a spawn-context process pool, one scan per worker at
  a time, each worker pinned to one thread (torch, OpenMP, BLAS), kept for the whole run so
  that imports and the FLAME model are paid once per worker.
- :class:`RayExecutor` (``--executor ray [--address ADDR]``): the same task function as Ray
  remote tasks; with no address a local Ray instance is started. Results land in the same
  cache (the cache folder must be visible to every Ray worker).

Every executor yields results in task order, so summaries do not depend on the executor;
a task whose worker died yields :class:`Died`, one dropped by ``cancel`` yields None.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import CancelledError, ProcessPoolExecutor
from dataclasses import dataclass

from headprep.errors import HeadprepError

THREAD_VARS = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "NUMEXPR_NUM_THREADS",
    "IGL_NUM_THREADS",  # libigl reads it once, at its first parallel call
)


def pin_threads(n: int = 1) -> None:
    for var in THREAD_VARS:
        os.environ[var] = str(n)
    try:
        import torch

        torch.set_num_threads(n)
    except Exception:  # torch missing or already initialised its pool
        pass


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
            yield None if self._cancelled else fn(t)

    def cancel(self) -> None:
        """Drop the tasks of the current ``map`` that have not started (running ones finish)."""
        self._cancelled = True

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class LocalPool(InProcess):
    def __init__(self, workers: int) -> None:
        super().__init__()
        self.workers = workers
        ctx = mp.get_context("spawn")
        self.pool = ProcessPoolExecutor(
            max_workers=workers, mp_context=ctx, initializer=pin_threads, initargs=(1,)
        )
        self._futures: list = []

    def map(self, fn: Callable, tasks: Iterable) -> Iterator:
        self._futures = [self.pool.submit(fn, t) for t in tasks]
        for f in self._futures:
            if f.cancelled():
                yield None
                continue
            try:
                yield f.result()
            except CancelledError:
                yield None
            except Exception as exc:  # a worker died (killed, segfault): report per task
                yield Died(f"worker process died: {type(exc).__name__}: {exc}")

    def cancel(self) -> None:
        for f in self._futures:
            f.cancel()  # only tasks that have not started

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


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
            self._remote[fn] = self.ray.remote(num_cpus=1)(_ray_call)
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


def _ray_call(fn, task):
    pin_threads(1)
    return fn(task)


def make_executor(kind: str = "local", workers: int = 1, address: str | None = None):
    if kind == "ray":
        return RayExecutor(address, workers)
    if workers <= 1:
        return InProcess()
    return LocalPool(workers)
