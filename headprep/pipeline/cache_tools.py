"""``headprep cache verify`` and ``headprep cache prune``: check and clean a whole cache.

``verify`` runs :func:`headprep.cache.check_entry` (sizes and sha256 of every file against
``meta.json``) on every entry ``<cache>/<stage>/<scan_id>/<key16>/`` and lists the bad ones
with the reason; ``--fix`` moves them aside (``.corrupt-*``, as a run's lookup would). Exit 1
when any entry is bad (moved aside or not), 0 when all are good.

``prune`` lists what a manifest + config no longer needs: every entry whose key no built
stage of any manifest row has (:func:`headprep.pipeline.runner.stage_keys`), and the ``.tmp-*``
(crashed writes), ``.trash-*`` (interrupted replacements) and ``.corrupt-*`` (moved-aside
bad entries) folders whose newest file is older than ``--tmp-age`` hours; ``--apply``
removes them (entries are first renamed to ``.trash-*``, so a concurrent reader never sees
half an entry). Scans whose keys cannot be computed (their mesh is missing, ...) keep all
their entries. A cache in which the manifest + config references no entry at all is
refused with ``--apply`` (most likely the wrong ``--config``). Entries that another config
still uses are removed too: prune with the config(s) you run, while no run with another
config writes to the cache.
"""

from __future__ import annotations

import os
import shutil
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from rich.console import Console

from headprep.cache import LEFTOVER_PREFIXES, Cache, check_entry, entry_files
from headprep.errors import HeadprepError


def _out(console: Console, text: str) -> None:
    console.print(text, markup=False, highlight=False, soft_wrap=True)


def _mb(n: int) -> str:
    return f"{n / 1e6:.1f} MB"


def _require_cache(root: Path) -> None:
    if not Path(root).is_dir():
        raise HeadprepError(
            "E902", f"no cache folder at {root}", "pass --cache DIR (the folder 'headprep run' wrote)"
        )


def _stage_names() -> tuple[str, ...]:
    from headprep.stages import STAGE_ORDER

    return STAGE_ORDER


def _dirs(d: Path) -> list[Path]:
    try:
        return sorted(p for p in d.iterdir() if p.is_dir())
    except OSError:
        return []


def iter_scan_dirs(root: Path) -> Iterator[tuple[str, str, Path]]:
    """(stage, scan id, folder) of every ``<cache>/<stage>/<scan_id>/``."""
    for stage in _stage_names():
        for sd in _dirs(Path(root) / stage):
            if not sd.name.startswith("."):
                yield stage, sd.name, sd


def iter_entries(root: Path) -> Iterator[tuple[str, str, Path]]:
    """(stage, scan id, folder) of every entry (hidden leftovers left out)."""
    for stage, sid, sd in iter_scan_dirs(root):
        for d in _dirs(sd):
            if not d.name.startswith("."):
                yield stage, sid, d


def tree_bytes(d: Path) -> int:
    total = 0
    for dirpath, _, filenames in os.walk(d):
        for name in filenames:
            try:
                total += os.lstat(os.path.join(dirpath, name)).st_size
            except OSError:
                pass
    return total


def _newest_mtime(d: Path) -> float:
    newest = d.stat().st_mtime
    for dirpath, dirnames, filenames in os.walk(d):
        for name in dirnames + filenames:
            try:
                newest = max(newest, os.lstat(os.path.join(dirpath, name)).st_mtime)
            except OSError:
                pass
    return newest


# ---------------------------------------------------------------------------- verify


@dataclass
class BadEntry:
    path: Path
    reason: str
    moved_to: Path | None = None


@dataclass
class VerifyResult:
    checked: int = 0
    bytes: int = 0
    bad: list[BadEntry] = field(default_factory=list)


def verify_cache(root: str | Path, fix: bool = False) -> VerifyResult:
    """Check every entry of the cache; with ``fix`` move the bad ones aside."""
    root = Path(root)
    _require_cache(root)
    cache = Cache(root, log_corrupt=False)
    res = VerifyResult()
    for stage, sid, d in iter_entries(root):
        res.checked += 1
        res.bytes += sum(p.stat().st_size for p in entry_files(d).values() if p.is_file())
        reason = check_entry(d, stage, sid)
        if reason is None:
            continue
        bad = BadEntry(d, reason)
        if fix:
            cache.move_aside(d, stage, sid, reason)
            moved = cache.take_corrupt()
            bad.moved_to = moved[0].moved_to if moved else None
        res.bad.append(bad)
    return res


def run_verify(root: Path, fix: bool, console: Console) -> int:
    res = verify_cache(root, fix)
    for b in res.bad:
        where = f" -> moved to {b.moved_to}" if b.moved_to else ""
        _out(console, f"[E202] bad entry {b.path}: {b.reason}{where}")
    _out(console, f"checked {res.checked} entries ({_mb(res.bytes)}): {len(res.bad)} bad")
    if res.bad and not fix:
        _out(console, "  'headprep cache verify --fix' moves them aside; the next run recomputes them")
    return 1 if res.bad else 0


# ---------------------------------------------------------------------------- prune


