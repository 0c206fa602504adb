"""Content-addressed stage cache whose entries are verified every time they are read.

Layout: ``<cache>/<stage>/<scan_id>/<key16>/`` holding the stage's files (subfolders
allowed) plus ``meta.json`` (written last: it is the commit marker and the lockfile). A key
is the sha256 of the canonical JSON of {stage, stage version, headprep contract version,
semantic config, inputs}; inputs hold the upstream artifacts' keys and the raw scan's
content hash (and the FLAME files' hash for stages that use FLAME), so a change upstream
invalidates everything downstream.

Writes go to a temporary folder in the same scan folder and are renamed into place with
``os.replace``; a crash leaves at worst a ``.tmp-*`` folder that no lookup ever takes for a
result. ``write(..., replace=True)`` (``--force``) puts the fresh result in the key's place
and removes the old entry only once the new one is in place.

What ``meta.json`` holds besides the key, stage, scan id, status and the stage's own fields
(inputs, stage version, warnings):

- ``files``: ``{relative posix path: {"size": bytes, "sha256": hex}}`` for every file of the
  entry except ``meta.json`` itself;
- ``meta_sha256``: the sha256 of the canonical JSON of the rest of ``meta.json``; the file
  must also be byte for byte what :func:`headprep.artifacts.write_json` makes of its
  content, so no flipped byte in ``meta.json`` (whitespace included) goes unnoticed.

Verification (:func:`check_entry`) runs in full on every :meth:`Cache.lookup` and
:meth:`Cache.latest`: ``meta.json`` parses and checks out, its key, stage and scan id match
the folder it is in, the entry holds exactly the recorded files, every size matches, then
every sha256. Measured cost (median of 7, files in the page cache, one core of the 2-core
dev machine, sha256 at about 1.4 GB/s): the render entry of a demo scan (61 MB, the biggest)
takes 42 ms, all five entries of a demo scan (80 MB) 57 ms, against about 11-13 s to compute
them (0.5 %) and 2 % of the render stage's own 1.8-2.1 s; cheap enough that there is no
sizes-only mode and a corrupt entry of any stage is never reported as cached. (A cache on a
slow disk costs its read speed instead: 80 MB per scan per run or ``headprep status``.)

A bad entry (a file missing, added, of another size or other content; ``meta.json``
missing, unreadable, malformed or changed; a key, stage or scan id that does not match
where it lies) is moved aside to ``<cache>/<stage>/<scan_id>/.corrupt-<key16>-<random>``
(hidden: no lookup, listing or ``latest`` takes it) and reported as the warning ``[E202]
corrupt cache entry: moved to <path>, recomputing``; the lookup is then a miss, so the stage
recomputes and the run goes on. Entries written before checksums existed (no ``files`` map)
cannot be verified: they count as corrupt, are moved aside and recomputed once.
``headprep cache verify`` / ``headprep cache prune`` (:mod:`headprep.pipeline.cache_tools`) check a
whole cache and clean it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import time
import uuid
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from headprep import __version__
from headprep.artifacts import canonical_json, read_json, write_json
from headprep.errors import CacheError, HeadprepError

CONTRACT_VERSION = 1
META = "meta.json"
LEFTOVER_PREFIXES = (".tmp-", ".trash-", ".corrupt-")
LOG = logging.getLogger("headprep")


def stage_key(stage: str, version: int, config: dict, inputs: dict) -> str:
    """sha256 of the canonical JSON of everything that determines a stage's output."""
    payload = {
        "stage": stage,
        "stage_version": version,
        "contract_version": CONTRACT_VERSION,
        "config": config,
        "inputs": inputs,
    }
    return hashlib.sha256(canonical_json(payload).encode()).hexdigest()


# ---------------------------------------------------------------------------- verification


