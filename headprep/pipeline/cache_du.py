"""``headprep cache du``: the cache's footprint per stage, and what a manifest would need.

Per stage: entries, scans, total bytes, and the footprint of one scan: the mean over scans of
their newest entry (with ``--manifest``: of the entries the manifest + config reference, so
exactly the config's cost). With ``--manifest`` also the bytes those referenced entries take,
what is not referenced (``headprep cache prune`` lists and removes it) and the projection for
every scan of the manifest (per-scan footprint x rows; a stage with no entry yet uses the
preflight estimate :data:`headprep.pipeline.preflight.BYTES_PER_SCAN`). Leftover ``.tmp-`` /
``.trash-`` / ``.corrupt-`` folders are counted apart. Sizes are file sizes (``st_size``)
in MB (10^6 bytes).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from rich.console import Console
from rich.table import Table

from headprep.cache import LEFTOVER_PREFIXES, META
from headprep.pipeline.cache_tools import _dirs, _require_cache, iter_scan_dirs, tree_bytes


@dataclass
class StageUsage:
    stage: str
    entries: int = 0
    bytes: int = 0
    newest: dict[str, int] = field(default_factory=dict)  # scan id -> bytes of its newest entry
    referenced: dict[str, int] = field(default_factory=dict)  # scan id -> bytes of the referenced entry

    @property
    def per_scan(self) -> float | None:
        """Bytes of one scan: the referenced entries' mean, else the newest entries' (None: no entry)."""
        sizes = self.referenced or self.newest
        return sum(sizes.values()) / len(sizes) if sizes else None


@dataclass
class Usage:
    stages: list[StageUsage]
    leftover_bytes: int = 0
    leftovers: int = 0
    manifest_rows: int | None = None
    unknown: dict[str, str] = field(default_factory=dict)  # scans whose keys are unknown

    def total(self, attr: str = "bytes") -> int:
        return sum(getattr(s, attr) for s in self.stages)


def _mtime(d: Path) -> float:
    try:
        return (d / META).stat().st_mtime
    except OSError:
        return 0.0


def disk_usage(root: str | Path, cfg=None, manifest=None) -> Usage:
    """The footprint of the cache at ``root``; with ``cfg`` + ``manifest`` also what their keys
    reference."""
    from headprep.stages import STAGE_ORDER

    root = Path(root)
    _require_cache(root)
    refs: set = set()
    unknown: dict[str, str] = {}
    if manifest is not None:
        from headprep.pipeline.cache_tools import referenced_keys

        refs, unknown = referenced_keys(cfg, manifest)
    by_stage = {s: StageUsage(s) for s in STAGE_ORDER}
    usage = Usage(list(by_stage.values()), unknown=unknown)
    if manifest is not None:
        usage.manifest_rows = len(manifest.sorted_rows())
    for stage, sid, sd in iter_scan_dirs(root):
        su = by_stage[stage]
        best = None
        for d in _dirs(sd):
            size = tree_bytes(d)
            if d.name.startswith(LEFTOVER_PREFIXES):
                usage.leftovers += 1
                usage.leftover_bytes += size
                continue
            if d.name.startswith("."):
                continue
            su.entries += 1
            su.bytes += size
            if (stage, sid, d.name) in refs:
                su.referenced[sid] = size
            if best is None or _mtime(d) > best[0]:
                best = (_mtime(d), size)
        if best is not None:
            su.newest[sid] = best[1]
    return usage


def _mb(n: float | None) -> str:
    return "-" if n is None else f"{n / 1e6:,.2f}"


def print_usage(console: Console, u: Usage) -> None:
    from headprep.pipeline.preflight import BYTES_PER_SCAN

    with_manifest = u.manifest_rows is not None
    cols = ["stage", "entries", "scans", "MB", "MB / scan"]
    if with_manifest:
        cols += ["referenced MB", f"need for {u.manifest_rows} scans, MB"]
    t = Table(*cols)
    need_total = 0.0
    for s in u.stages:
        row = [s.stage, str(s.entries), str(len(s.newest)), _mb(s.bytes), _mb(s.per_scan)]
        if with_manifest:
            per = s.per_scan if s.per_scan is not None else BYTES_PER_SCAN.get(s.stage, 0.0)
            need = per * u.manifest_rows
            need_total += need
            mark = "" if s.per_scan is not None else " (estimate)"
            row += [_mb(sum(s.referenced.values())), _mb(need) + mark]
        t.add_row(*row)
    per_total = sum(s.per_scan or 0.0 for s in u.stages)
    total = ["total", str(u.total("entries")), "", _mb(u.total()), _mb(per_total)]
    if with_manifest:
        total += [_mb(sum(sum(s.referenced.values()) for s in u.stages)), _mb(need_total)]
    t.add_row(*total, style="bold")
    console.print(t)
    console.print(
        f"leftovers (.tmp-/.trash-/.corrupt-): {u.leftovers} ({_mb(u.leftover_bytes)} MB)", highlight=False
    )
    if with_manifest:
        unref = u.total() - sum(sum(s.referenced.values()) for s in u.stages)
        console.print(
            f"not referenced by this manifest + config: {_mb(unref)} MB ('headprep cache prune' lists them)",
            highlight=False,
        )
        for sid, why in u.unknown.items():
            console.print(f"scan {sid!r}: keys unknown ({why})", highlight=False, markup=False)


def run_du(
    root: Path,
    manifest_path: Path | None,
    config: Path | None,
    sets: list[str],
    dataset_root: Path | None,
    console: Console,
) -> int:
    cfg = manifest = None
    if manifest_path is not None:
        from headprep.pipeline.config import load_config
        from headprep.scan.manifest import read_manifest

        cfg = load_config(config, sets)
        manifest = read_manifest(manifest_path, dataset_root)
    print_usage(console, disk_usage(root, cfg, manifest))
    return 0
