"""Drive stages over the scans of a manifest: keys, cache lookups, execution, summaries.

The per-scan unit of work (:func:`execute_task`) is a plain function of plain data, so the
same code runs in-process, in a local process pool or as a Ray task. Stages never see the
cache: this module loads their inputs, calls ``run`` and commits the ``Output`` atomically.
"""

from __future__ import annotations

import hashlib
import logging
import os
import time
import traceback
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from headprep.artifacts import write_json
from headprep.cache import Cache, stage_key
from headprep.config import PipelineConfig
from headprep.errors import CacheError, HeadprepError
from headprep.manifest import Manifest, ScanRow, resolve_inside
from headprep.scan import load_scan, scan_content_hash
from headprep.stages import STAGE_ORDER, get_spec

LOG = logging.getLogger("headprep")


@dataclass(frozen=True)
class Task:
    """One stage on one scan, as plain data (picklable for any executor)."""

    stage: str
    row: ScanRow
    config_json: str
    cache_root: str
    dataset_root: str
    force: bool = False


@dataclass
class TaskResult:
    stage: str
    scan_id: str
    status: str  # computed | cached | failed
    key: str = ""
    seconds: float = 0.0
    error: dict | None = None
    warnings: list[str] = field(default_factory=list)


@dataclass
class StageSummary:
    stage: str
    computed: int = 0
    cached: int = 0
    failed: list[dict] = field(default_factory=list)
    blocked: list[str] = field(default_factory=list)
    warnings: dict[str, list[str]] = field(default_factory=dict)
    wall_s: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.failed and not self.blocked


# ---------------------------------------------------------------------------- keys


@lru_cache(maxsize=4096)
def _scan_hash(mesh: str, texture: str, mtime_ns: int, size: int) -> str:
    return scan_content_hash(Path(mesh), Path(texture) if texture else None)


def scan_hash(row: ScanRow, root: Path) -> str:
    mesh = resolve_inside(root, row.mesh, row.scan_id)
    tex = resolve_inside(root, row.texture, row.scan_id) if row.texture else None
    if not mesh.is_file():
        from headprep.errors import InputError

        raise InputError(
            "E101", f"scan {row.scan_id!r}: mesh file not found ({mesh})", "fix the manifest's mesh path"
        )
    st = mesh.stat()
    return _scan_hash(str(mesh), str(tex) if tex and tex.is_file() else "", st.st_mtime_ns, st.st_size)


@lru_cache(maxsize=16)
def _flame_hash(flame_json: str) -> str:
    from headprep.config import FlameConfig
    from headprep.flame.source import flame_files_hash

    return flame_files_hash(FlameConfig.model_validate_json(flame_json))


def stage_keys(stage: str, row: ScanRow, cfg: PipelineConfig, root: Path) -> dict[str, str]:
    """Keys of ``stage`` and all its upstream stages for one scan."""
    keys: dict[str, str] = {}
    raw = scan_hash(row, root)
    scan_info = {"scan": raw, "unit": row.unit, "up": row.up, "forward": row.forward}

    def key_of(name: str) -> str:
        if name in keys:
            return keys[name]
        spec = get_spec(name)
        if spec is None:
            raise HeadprepError("E901", f"stage {name!r} is not built yet", "see README, 'Status'")
        inputs = {"scan": scan_info, "upstream": {u: key_of(u) for u in spec.upstream}}
        if spec.needs_flame:
            inputs["flame"] = {
                "config": cfg.flame.semantic_dict(),
                "files": _flame_hash(cfg.flame.model_dump_json()),
            }
        section = getattr(cfg, spec.config_key)
        k = stage_key(name, spec.version, {"stage": section.semantic_dict(), "seed": cfg.run.seed}, inputs)
        keys[name] = k
        return k

    key_of(stage)
    return keys


def scan_seed(base: int, scan_id: str, stage: str) -> np.random.Generator:
    digest = hashlib.sha256(f"{scan_id}\0{stage}".encode()).digest()
    return np.random.default_rng([base, int.from_bytes(digest[:8], "little")])


