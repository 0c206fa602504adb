"""Test helpers for test_no_tracebacks.py, imported inside ``headprep`` subprocesses and pool
workers (never by the package): two fast fake stages, simulated file-system faults (a
read-only cache, a full disk) and a chain that kills its own worker process."""

from __future__ import annotations

import builtins
import errno
import io
import os
import signal
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class FakeOutput:
    centroid: np.ndarray

    def save(self, d) -> None:
        from headprep.artifacts import save_npz

        save_npz(Path(d) / "artifact.npz", {"centroid": self.centroid})

    @classmethod
    def load(cls, d):
        from headprep.artifacts import load_npz

        return cls(load_npz(Path(d) / "artifact.npz")["centroid"])


def _first(cfg, inputs, scan, *, rng, flame):
    return FakeOutput(np.asarray(scan.vertices.mean(0)))


def _second(cfg, inputs, scan, *, rng, flame):
    return FakeOutput(inputs["render"].centroid * 2)


def fake_specs() -> dict:
    """'render' (the scan's centroid) and 'landmarks' (twice render's output)."""
    from headprep.stages.base import StageSpec

    return {
        "render": StageSpec("render", "render", 1, (), False, FakeOutput, _first),
        "landmarks": StageSpec("landmarks", "landmarks", 1, ("render",), False, FakeOutput, _second),
    }


def use_fake_stages() -> None:
    """In this process, the runner and the CLI see the fake stages instead of the real ones."""
    import headprep.pipeline.runner as runner
    import headprep.stages as stages

    specs = fake_specs()
    runner.get_spec = specs.get
    stages.get_spec = specs.get
    stages.STAGE_ORDER = tuple(specs)  # no clean stage among the fakes (run --until, status)


def _under(path, root: str) -> bool:
    try:
        p = os.path.abspath(os.fspath(path))
    except TypeError:  # a file descriptor
        return False
    return p == root or p.startswith(root + os.sep)


def read_only(root) -> None:
    """From now on every write under ``root`` fails as on a read-only mount (EROFS):
    opening for writing, creating, renaming, removing. Reads work."""
    root = os.path.abspath(root)

    def deny(path):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), os.fspath(path))

    real_open, real_os_open = builtins.open, os.open

    def guarded_open(file, mode="r", *args, **kwargs):
        if set(mode) & set("wax+") and _under(file, root):
            deny(file)
        return real_open(file, mode, *args, **kwargs)

    write_flags = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_TRUNC | os.O_APPEND

    def guarded_os_open(path, flags, *args, **kwargs):
        if flags & write_flags and _under(path, root):
            deny(path)
        return real_os_open(path, flags, *args, **kwargs)

    def one(real):
        def guarded(path, *args, **kwargs):
            if _under(path, root):
                deny(path)
            return real(path, *args, **kwargs)

        return guarded

    def two(real):
        def guarded(src, dst, *args, **kwargs):
            if _under(src, root) or _under(dst, root):
                deny(dst)
            return real(src, dst, *args, **kwargs)

        return guarded

    builtins.open = io.open = guarded_open
    os.open = guarded_os_open
    for name in ("mkdir", "rmdir", "unlink", "remove", "utime", "chmod"):
        setattr(os, name, one(getattr(os, name)))
    for name in ("replace", "rename", "link", "symlink"):
        setattr(os, name, two(getattr(os, name)))


class _FullDisk:
    """A file opened for writing on a full disk: every non-empty write fails (ENOSPC, no
    file name, as the write(2) error comes)."""

    def __init__(self, f) -> None:
        self._f = f

    def write(self, data):
        if len(data):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return 0

    def __getattr__(self, name):
        return getattr(self._f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self._f.close()


def disk_full(root) -> None:
    """From now on every file written under ``root`` fails at its first write (ENOSPC)."""
    root = os.path.abspath(root)
    real_open = builtins.open

    def full_open(file, mode="r", *args, **kwargs):
        f = real_open(file, mode, *args, **kwargs)
        return _FullDisk(f) if set(mode) & set("wax+") and _under(file, root) else f

    builtins.open = io.open = full_open


def chaos_chain(task, die_before=(), die_after_first=()):
    """``execute_chain`` on the fake stages, except that the worker kills itself (SIGKILL)
    for the scans in ``die_before`` before anything, and for those in ``die_after_first``
    right after committing the chain's first stage."""
    use_fake_stages()
    from headprep.pipeline.runner import execute_chain

    sid = task.row.scan_id
    if sid in die_before:
        os.kill(os.getpid(), signal.SIGKILL)
    if sid in die_after_first:
        execute_chain(replace(task, stages=task.stages[:1]))
        os.kill(os.getpid(), signal.SIGKILL)
    return execute_chain(task)


def echo(task):
    return task