def file_sha256(path: str | Path) -> str:
    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def entry_files(d: Path) -> dict[str, Path]:
    """Every file under the entry folder ``d`` (relative posix path -> path), subfolders
    included, the top-level ``meta.json`` left out."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(d):
        dirnames.sort()
        for name in sorted(filenames):
            p = Path(dirpath) / name
            rel = p.relative_to(d).as_posix()
            if rel != META:
                out[rel] = p
    return out


def files_record(d: Path) -> dict[str, dict]:
    """The ``files`` map of ``meta.json`` for the files now in ``d``."""
    return {rel: {"size": p.stat().st_size, "sha256": file_sha256(p)} for rel, p in entry_files(d).items()}


def _meta_digest(meta: dict) -> str:
    body = {k: v for k, v in meta.items() if k != "meta_sha256"}
    return hashlib.sha256(canonical_json(body).encode()).hexdigest()


def _meta_text(meta: dict) -> str:
    """What :func:`write_json` writes for a JSON-native ``meta``."""
    return json.dumps(meta, indent=2, sort_keys=True) + "\n"


def _check(
    d: Path, stage: str, scan_id: str, key: str | None, name: str | None = None
) -> tuple[str | None, dict | None]:
    """(why ``d`` is not a valid committed entry or None, its parsed meta.json or None);
    ``name``: the folder name the key must start with (default ``d``'s own)."""
    name = d.name if name is None else name
    try:
        text = (d / META).read_bytes().decode("utf-8")
    except FileNotFoundError:
        return "meta.json missing", None
    except (OSError, ValueError) as exc:
        return f"meta.json unreadable ({exc})", None
    try:
        meta = json.loads(text)
    except ValueError as exc:
        return f"meta.json malformed ({exc})", None
    if not isinstance(meta, dict):
        return "meta.json malformed (not an object)", None
    if "files" not in meta and "meta_sha256" not in meta:
        return "written by an older headprep without checksums: cannot be verified", meta
    if meta.get("meta_sha256") != _meta_digest(meta) or _meta_text(meta) != text:
        return "meta.json changed (its own checksum does not match)", meta
    k = meta.get("key")
    if not (isinstance(k, str) and k[:16] == name and key in (None, k)):
        return f"key mismatch (meta.json holds {str(k)[:16]!r}, expected {(key or name)[:16]!r})", meta
    if meta.get("stage") != stage or meta.get("scan_id") != scan_id:
        return f"meta.json names stage {meta.get('stage')!r}, scan {meta.get('scan_id')!r}", meta
    if meta.get("status") != "ok":
        return f"status {meta.get('status')!r}", meta
    files = meta.get("files")
    if not isinstance(files, dict) or not all(
        isinstance(r, dict) and isinstance(r.get("size"), int) and isinstance(r.get("sha256"), str)
        for r in files.values()
    ):
        return "meta.json malformed (files map)", meta
    found = entry_files(d)
    if missing := sorted(set(files) - set(found)):
        return f"{missing[0]} missing", meta
    if extra := sorted(set(found) - set(files)):
        return f"unexpected file {extra[0]}", meta
    for rel, rec in files.items():
        try:
            size = found[rel].stat().st_size
        except OSError as exc:
            return f"{rel} unreadable ({exc})", meta
        if size != rec["size"]:
            return f"{rel}: {size} bytes, meta.json records {rec['size']}", meta
    for rel, rec in files.items():
        try:
            digest = file_sha256(found[rel])
        except OSError as exc:
            return f"{rel} unreadable ({exc})", meta
        if digest != rec["sha256"]:
            return f"{rel}: sha256 differs from meta.json", meta
    return None, meta


def check_entry(d: str | Path, stage: str, scan_id: str, key: str | None = None) -> str | None:
    """Why the folder ``d`` is not a valid committed entry of ``stage`` / ``scan_id`` (and of
    ``key`` if given; else of the key its name starts), or None when it is."""
    return _check(Path(d), stage, scan_id, key)[0]


# ---------------------------------------------------------------------------- the cache


@dataclass(frozen=True)
class Entry:
    stage: str
    scan_id: str
    key: str
    path: Path


@dataclass(frozen=True)
class CorruptEntry:
    """A bad entry found by a lookup and moved aside."""

    stage: str
    scan_id: str
    key16: str
    reason: str
    moved_to: Path

    def warning(self, then: str = "recomputing") -> str:
        return (
            f"[E202] corrupt cache entry: moved to {self.moved_to}, {then} "
            f"({self.stage} {self.key16}: {self.reason})"
        )


class Cache:
    """A cache rooted at a folder.

    Corrupt entries found by :meth:`lookup` / :meth:`latest` are moved aside and collected
    in ``self.corrupt`` (:meth:`take_corrupt` hands them over, e.g. to a run's summary); with
    ``log_corrupt`` each is also logged as a warning when found.
    """

    def __init__(self, root: str | Path, log_corrupt: bool = True) -> None:
        self.root = Path(root)
        self.log_corrupt = log_corrupt
        self.corrupt: list[CorruptEntry] = []

    def scan_dir(self, stage: str, scan_id: str) -> Path:
        return self.root / stage / scan_id

    def entry_dir(self, stage: str, scan_id: str, key: str) -> Path:
        return self.scan_dir(stage, scan_id) / key[:16]

    def take_corrupt(self) -> list[CorruptEntry]:
        out, self.corrupt = self.corrupt, []
        return out

    def lookup(self, stage: str, scan_id: str, key: str) -> Entry | None:
        """The committed, verified artifact for this key, or None. A bad entry under the key
        is moved aside (see the module docstring) and the lookup is a miss."""
        d = self.entry_dir(stage, scan_id, key)
        if not os.path.lexists(d):
            return None
        reason = check_entry(d, stage, scan_id, key)
        if reason is None:
            return Entry(stage, scan_id, key, d)
        if not self.move_aside(d, stage, scan_id, reason, key):
            return Entry(stage, scan_id, key, d)  # a concurrent --force swapped a good one in
        return None

    def move_aside(self, d: Path, stage: str, scan_id: str, reason: str, key: str | None = None) -> bool:
        """Move the bad entry ``d`` to ``.corrupt-<key16>-<random>`` and record it; False if it
        turned out good once moved (a concurrent ``--force`` write was read half-way: it is
        put back)."""
        key16 = (key or d.name)[:16]
        dest = d.parent / f".corrupt-{key16}-{uuid.uuid4().hex[:8]}"
        try:
            os.replace(d, dest)
        except FileNotFoundError:
            return True  # another reader moved it first (and reported it)
        except OSError as exc:
            raise CacheError(
                "E202",
                f"corrupt cache entry {d} ({reason}) cannot be moved aside: {exc}",
                "check the cache folder's permissions, or delete the entry by hand",
            ) from exc
        if _check(dest, stage, scan_id, key, name=d.name)[0] is None:
            try:
                os.rename(dest, d)
            except OSError:
                shutil.rmtree(dest, ignore_errors=True)  # a writer has filled the key again
            return not os.path.isdir(d) or check_entry(d, stage, scan_id, key) is not None
        bad = CorruptEntry(stage, scan_id, key16, reason, dest)
        self.corrupt.append(bad)
        if self.log_corrupt:
            LOG.warning("%s", bad.warning("rerun 'headprep run' to recompute it"))
        return True

    def read_meta(self, entry: Entry) -> dict:
        return read_json(entry.path / META)

    def latest(self, stage: str, scan_id: str, where: Callable[[dict], bool] | None = None) -> Entry | None:
        """The most recently committed verified artifact of a stage for a scan (any key; with
        ``where``, the newest whose ``meta.json`` it accepts); bad entries met on the way
        (newest first) are moved aside."""
        d = self.scan_dir(stage, scan_id)
        if not d.is_dir():
            return None
        candidates = []
        for sub in d.iterdir():
            if sub.name.startswith(".") or not sub.is_dir():
                continue
            try:
                mtime = (sub / META).stat().st_mtime_ns  # meta.json holds no timestamps
            except OSError:
                mtime = -1
            candidates.append((mtime, sub.name, sub))
        for _, _, sub in sorted(candidates, reverse=True):
            reason, meta = _check(sub, stage, scan_id, None)
            if reason is None:
                if where is None or where(meta):
                    return Entry(stage, scan_id, meta["key"], sub)
                continue
            if not self.move_aside(sub, stage, scan_id, reason):
                return self.latest(stage, scan_id, where)
        return None

    def write(
        self,
        stage: str,
        scan_id: str,
        key: str,
        fill: Callable[[Path], None],
        meta: dict,
        *,
        replace: bool = False,
    ) -> Entry:
        """Create an artifact atomically: ``fill(tmpdir)`` writes the files, then
        ``meta.json`` (with every file's size and sha256) is written and the folder renamed
        into place.

        If a valid entry of the same key is there (another process committed it meanwhile),
        it is kept (same key means same content) and ours is discarded, unless ``replace``
        (``--force``): then ours takes its place and the old one is removed afterwards.
        """
        final = self.entry_dir(stage, scan_id, key)
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = final.parent / f".tmp-{key[:16]}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        tmp.mkdir()
        old = None
        try:
            fill(tmp)
            full_meta = {
                "key": key,
                "stage": stage,
                "scan_id": scan_id,
                "status": "ok",
                "headprep_version": __version__,
                **meta,
            }
            full_meta = json.loads(canonical_json(full_meta))  # JSON-native: re-serialises identically
            full_meta["files"] = files_record(tmp)
            full_meta["meta_sha256"] = _meta_digest(full_meta)
            write_json(tmp / META, full_meta)
            _fsync_tree(tmp)
            if os.path.lexists(final):
                if not replace and self.lookup(stage, scan_id, key) is not None:
                    shutil.rmtree(tmp, ignore_errors=True)
                    return Entry(stage, scan_id, key, final)
                # the entry --force recomputes, or an invalid leftover lookup could not take
                old = final.parent / f".trash-{key[:16]}-{uuid.uuid4().hex[:8]}"
                try:
                    os.replace(final, old)
                except FileNotFoundError:
                    old = None
            try:
                os.replace(tmp, final)
            except OSError:
                # Lost a race with a concurrent writer of the same key: keep theirs.
                if self.lookup(stage, scan_id, key) is None:
                    raise
                shutil.rmtree(tmp, ignore_errors=True)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            if old is not None and not os.path.lexists(final):
                try:
                    os.replace(old, final)  # put the old entry back rather than lose it
                    old = None
                except OSError:
                    pass
            raise
        finally:
            if old is not None:
                shutil.rmtree(old, ignore_errors=True)
        return Entry(stage, scan_id, key, final)

    def record_failure(self, stage: str, scan_id: str, key: str, error: dict) -> None:
        """Keep the last failure of a scan/stage for ``headprep status`` (outside any key dir)."""
        d = self.scan_dir(stage, scan_id)
        d.mkdir(parents=True, exist_ok=True)
        tmp = d / f".failure-{uuid.uuid4().hex[:8]}.json"
        write_json(tmp, {"key": key, "time": time.time(), **error})
        os.replace(tmp, d / "failure.json")

    def clear_failure(self, stage: str, scan_id: str) -> None:
        p = self.scan_dir(stage, scan_id) / "failure.json"
        p.unlink(missing_ok=True)

    def failure(self, stage: str, scan_id: str) -> dict | None:
        p = self.scan_dir(stage, scan_id) / "failure.json"
        try:
            return read_json(p)
        except (OSError, ValueError):
            return None

    def require(self, stage: str, scan_id: str, key: str) -> Entry:
        """The verified entry of this key; E202 if a corrupt one was just moved aside, E201
        if there is none."""
        n_bad = len(self.corrupt)
        entry = self.lookup(stage, scan_id, key)
        if entry is None and len(self.corrupt) > n_bad:
            bad = self.corrupt[-1]
            raise CacheError(
                "E202",
                f"corrupt {stage!r} output for scan {scan_id!r} ({bad.reason}): moved to {bad.moved_to}",
                f"run 'headprep run --until {stage}' to recompute it",
            )
        if entry is None:
            raise CacheError(
                "E201",
                f"no {stage!r} output for scan {scan_id!r} (key {key[:16]})",
                f"run 'headprep {stage}' or 'headprep run --until {stage}'",
            )
        return entry


_LOAD_ERRORS = (OSError, ValueError, KeyError, IndexError, TypeError, EOFError, zipfile.BadZipFile)


def load_output(entry: Entry, output_cls):
    """``output_cls.load(entry.path)``; a file that still fails to load (after verification
    only a stage's own bug can cause that) is a coded E202, never a traceback."""
    try:
        return output_cls.load(entry.path)
    except HeadprepError:
        raise
    except _LOAD_ERRORS as exc:
        raise CacheError(
            "E202",
            f"cached {entry.stage!r} output of scan {entry.scan_id!r} cannot be loaded ({entry.path}): "
            f"{type(exc).__name__}: {exc}",
            f"move it aside with 'headprep cache verify --fix' or rerun with --force; if it comes back, "
            f"report it (a {entry.stage!r} bug)",
        ) from exc


def _fsync_tree(d: Path) -> None:
    for p in entry_files(d).values():
        with open(p, "rb") as fh:
            os.fsync(fh.fileno())
    with open(d / META, "rb") as fh:
        os.fsync(fh.fileno())