# ---------------------------------------------------------------------------- execution


def execute_task(task: Task) -> TaskResult:
    """Run one stage on one scan (or find it cached). Never raises for per-scan errors."""
    t0 = time.perf_counter()
    cfg = PipelineConfig.model_validate_json(task.config_json)
    cache = Cache(task.cache_root)
    root = Path(task.dataset_root)
    sid = task.row.scan_id
    key = ""
    try:
        keys = stage_keys(task.stage, task.row, cfg, root)
        key = keys[task.stage]
        if not task.force and cache.lookup(task.stage, sid, key) is not None:
            return TaskResult(task.stage, sid, "cached", key, time.perf_counter() - t0)
        spec = get_spec(task.stage)
        inputs = {}
        for up in spec.upstream:
            entry = cache.lookup(up, sid, keys[up])
            if entry is None:
                raise CacheError(
                    "E201",
                    f"no {up!r} output for scan {sid!r} (key {keys[up][:16]})",
                    f"run 'headprep {up}' or 'headprep run --until {task.stage}'",
                )
            inputs[up] = get_spec(up).output_cls.load(entry.path)
        scan = _load_row(task.row, root)
        flame = _flame(cfg.flame.model_dump_json()) if spec.needs_flame else None
        section = getattr(cfg, spec.config_key)
        out = spec.run(section, inputs, scan, rng=scan_seed(cfg.run.seed, sid, task.stage), flame=flame)
        meta = {
            "inputs": {u: keys[u] for u in spec.upstream},
            "stage_version": spec.version,
            "warnings": list(scan.warnings),
        }
        cache.write(task.stage, sid, key, out.save, meta)
        cache.clear_failure(task.stage, sid)
        return TaskResult(
            task.stage, sid, "computed", key, time.perf_counter() - t0, warnings=list(scan.warnings)
        )
    except HeadprepError as exc:
        err = exc.to_dict()
    except MemoryError:
        err = {
            "code": "E697",
            "message": f"scan {sid!r}: out of memory in {task.stage}",
            "hint": "run with fewer --workers or decimate the scan",
        }
    except Exception as exc:  # a bug or a library failure: keep the batch going
        LOG.debug("unexpected failure", exc_info=True)
        err = {
            "code": "E699",
            "message": f"scan {sid!r}: unexpected {type(exc).__name__} in {task.stage}: {exc}",
            "hint": "rerun with -V for the traceback and report it",
            "traceback": traceback.format_exc(limit=8),
        }
    try:
        cache.record_failure(task.stage, sid, key, err)
    except OSError:
        pass
    return TaskResult(task.stage, sid, "failed", key, time.perf_counter() - t0, error=err)


def _load_row(row: ScanRow, root: Path):
    mesh = resolve_inside(root, row.mesh, row.scan_id)
    tex = resolve_inside(root, row.texture, row.scan_id) if row.texture else None
    return load_scan(
        mesh,
        scan_id=row.scan_id,
        unit=row.unit,
        texture_path=tex,
        up=row.up or None,
        forward=row.forward or None,
        allowed_root=root,
    )


@lru_cache(maxsize=4)
def _flame(flame_json: str):
    from headprep.config import FlameConfig
    from headprep.flame.source import get_flame

    return get_flame(FlameConfig.model_validate_json(flame_json))


# ---------------------------------------------------------------------------- stages


def select_rows(
    manifest: Manifest,
    shard: tuple[int, int] | None = None,
    splits: tuple[str, ...] = ("train", "val", "test"),
) -> list[ScanRow]:
    """Rows of the chosen splits, sorted by scan id; ``shard=(i, n)`` keeps the rows whose
    scan-id hash falls in slice i of n (deterministic, no coordinator)."""
    rows = [r for r in manifest.sorted_rows() if r.split in splits]
    if shard is not None:
        i, n = shard
        rows = [r for r in rows if int(hashlib.sha256(r.scan_id.encode()).hexdigest()[:8], 16) % n == i]
    return rows