@dataclass
class PruneItem:
    path: Path
    kind: str  # entry | leftover
    bytes: int
    why: str


@dataclass
class PrunePlan:
    items: list[PruneItem] = field(default_factory=list)
    kept: int = 0  # entries some key references (or of scans whose keys are unknown)
    referenced_found: int = 0  # entries a key of the manifest + config references
    unknown: dict[str, str] = field(default_factory=dict)  # scan id -> why its keys are unknown

    def total(self, kind: str | None = None) -> int:
        return sum(i.bytes for i in self.items if kind in (None, i.kind))


def referenced_keys(cfg, manifest) -> tuple[set[tuple[str, str, str]], dict[str, str]]:
    """{(stage, scan id, key16)} of every built stage of every manifest row, and the scans
    whose keys could not be computed (id -> coded reason)."""
    from headprep.pipeline.runner import stage_keys
    from headprep.stages import built_stages

    refs: set[tuple[str, str, str]] = set()
    unknown: dict[str, str] = {}
    stages = built_stages()
    for row in manifest.sorted_rows():
        try:
            keys: dict[str, str] = {}
            for s in stages:  # not every stage is upstream of the last: ask for each
                keys.update(stage_keys(s, row, cfg, manifest.root))
        except HeadprepError as exc:
            unknown[row.scan_id] = f"[{exc.code}] {exc.message}"
            continue
        refs.update((s, row.scan_id, k[:16]) for s, k in keys.items())
    return refs, unknown


def prune_plan(
    root: str | Path, cfg, manifest, tmp_age_hours: float = 24.0, now: float | None = None
) -> PrunePlan:
    root = Path(root)
    _require_cache(root)
    now = time.time() if now is None else now
    refs, unknown = referenced_keys(cfg, manifest)
    plan = PrunePlan(unknown=unknown)
    known_ids = {r[1] for r in refs}
    for stage, sid, sd in iter_scan_dirs(root):
        for d in _dirs(sd):
            if d.name.startswith(LEFTOVER_PREFIXES):
                age_h = (now - _newest_mtime(d)) / 3600
                if age_h >= tmp_age_hours:
                    plan.items.append(PruneItem(d, "leftover", tree_bytes(d), f"{age_h:.0f} h old"))
            elif d.name.startswith("."):
                continue
            elif (stage, sid, d.name) in refs:
                plan.kept += 1
                plan.referenced_found += 1
            elif sid in unknown:
                plan.kept += 1
            else:
                why = "key not referenced" if sid in known_ids else "scan not in the manifest"
                plan.items.append(PruneItem(d, "entry", tree_bytes(d), why))
    return plan


def apply_plan(plan: PrunePlan) -> int:
    """Remove what the plan lists; returns the bytes removed."""
    removed = 0
    for item in plan.items:
        target = item.path
        if item.kind == "entry":  # out of the key's place first: no reader sees half an entry
            target = item.path.parent / f".trash-{item.path.name}-{uuid.uuid4().hex[:8]}"
            try:
                os.replace(item.path, target)
            except FileNotFoundError:
                continue
        shutil.rmtree(target, ignore_errors=True)
        if not target.exists():
            removed += item.bytes
        try:
            item.path.parent.rmdir()  # the scan folder, once empty
        except OSError:
            pass
    return removed


def run_prune(
    root: Path,
    manifest_path: Path,
    config: Path | None,
    sets: list[str],
    apply: bool,
    tmp_age: float,
    dataset_root: Path | None,
    console: Console,
) -> int:
    from headprep.pipeline.config import load_config
    from headprep.scan.manifest import read_manifest

    if tmp_age < 0:
        raise HeadprepError("E902", f"--tmp-age {tmp_age}: must be >= 0 hours", "e.g. --tmp-age 24")
    cfg = load_config(config, sets)
    manifest = read_manifest(manifest_path, dataset_root)
    plan = prune_plan(root, cfg, manifest, tmp_age)
    for item in plan.items:
        _out(console, f"{_mb(item.bytes):>10}  {item.path}  ({item.kind}: {item.why})")
    for sid, why in plan.unknown.items():
        _out(console, f"kept every entry of scan {sid!r}: its keys are unknown ({why})")
    n_entries = sum(i.kind == "entry" for i in plan.items)
    n_left = len(plan.items) - n_entries
    _out(
        console,
        f"unreferenced entries: {n_entries} ({_mb(plan.total('entry'))}); leftovers older than "
        f"{tmp_age:g} h: {n_left} ({_mb(plan.total('leftover'))}); total {_mb(plan.total())}; "
        f"kept {plan.kept} entries",
    )
    if n_entries and not plan.referenced_found and not plan.unknown:
        msg = "no entry of this cache is referenced by the manifest + config"
        if apply:
            raise HeadprepError(
                "E902",
                f"{msg}: refusing to remove them all",
                "pass the --config / --set the cache was built with (to empty a cache, delete its folder)",
            )
        _out(console, f"warning: {msg} (is --config right?)")
    if not apply:
        if plan.items:
            _out(console, "dry run: --apply removes them")
        return 0
    removed = apply_plan(plan)
    _out(console, f"removed {_mb(removed)}")
    return 0
