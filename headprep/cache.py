"""Content-addressed stage cache.

Layout: ``<cache>/<stage>/<scan_id>/<key16>/`` holding the stage's files plus ``meta.json``
(written last: it is the commit marker and the lockfile). A key is the sha256 of the
canonical JSON of {stage, stage version, headprep contract version, semantic config,
inputs}; inputs hold the upstream artifacts' keys and the raw scan's content hash (and the
FLAME files' hash for stages that use FLAME), so a change upstream invalidates everything
downstream.

Writes go to a temporary folder in the same scan folder and are renamed into place with
``os.replace``; a crash leaves at worst a ``.tmp-*`` folder that no lookup ever takes for a
result (only folders whose ``meta.json`` holds the full expected key count).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from headprep import __version__
from headprep.artifacts import canonical_json, read_json, write_json
from headprep.errors import CacheError

CONTRACT_VERSION = 1
META = "meta.json"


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


@dataclass(frozen=True)
class Entry:
    stage: str
    scan_id: str
    key: str
    path: Path


class Cache:
    """A cache rooted at a folder."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    def scan_dir(self, stage: str, scan_id: str) -> Path:
        return self.root / stage / scan_id

    def entry_dir(self, stage: str, scan_id: str, key: str) -> Path:
        return self.scan_dir(stage, scan_id) / key[:16]

    def lookup(self, stage: str, scan_id: str, key: str) -> Entry | None:
        """The committed artifact for this key, or None. A folder without a matching
        ``meta.json`` (a crash mid-write, another key's collision) is never returned."""
        d = self.entry_dir(stage, scan_id, key)
        meta_path = d / META
        if not meta_path.is_file():
            return None
        try:
            meta = read_json(meta_path)
        except (OSError, ValueError):
            return None
        if meta.get("key") != key or meta.get("status") != "ok":
            return None
        return Entry(stage, scan_id, key, d)

    def read_meta(self, entry: Entry) -> dict:
        return read_json(entry.path / META)

    def latest(self, stage: str, scan_id: str) -> Entry | None:
        """The most recently committed artifact of a stage for a scan (any key)."""
        d = self.scan_dir(stage, scan_id)
        best = None
        if not d.is_dir():
            return None
        for sub in d.iterdir():
            mp = sub / META
            if sub.name.startswith(".") or not mp.is_file():
                continue
            try:
                meta = read_json(mp)
            except (OSError, ValueError):
                continue
            mtime = mp.stat().st_mtime_ns  # meta.json holds no timestamps (byte-identical artifacts)
            if meta.get("status") == "ok" and (best is None or mtime > best[0]):
                best = (mtime, Entry(stage, scan_id, meta["key"], sub))
        return best[1] if best else None

    def write(self, stage: str, scan_id: str, key: str, fill: Callable[[Path], None], meta: dict) -> Entry:
        """Create an artifact atomically: ``fill(tmpdir)`` writes the files, then
        ``meta.json`` is written and the folder renamed into place.

        If another process committed the same key meanwhile, its result is kept (same key
        means same content) and ours is discarded.
        """
        final = self.entry_dir(stage, scan_id, key)
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = final.parent / f".tmp-{key[:16]}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        tmp.mkdir()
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
            write_json(tmp / META, full_meta)
            _fsync_dir(tmp)
            if final.exists():
                if self.lookup(stage, scan_id, key) is not None:
                    shutil.rmtree(tmp, ignore_errors=True)
                    return Entry(stage, scan_id, key, final)
                # An invalid leftover under our key: move it aside, then take its place.
                trash = final.parent / f".trash-{uuid.uuid4().hex[:8]}"
                os.replace(final, trash)
                shutil.rmtree(trash, ignore_errors=True)
            try:
                os.replace(tmp, final)
            except OSError:
                # Lost a race with a concurrent writer of the same key: keep theirs.
                if self.lookup(stage, scan_id, key) is None:
                    raise
                shutil.rmtree(tmp, ignore_errors=True)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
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
        entry = self.lookup(stage, scan_id, key)
        if entry is None:
            raise CacheError(
                "E201",
                f"no {stage!r} output for scan {scan_id!r} (key {key[:16]})",
                f"run 'headprep {stage}' or 'headprep run --until {stage}'",
            )
        return entry


def _fsync_dir(d: Path) -> None:
    for p in d.iterdir():
        if p.is_file():
            with open(p, "rb") as fh:
                os.fsync(fh.fileno())