def run_stage(
    stage: str,
    cfg: PipelineConfig,
    manifest: Manifest,
    cache_root: Path,
    *,
    executor,
    rows: list[ScanRow],
    force: bool = False,
    blocked: set[str] | None = None,
    progress=None,
) -> StageSummary:
    """Run one stage over ``rows`` with ``executor`` (see :mod:`headprep.executors`)."""
    t0 = time.perf_counter()
    summary = StageSummary(stage)
    blocked = blocked or set()
    cfg_json = cfg.model_dump_json()
    tasks = []
    for r in rows:
        if r.scan_id in blocked:
            summary.blocked.append(r.scan_id)
            continue
        tasks.append(Task(stage, r, cfg_json, str(cache_root), str(manifest.root), force))
    task_id = progress.add_task(stage, total=len(tasks), rate="") if progress else None
    done = 0
    for res in executor.map(execute_task, tasks):
        done += 1
        if res.status == "computed":
            summary.computed += 1
        elif res.status == "cached":
            summary.cached += 1
        else:
            summary.failed.append({"scan_id": res.scan_id, **(res.error or {})})
        if res.warnings:
            summary.warnings[res.scan_id] = res.warnings
        if progress:
            el = time.perf_counter() - t0
            progress.update(task_id, advance=1, rate=f"{done / el:.2f} scans/s" if el > 0 else "")
    summary.wall_s = time.perf_counter() - t0
    return summary


def run_pipeline(
    stages: list[str],
    cfg: PipelineConfig,
    manifest: Manifest,
    cache_root: Path,
    *,
    executor,
    rows: list[ScanRow],
    force: bool = False,
    keep_going: bool = False,
    progress=None,
    on_stage=None,
) -> list[StageSummary]:
    """Run stages in order. A scan that fails a stage is blocked downstream. Without
    ``keep_going`` the run stops after the first stage with a failure."""
    summaries, blocked = [], set()
    for stage in stages:
        s = run_stage(
            stage,
            cfg,
            manifest,
            cache_root,
            executor=executor,
            rows=rows,
            force=force,
            blocked=blocked,
            progress=progress,
        )
        summaries.append(s)
        if on_stage:
            on_stage(s)
        blocked |= {f["scan_id"] for f in s.failed} | set(s.blocked)
        if s.failed and not keep_going:
            break
    write_summary(cache_root, summaries, cfg)
    return summaries


def write_summary(cache_root: Path, summaries: list[StageSummary], cfg: PipelineConfig) -> Path:
    d = Path(cache_root) / "runs"
    d.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S") + f"-{os.getpid()}"
    path = d / f"{stamp}.json"
    write_json(path, {"config": cfg.name, "stages": [asdict(s) for s in summaries]})
    return path


# ---------------------------------------------------------------------------- status


def scan_status(
    cfg: PipelineConfig, manifest: Manifest, cache_root: Path, rows: list[ScanRow], stages: list[str]
) -> dict[str, dict[str, str]]:
    """stage -> scan_id -> cached | stale | failed | missing | error:<code>."""
    cache = Cache(cache_root)
    out: dict[str, dict[str, str]] = {s: {} for s in stages}
    for r in rows:
        try:
            keys = stage_keys(stages[-1], r, cfg, manifest.root) if stages else {}
        except HeadprepError as exc:
            for s in stages:
                out[s][r.scan_id] = f"error:{exc.code}"
            continue
        for s in stages:
            k = keys.get(s)
            if k and cache.lookup(s, r.scan_id, k):
                out[s][r.scan_id] = "cached"
            elif (f := cache.failure(s, r.scan_id)) and f.get("key") == k:
                out[s][r.scan_id] = f"failed:{f.get('code')}"
            elif cache.latest(s, r.scan_id):
                out[s][r.scan_id] = "stale"
            else:
                out[s][r.scan_id] = "missing"
    return out


__all__ = [
    "STAGE_ORDER",
    "StageSummary",
    "Task",
    "TaskResult",
    "execute_task",
    "run_pipeline",
    "run_stage",
    "scan_status",
    "select_rows",
    "stage_keys",
]
