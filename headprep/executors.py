"""Executors: where per-scan tasks run.

- :class:`InProcess` (``--workers 1``): in this process, in order.
- :class:`LocalPool` (``--workers N``): a spawn-context process pool, one scan per worker at
  a time, each worker pinned to one thread (torch, OpenMP, BLAS), kept for the whole run so
  that imports and the FLAME model are paid once per worker.
- :class:`RayExecutor` (``--executor ray [--address ADDR]``): the same task function as Ray
  remote tasks; with no address a local Ray instance is started. Results land in the same
  cache (the cache folder must be visible to every Ray worker).

Every executor yields results in task order, so summaries do not depend on the executor.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor

from headprep.errors import HeadprepError

_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")


def pin_threads(n: int = 1) -> None:
    for var in _THREAD_VARS:
        os.environ[var] = str(n)
    try:
        import torch

        torch.set_num_threads(n)
    except Exception:  # torch missing or already initialised its pool
        pass


class InProcess:
    name = "local"

    def map(self, fn: Callable, tasks: Iterable) -> Iterator:
        for t in tasks:
            yield fn(t)

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class LocalPool(InProcess):
    def __init__(self, workers: int) -> None:
        self.workers = workers
        ctx = mp.get_context("spawn")
        self.pool = ProcessPoolExecutor(
            max_workers=workers, mp_context=ctx, initializer=pin_threads, initargs=(1,)
        )

    def map(self, fn: Callable, tasks: Iterable) -> Iterator:
        tasks = list(tasks)
        futures = [self.pool.submit(fn, t) for t in tasks]
        for t, f in zip(tasks, futures):
            try:
                yield f.result()
            except Exception as exc:  # a worker died (killed, segfault): report per task
                yield _died(t, f"worker process died: {type(exc).__name__}: {exc}")

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


class RayExecutor(InProcess):
    name = "ray"

    def __init__(self, address: str | None = None, workers: int | None = None) -> None:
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
        if fn not in self._remote:
            self._remote[fn] = self.ray.remote(num_cpus=1)(_ray_call)
        tasks = list(tasks)
        refs = [self._remote[fn].remote(fn, t) for t in tasks]
        for t, ref in zip(tasks, refs):
            try:
                yield self.ray.get(ref)
            except Exception as exc:
                yield _died(t, f"Ray task died: {type(exc).__name__}: {exc}")

    def close(self) -> None:
        pass


def _died(task, message: str):
    from headprep.runner import TaskResult

    err = {
        "code": "E698",
        "message": f"scan {task.row.scan_id!r}, stage {task.stage}: {message}",
        "hint": "rerun; the cache keeps what finished (try fewer --workers if memory ran out)",
    }
    return TaskResult(task.stage, task.row.scan_id, "failed", error=err)


def _ray_call(fn, task):
    pin_threads(1)
    return fn(task)


def make_executor(kind: str = "local", workers: int = 1, address: str | None = None):
    if kind == "ray":
        return RayExecutor(address, workers)
    if workers <= 1:
        return InProcess()
    return LocalPool(workers)
