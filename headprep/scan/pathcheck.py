"""Checks of the paths a command is given, made before it does any work, so that a path of
the wrong kind or a name the file system cannot hold is a coded error, not a traceback
halfway through.

- :func:`check_cache` (``--cache``): E203 when the path, or a folder above it, is a file,
  or a name in it is longer than the file system allows. A read-only cache is fine here: a
  fully cached run only reads it (a run that has to write fails per scan with E203).
- :func:`check_out` (``--out``): E906 likewise, and when the folder that would hold it is
  not writable; ``want="dir"`` for an output folder, ``"file"`` for an output file (then a
  folder at that path is E906 too).

Nothing is created here: the commands create what they write.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path
from typing import Literal

from headprep.errors import HeadprepError


def _nearest_existing(path: Path) -> Path:
    for p in (path, *path.parents):
        if os.path.lexists(p):  # False on any OSError (a name too long, ...)
            return p
    return Path(path.anchor or "/")


def _limit(anchor: Path, name: str, default: int) -> int:
    try:
        return os.pathconf(anchor if anchor.is_dir() else anchor.parent, name)
    except (OSError, ValueError):
        return default


def path_problem(path: str | Path, want: Literal["dir", "file"], writable: bool = False) -> str | None:
    """Why ``path`` cannot be used as a folder (``want="dir"``) or a file to write, or None."""
    path = Path(os.path.abspath(path))
    anchor = _nearest_existing(path)
    name_max = _limit(anchor, "PC_NAME_MAX", 255)
    for part in path.parts[1:]:
        n = len(os.fsencode(part))
        if n > name_max:
            return f"has a name of {n} bytes ({part[:24]}...); the file system allows {name_max}"
    path_max = _limit(anchor, "PC_PATH_MAX", 4096)
    if len(os.fsencode(str(path))) >= path_max:
        return f"is {len(os.fsencode(str(path)))} bytes long; the file system allows {path_max - 1}"
    if anchor == path:
        if want == "dir" and not path.is_dir():
            return "is a file, not a folder"
        if want == "file" and path.is_dir():
            return "is a folder, not a file"
        target = path if want == "dir" else path.parent
    else:
        if not anchor.is_dir():
            return f"cannot be created: {anchor} is a file, not a folder"
        target = anchor
    if writable and not os.access(target, os.W_OK):
        err = errno.EROFS if _read_only_fs(target) else errno.EACCES
        return f"cannot be written: {target}: {os.strerror(err)}"
    return None


def _read_only_fs(p: Path) -> bool:
    try:
        return bool(os.statvfs(p).f_flag & os.ST_RDONLY)
    except OSError:
        return False


def check_cache(cache: str | Path) -> Path:
    """E203 unless ``cache`` is, or can become, a cache folder (see the module docstring)."""
    problem = path_problem(cache, "dir")
    if problem:
        raise HeadprepError(
            "E203",
            f"--cache {cache} {problem}",
            "pass --cache a folder (it is created when missing), e.g. --cache headprep-cache",
        )
    return Path(cache)


def check_out(out: str | Path, want: Literal["dir", "file"] = "dir", option: str = "--out") -> Path:
    """E906 unless ``out`` can be written as a folder (``want="dir"``) or a file."""
    problem = path_problem(out, want, writable=True)
    if problem:
        kind = "a folder (it is created when missing)" if want == "dir" else "a file path"
        raise HeadprepError("E906", f"{option} {out} {problem}", f"give {option} {kind} you can write")
    return Path(out)
