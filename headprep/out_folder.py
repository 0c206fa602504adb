"""Output folders that commands fill (``export ganhead --out``, ``demo --out``).

A folder headprep fills carries a marker file, ``.headprep-out``: JSON with ``made_by``
(``"headprep"``), ``command`` (``"export ganhead"``, ``"demo"``), headprep's ``version`` and,
for an export, ``scans`` (the scan folders headprep put there) and ``files`` (the csvs and
``export_info.json`` it wrote). :func:`claim` runs before a
command writes anything:

- a folder that does not exist is created (its parents too) and marked;
- an empty folder, or one whose marker names the same command, is (re)used;
- a non-empty folder without a marker, or marked by another command, is refused (E905)
  unless ``overwrite``: then the command writes into it (same-named files are replaced,
  nothing else is touched) and marks it as its own (with no scans of earlier exports);
- a path that is a file, or a folder that cannot be created, is E906.

Only what a marker lists is ever deleted (see :mod:`headprep.export.run`).

Errors: E905 output folder not made by headprep (or by another command); E906 --out is
not a usable folder.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

from headprep import __version__
from headprep.errors import HeadprepError

MARKER = ".headprep-out"
TEMP_PREFIX = ".headprep-tmp-"  # temporary siblings of what a command renames into place


def read_marker(out: Path) -> dict | None:
    """The marker of ``out`` as a dict; None without one; ``{"command": None}`` when it is
    unreadable (a marker headprep did not write)."""
    p = Path(out) / MARKER
    if not p.is_file():
        return None
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError):
        return {"command": None}
    if not isinstance(data, dict) or data.get("made_by") != "headprep":
        return {"command": None}
    return data


def write_marker(out: Path, command: str, **extra) -> None:
    """Write (atomically) the marker saying ``command`` made ``out``."""
    data = {"made_by": "headprep", "command": command, "version": __version__, **extra}
    write_text_atomic(Path(out) / MARKER, json.dumps(data, indent=1, sort_keys=True) + "\n")


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to a temporary sibling, then ``os.replace`` it onto ``path``."""
    path = Path(path)
    tmp = path.with_name(f"{TEMP_PREFIX}{path.name}-{os.getpid()}")
    try:
        with open(tmp, "w", encoding="utf-8", newline="") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def claim(
    out: str | Path,
    command: str,
    *,
    overwrite: bool = False,
    legacy: Callable[[Path], bool] | None = None,
    option: str = "--out",
) -> dict:
    """Check that ``command`` may write into ``out`` (module docstring), create and mark it.

    Args:
        out: the output folder.
        command: e.g. ``"export ganhead"``.
        overwrite: the user's ``--overwrite``.
        legacy: recognises a folder an earlier headprep version made without a marker.
        option: the option's name, for messages.

    Returns:
        The previous marker of the same command ({} when there was none or it was adopted).

    Raises:
        HeadprepError: E905 / E906.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise HeadprepError(
            "E906",
            f"{option} {out} is a file, not a folder",
            f"give {option} a new or empty folder (or one an earlier 'headprep {command}' made)",
        )
    prev: dict = {}
    if out.is_dir():
        marker = read_marker(out)
        entries = sorted(p.name for p in out.iterdir() if p.name != MARKER)
        if marker is not None and marker.get("command") == command:
            prev = marker
        elif entries and not overwrite and not (marker is None and legacy is not None and legacy(out)):
            shown = ", ".join(entries[:5]) + (f" and {len(entries) - 5} more" if len(entries) > 5 else "")
            made = (
                f"was not made by headprep (no {MARKER})"
                if marker is None
                else f"was made by 'headprep {marker.get('command') or '?'}', not 'headprep {command}'"
            )
            raise HeadprepError(
                "E905",
                f"{option} {out} is not empty ({shown}) and {made}",
                f"choose a new or empty {option} folder, or pass --overwrite to write into it "
                "anyway (same-named files are replaced, nothing else is removed)",
            )
    else:
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise HeadprepError(
                "E906", f"{option} {out}: cannot create the folder ({exc})", f"give {option} a writable path"
            ) from exc
    try:
        write_marker(out, command, **{k: v for k, v in prev.items() if k in ("scans", "files")})
    except OSError as exc:
        raise HeadprepError(
            "E906",
            f"{option} {out}: cannot write into the folder ({exc})",
            f"give {option} a writable folder",
        ) from exc
    return prev
