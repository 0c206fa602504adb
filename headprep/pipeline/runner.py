"""Drive stages over the scans of a manifest: keys, cache lookups, execution, summaries.

The per-scan unit of work (:func:`execute_chain`: one scan, its stages in order) is a plain
function of plain data, so the same code runs in-process, in a local process pool or as a
Ray task. Stages never see the
cache: this module loads their inputs, calls ``run`` and commits the ``Output`` atomically.
"""

from __future__ import annotations

import errno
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
from headprep.cache import META, Cache, load_output, stage_key
from headprep.errors import CacheError, HeadprepError
from headprep.geometry.raycast import MeshRaycaster
from headprep.pipeline.config import PipelineConfig
from headprep.pipeline.executors import Died
from headprep.pipeline.fit_import import imported_key, require_imported
from headprep.scan.load import read_scan, scan_content_hash
from headprep.scan.manifest import Manifest, ScanRow, resolve_inside
from headprep.stages import STAGE_ORDER, get_spec

LOG = logging.getLogger("headprep")


@dataclass
class TaskResult:
    stage: str
    scan_id: str
    status: str  # computed | cached | failed
    key: str = ""
    seconds: float = 0.0
    error: dict | None = None
    warnings: list[str] = field(default_factory=list)
    flags: list[str] = field(default_factory=list)  # quality flags of the output (fit-flame)
    qa: str = ""  # the output's one-line summary, for stages that have one (clean: what it changed)


@dataclass
class StageSummary:
    stage: str
    computed: int = 0
    cached: int = 0
    failed: list[dict] = field(default_factory=list)
    blocked: list[str] = field(default_factory=list)
    not_run: list[str] = field(default_factory=list)  # cancelled after a failure (no --keep-going)
    warnings: dict[str, list[str]] = field(default_factory=dict)
    wall_s: float = 0.0  # seconds spent in this stage, summed over its scans (workers run in parallel)
    flagged: dict[str, list[str]] = field(default_factory=dict)  # scan id -> reasons (see output_flags)
    flame: dict | None = None  # {"source", "name"} of the FLAME model, for stages that use FLAME
    qa: dict[str, str] = field(default_factory=dict)  # scan id -> the output's summary line (clean)
    scan_s: dict[str, float] = field(default_factory=dict)  # scan id -> seconds of this stage (computed)

    @property
    def ok(self) -> bool:
        return not self.failed and not self.blocked and not self.not_run


# ---------------------------------------------------------------------------- keys


def scan_hash(row: ScanRow, root: Path) -> str:
    """The raw scan's content hash: the mesh and every file its load reads (MTL, textures,
    the manifest's texture), by name and content, never a file outside ``root``; E101 when
    the mesh is missing, E113 when the row's ``sha256`` differs. Memoised in
    :func:`headprep.scan.load.scan_inputs` while the files' stats are unchanged."""
    mesh = resolve_inside(root, row.mesh, row.scan_id)
    tex = resolve_inside(root, row.texture, row.scan_id) if row.texture else None
    return scan_content_hash(mesh, tex, allowed_root=root, expected_sha256=row.sha256, scan_id=row.scan_id)


@lru_cache(maxsize=16)
def _flame_hash(flame_json: str) -> str:
    from headprep.flame.config import FlameConfig
    from headprep.flame.source import flame_files_hash

    return flame_files_hash(FlameConfig.model_validate_json(flame_json))


def imported_fit_key(name: str, row: ScanRow, cfg: PipelineConfig, root: Path, scan_info: dict, key_of):
    """With ``fit_import.source = "imported"``, fit-flame's key is the import's (from the
    pkl's bytes, the scan and FLAME, not the landmarks: :func:`headprep.pipeline.fit_import.imported_key`)
    and fit-flame is never computed, only found (E636 when not imported); else None. The
    implicit stages upstream of fit-flame (clean) keep their keys: the stages after it read
    their meshes."""
    if name != "fit-flame" or cfg.fit_import.source != "imported":
        return None
    implicit, todo = {}, list(get_spec(name).upstream)
    while todo:
        spec = get_spec(up := todo.pop())
        if spec is not None and getattr(spec, "implicit", False):
            implicit[up] = key_of(up)
        todo += list(spec.upstream) if spec is not None else []
    flame = {"config": cfg.flame.semantic_dict(), "files": _flame_hash(cfg.flame.model_dump_json())}
    return imported_key(row, cfg, root, scan_info, flame, implicit)


def stage_keys(stage: str, row: ScanRow, cfg: PipelineConfig, root: Path) -> dict[str, str]:
    """Keys of ``stage`` and all its upstream stages for one scan."""
    keys: dict[str, str] = {}
    raw = scan_hash(row, root)
    scan_info = {"scan": raw, "unit": row.unit, "up": row.up, "forward": row.forward}

    def key_of(name: str) -> str:
        if name in keys:
            return keys[name]
        if (imported := imported_fit_key(name, row, cfg, root, scan_info, key_of)) is not None:
            keys[name] = imported
            return imported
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
        seed = {"base": cfg.run.seed, "per_scan": "content"}  # see scan_seed
        k = stage_key(name, spec.version, {"stage": section.semantic_dict(), "seed": seed}, inputs)
        keys[name] = k
        return k

    key_of(stage)
    return keys


def output_flags(stage: str, output_json: dict) -> list[str]:
    """The quality flags of a stage output (its ``output.json``): for ``fit-flame``,
    ``"implausible"`` when ``plausible`` is false, then every entry of ``flags``; none for
    the other stages. A scan with any is *flagged*: counted in the run summary, marked in
    ``status`` and the report, left out of ``export ganhead`` unless ``--include-flagged``."""
    if stage != "fit-flame":
        return []
    reasons = [] if output_json.get("plausible", True) else ["implausible"]
    return reasons + [str(f) for f in output_json.get("flags", [])]


def entry_flags(stage: str, entry_path: Path) -> list[str]:
    """:func:`output_flags` of a cache entry (``[]`` when its ``output.json`` is unreadable)."""
    if stage != "fit-flame":
        return []
    from headprep.artifacts import read_json

    try:
        return output_flags(stage, read_json(Path(entry_path) / "output.json"))
    except (OSError, ValueError):
        return []


def scan_seed(base: int, scan_content: str, stage: str) -> np.random.Generator:
    """The random stream of one stage on one scan, from the run's seed and the scan's
    *content* hash (never its id): the same mesh under two ids gets the same samples and the
    same fit, and everything the stream depends on is in the stage key."""
    digest = hashlib.sha256(f"{scan_content}\0{stage}".encode()).digest()
    return np.random.default_rng([base, int.from_bytes(digest[:8], "little")])


# ---------------------------------------------------------------------------- execution


@dataclass(frozen=True)
class ChainTask:
    """Several stages, in order, on one scan (the unit :func:`run_pipeline` schedules)."""

    stages: tuple[str, ...]
    row: ScanRow
    config_json: str
    cache_root: str
    dataset_root: str
    force: bool = False


def execute_chain(task: ChainTask) -> list[TaskResult]:
    """Run ``task.stages`` in order on one scan; stop at the first failure.

    The scan is parsed once for the whole chain (and only if some stage has to compute);
    every stage still reads its upstream outputs from the cache, exactly as a stage run on
    its own does, so a chain writes the same bytes as stage-by-stage runs. Returns one
    result per stage attempted (the stages after a failure are not attempted). Never
    raises for per-scan errors.
    """
    cfg = PipelineConfig.model_validate_json(task.config_json)
    cache = Cache(task.cache_root, log_corrupt=False)  # E202s go into the results' warnings
    root = Path(task.dataset_root)
    loaded: dict = {}  # the parsed scan and the meshes clean made of it (read-only: stages share them)

    def scan_once(kind: str = "raw", clean_key: str | None = None):
        """The raw scan (parsed once), or with ``clean_key`` the mesh of ``kind`` ("working",
        "full") that the clean entry of that key holds for it (:func:`cleaned_scan`)."""
        if "raw" not in loaded:
            loaded["raw"] = _freeze(_load_row(task.row, root))
        if kind == "raw" or clean_key is None:
            return loaded["raw"]
        if kind not in loaded:
            loaded[kind] = _freeze(cleaned_scan(cache, task.row, clean_key, loaded["raw"], kind, loaded))
        return loaded[kind]

    results = []
    try:
        for stage in task.stages:
            res = _execute_stage(stage, task.row, cfg, cache, root, task.force, scan_once)
            res.warnings = [bad.warning() for bad in cache.take_corrupt()] + res.warnings
            results.append(res)
            if res.status == "failed":
                break
    finally:
        MeshRaycaster.clear_shared()  # the chain's BVH (render + landmarks) goes with its scan
    return results


def cleaned_scan(cache: Cache, row: ScanRow, clean_key: str, raw, kind: str, memo: dict | None = None):
    """The mesh of ``kind`` ("working" or "full", :func:`headprep.stages.clean.scan_for`) the
    clean entry ``clean_key`` holds for ``raw`` (the raw scan where clean changed nothing);
    E201 when the entry is missing. ``memo`` keeps the loaded clean output between calls."""
    from headprep.stages.clean import full_mesh, scan_for

    memo = {} if memo is None else memo
    if "clean-output" not in memo:
        entry = cache.lookup("clean", row.scan_id, clean_key)
        if entry is None:
            raise CacheError(
                "E201",
                f"no 'clean' output for scan {row.scan_id!r} (key {clean_key[:16]})",
                "run 'headprep clean' or 'headprep run'",
            )
        memo["clean-output"] = load_output(entry, get_spec("clean").output_cls)
    out = memo["clean-output"]
    if kind == "working" and out.working is not None:
        return scan_for(raw, out, kind)
    if "clean-full" not in memo:  # decoded once for both kinds (and the BVH they share)
        memo["clean-full"] = full_mesh(out, raw)
    return scan_for(raw, out, kind, full=memo["clean-full"])


def entry_qa(stage: str, entry_path: Path) -> str:
    """The ``qa_line`` of a cached output that has one (clean), else ''."""
    if stage != "clean":
        return ""
    from headprep.artifacts import read_json

    try:
        return str(read_json(Path(entry_path) / "output.json").get("qa_line", ""))
    except (OSError, ValueError, AttributeError):
        return ""


def _freeze(scan):
    """Make the scan's arrays read-only: a stage that wrote into them would change the input
    of the next stage of its chain (it gets a clear ValueError instead)."""
    for name in ("vertices", "faces", "uv", "texture", "vertex_colors"):
        arr = getattr(scan, name)
        if isinstance(arr, np.ndarray):
            arr.setflags(write=False)
    return scan


def _execute_stage(
    stage: str, row: ScanRow, cfg: PipelineConfig, cache: Cache, root: Path, force: bool, scan_once
):
    t0 = time.perf_counter()
    sid = row.scan_id
    key = ""
    try:
        keys = stage_keys(stage, row, cfg, root)
        key = keys[stage]
        if stage == "fit-flame" and cfg.fit_import.source == "imported":  # found, never fitted here
            flags = entry_flags(stage, require_imported(cache, row, key).path)  # E636 / E202
            return TaskResult(stage, sid, "cached", key, time.perf_counter() - t0, flags=flags)
        if not force and (hit := cache.lookup(stage, sid, key)) is not None:
            flags = entry_flags(stage, hit.path)
            res = TaskResult(stage, sid, "cached", key, time.perf_counter() - t0, flags=flags)
            res.qa = entry_qa(stage, hit.path)
            return res
        spec = get_spec(stage)
        inputs = {}
        for up in spec.upstream:
            entry = cache.lookup(up, sid, keys[up])
            if entry is None:
                raise CacheError(
                    "E201",
                    f"no {up!r} output for scan {sid!r} (key {keys[up][:16]})",
                    f"run 'headprep {up}' or 'headprep run --until {stage}'",
                )
            inputs[up] = load_output(entry, get_spec(up).output_cls)
        # clean's working copy / full-resolution mesh where clean is upstream (StageSpec.scan)
        scan = scan_once(spec.scan, keys.get("clean") if stage != "clean" else None)
        flame = _flame(cfg.flame.model_dump_json()) if spec.needs_flame else None
        section = getattr(cfg, spec.config_key)
        rng = scan_seed(cfg.run.seed, scan_hash(row, root), stage)
        out = spec.run(section, inputs, scan, rng=rng, flame=flame)
        meta = {
            "inputs": {u: keys[u] for u in spec.upstream},
            "stage_version": spec.version,
            "warnings": list(scan.warnings),
            "computed_on": compute_platform(),
        }
        if flame is not None:  # which FLAME model made it (the key holds only its content hash)
            meta["flame"] = {"source": cfg.flame.source, "name": flame.name}
        cache.write(stage, sid, key, out.save, meta, replace=force)  # --force: the fresh result replaces
        cache.clear_failure(stage, sid)
        flags = output_flags(
            stage, {"plausible": getattr(out, "plausible", True), "flags": getattr(out, "flags", ())}
        )
        return TaskResult(
            stage,
            sid,
            "computed",
            key,
            time.perf_counter() - t0,
            warnings=list(scan.warnings),
            flags=flags,
            qa=str(getattr(out, "qa_line", "")),
        )
    except HeadprepError as exc:
        err = exc.to_dict()
    except MemoryError:
        err = {
            "code": "E697",
            "message": f"scan {sid!r}: out of memory in {stage}",
            "hint": "run with fewer --workers or decimate the scan",
        }
    except OSError as exc:
        err = _os_error(exc, sid, stage, cache.root, root, cache.entry_dir(stage, sid, key) if key else None)
        if err is None:  # not a file-system condition we can name: treat it as unexpected
            LOG.debug("unexpected failure", exc_info=True)
            err = _unexpected(exc, sid, stage)
    except Exception as exc:  # a bug or a library failure: keep the batch going
        LOG.debug("unexpected failure", exc_info=True)
        err = _unexpected(exc, sid, stage)
    try:
        cache.record_failure(stage, sid, key, err)
    except OSError:
        pass
    return TaskResult(stage, sid, "failed", key, time.perf_counter() - t0, error=err)


def _unexpected(exc: Exception, sid: str, stage: str) -> dict:
    return {
        "code": "E699",
        "message": f"scan {sid!r}: unexpected {type(exc).__name__} in {stage}: {exc}",
        "hint": "rerun with -V for the traceback and report it",
        "traceback": traceback.format_exc(limit=8),
    }


_NO_SPACE = (errno.ENOSPC, errno.EDQUOT)
_NO_WRITE = (errno.EROFS, errno.EACCES, errno.EPERM)


def _os_error(
    exc: OSError, sid: str, stage: str, cache_root: Path, data_root: Path, target: Path | None = None
) -> dict | None:
    """The coded error of a file-system failure in a stage, or None for any other OSError:
    E696 no space left (or quota), E203 the cache cannot be written (read-only, permission,
    a name too long), E103 a file of the dataset cannot be read (permission, a name too
    long, ...). ``target``: the entry being written, named when the error names no file
    (a write(2) that fails with ENOSPC does not)."""
    paths = [p for p in (exc.filename, exc.filename2) if p is not None]
    where = os.fspath(paths[0]) if paths else str(target or cache_root)
    in_cache = any(_under(p, cache_root) for p in paths)
    if exc.errno in _NO_SPACE:
        what = "no space left on device" if exc.errno == errno.ENOSPC else "disk quota exceeded"
        return {
            "code": "E696",
            "message": f"scan {sid!r}, stage {stage}: {what} writing {where}",
            "hint": "free disk space (or point --cache at a bigger disk) and rerun: what finished is cached",
        }
    if in_cache and exc.errno in (*_NO_WRITE, errno.ENAMETOOLONG):
        return {
            "code": "E203",
            "message": f"scan {sid!r}, stage {stage}: cannot write to the cache: {exc.strerror}: {where}",
            "hint": "make the cache folder writable (or pass another --cache) and rerun",
        }
    if paths and any(_under(p, data_root) for p in paths):
        return {
            "code": "E103",
            "message": f"scan {sid!r}: cannot read {where}: {exc.strerror}",
            "hint": "check the file and the manifest's path (names: at most 255 bytes)",
        }
    return None


def _under(path, root: Path) -> bool:
    try:
        return Path(os.path.abspath(path)).is_relative_to(os.path.abspath(root))
    except (TypeError, ValueError):
        return False


def _load_row(row: ScanRow, root: Path):
    mesh = resolve_inside(root, row.mesh, row.scan_id)
    tex = resolve_inside(root, row.texture, row.scan_id) if row.texture else None
    return read_scan(
        mesh,
        scan_id=row.scan_id,
        unit=row.unit,
        texture_path=tex,
        up=row.up or None,
        forward=row.forward or None,
        allowed_root=root,
    )


@lru_cache(maxsize=1)
def compute_platform() -> dict:
    """What an artifact's float bytes depend on beyond its key: the CPU kernels torch and
    numpy dispatch to and the library versions. Bytes are identical for one key on machines
    that agree on all of these; across CPU kinds (e.g. AVX2 vs AVX-512 vs
    ``ATEN_CPU_CAPABILITY=default``) fit and sample results agree within the tolerance
    measured in benchmarks/RESULTS.md ("Across CPU kinds"), not byte for byte. Recorded in
    each entry's meta.json, not in the key, so a shared cache stays shared."""
    import platform

    import torch

    return {
        "machine": platform.machine(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "torch": torch.__version__,
        "numpy": np.__version__,
    }


@lru_cache(maxsize=4)
def _flame(flame_json: str):
    from headprep.flame.config import FlameConfig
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
    flame_info: dict | None = None,
) -> list[StageSummary]:
    """Run ``stages`` over ``rows``: one :class:`ChainTask` per scan (all its stages, in order,
    in one worker: no barrier between stages, the scan parsed once). Implicit stages that a
    requested one depends on (clean) run first (:func:`headprep.stages.with_implicit`).

    A scan that fails a stage is blocked in the later stages. Without ``keep_going`` the
    first failure cancels the chains that have not started (they count as ``not_run``;
    running chains finish). Summaries are in stage order, their lists in row order, whatever the
    executor or the order in which chains finish.

    ``progress``: a ``rich.progress.Progress`` (bars on a terminal) or a
    :class:`headprep.pipeline.progress.PlainProgress` (plain lines elsewhere, each scan-stage's
    :class:`TaskResult` passed to its ``task_result``), or None.

    ``flame_info``: the ``{"source", "name"}`` of the config's FLAME model for the summaries
    of FLAME-using stages, when the caller has it (the preflight checks); else it is
    looked up here (loading the model in this process).
    """
    from headprep.stages import with_implicit

    t0 = time.perf_counter()
    started = time.time()  # wall clock, compared with cache entries' mtimes (_died_chain)
    stages = with_implicit(list(stages), get_spec)  # e.g. clean before render
    cfg_json = cfg.model_dump_json()
    summaries = {s: StageSummary(s) for s in stages}
    uses_flame = {s: getattr(get_spec(s), "needs_flame", False) for s in stages}
    info = (flame_info or _flame_info(cfg)) if any(uses_flame.values()) else None
    for s in stages:
        summaries[s].flame = info if uses_flame[s] else None
    chains = [ChainTask(tuple(stages), r, cfg_json, str(cache_root), str(manifest.root), force) for r in rows]
    # slots / left: for the plain lines outside a terminal (headprep.pipeline.progress);
    # rich keeps them unused
    slots = getattr(executor, "workers", 1 if getattr(executor, "name", "") == "local" else None)
    n = len(chains)
    bars = {}
    if progress:
        bars = {s: progress.add_task(s, total=n, rate="", slots=slots, left=n) for s in stages}
    on_result = getattr(progress, "task_result", None)  # one plain line per scan-stage
    stopped, n_done, n_seen = False, 0, 0
    for chain, got in zip(chains, executor.map(execute_chain, chains)):
        n_seen += 1
        if got is None:  # cancelled before it started
            for s in stages:
                summaries[s].not_run.append(chain.row.scan_id)
                if progress:
                    progress.update(bars[s], left=n - n_seen)
            continue
        if isinstance(got, Died):
            got = _died_chain(chain, cfg, got.message, started)
        failed = False
        for res in got:
            summ = summaries[res.stage]
            if res.status == "computed":
                summ.computed += 1
            elif res.status == "cached":
                summ.cached += 1
            else:
                failed = True
                summ.failed.append({"scan_id": res.scan_id, **(res.error or {})})
            if res.warnings:
                summ.warnings[res.scan_id] = res.warnings
            if res.flags:
                summ.flagged[res.scan_id] = res.flags
            if res.qa:
                summ.qa[res.scan_id] = res.qa
            summ.wall_s += res.seconds
            if res.status == "computed":
                summ.scan_s[res.scan_id] = round(res.seconds, 4)
            if on_result:
                on_result(res)
        for s in stages[len(got) :]:
            summaries[s].blocked.append(chain.row.scan_id)
        n_done += 1
        if progress:
            rate = f"{n_done / max(time.perf_counter() - t0, 1e-9):.2f} scans/s"
            for s in stages:
                progress.update(bars[s], advance=1, rate=rate, left=n - n_seen)
        if failed and not keep_going and not stopped:
            stopped = True
            executor.cancel()
    out = [summaries[s] for s in stages]
    for s in out:
        if on_stage:
            on_stage(s)
    try:
        write_summary(cache_root, out, cfg, info)
    except OSError as exc:  # a read-only cache can still serve a fully cached run
        LOG.warning(
            "run summary not written (%s: %s); the results above are complete, only "
            "'%s/runs/' misses this run",
            exc.strerror or type(exc).__name__,
            exc.filename or cache_root,
            cache_root,
        )
    return out


def _died_chain(chain: ChainTask, cfg: PipelineConfig, message: str, started: float) -> list[TaskResult]:
    """Results of a chain whose worker died: the stages found in the cache, then a failure
    (E698) at the first stage that is not.

    The worker's own results are lost with it, so a stage found in the cache counts as
    "cached" when its entry was committed before this run started (``started``, wall clock)
    and as "computed" when it was committed since: by the dead worker, as far as this
    process can tell (a concurrent run on the same cache could have written it too).
    """
    cache = Cache(chain.cache_root)
    root = Path(chain.dataset_root)
    sid = chain.row.scan_id
    out = []
    for stage in chain.stages:
        try:
            key = stage_keys(stage, chain.row, cfg, root)[stage]
        except (HeadprepError, OSError):
            key = ""
        entry = cache.lookup(stage, sid, key) if key else None
        if entry is not None:
            try:
                before = (entry.path / META).stat().st_mtime < started
            except OSError:
                before = False
            flags = entry_flags(stage, entry.path)
            out.append(TaskResult(stage, sid, "cached" if before else "computed", key, flags=flags))
            continue
        err = {
            "code": "E698",
            "message": f"scan {sid!r}, stage {stage}: {message}",
            "hint": "rerun; the cache keeps what finished (try fewer --workers if memory ran out)",
        }
        out.append(TaskResult(stage, sid, "failed", key, error=err))
        break
    return out


def _flame_info(cfg: PipelineConfig) -> dict:
    """{"source", "name"} of the config's FLAME model for the run summary; a model that
    cannot be loaded gives ``name: None`` and its error code (its stages failed with it)."""
    from headprep.flame.source import flame_info

    try:
        return flame_info(cfg.flame, _flame(cfg.flame.model_dump_json()))
    except HeadprepError as exc:
        return {"source": cfg.flame.source, "name": None, "error": exc.code}


def write_summary(
    cache_root: Path, summaries: list[StageSummary], cfg: PipelineConfig, flame: dict | None = None
) -> Path:
    """``<cache>/runs/<stamp>.json``: the config's name, the FLAME model (``None`` when no
    stage of the run uses FLAME) and every stage's summary."""
    d = Path(cache_root) / "runs"
    d.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S") + f"-{os.getpid()}"
    path = d / f"{stamp}.json"
    tmp = d / f".{stamp}.json.tmp"  # renamed into place: a full disk leaves no truncated summary
    try:
        write_json(tmp, {"config": cfg.name, "flame": flame, "stages": [asdict(s) for s in summaries]})
        os.replace(tmp, path)
    finally:
        if os.path.lexists(tmp):
            tmp.unlink()
    return path


# ---------------------------------------------------------------------------- status


def scan_status(
    cfg: PipelineConfig,
    manifest: Manifest,
    cache_root: Path,
    rows: list[ScanRow],
    stages: list[str],
    flagged: dict[str, list[str]] | None = None,
) -> dict[str, dict[str, str]]:
    """stage -> scan_id -> cached | stale | failed | missing | error:<code>.

    ``flagged``: filled with scan id -> :func:`output_flags` of every cached output that
    has any (in row order)."""
    cache = Cache(cache_root)
    out: dict[str, dict[str, str]] = {s: {} for s in stages}
    for r in rows:
        try:
            keys = stage_keys(stages[-1], r, cfg, manifest.root) if stages else {}
        except (HeadprepError, OSError) as exc:  # OSError: a scan file that cannot be read
            for s in stages:
                out[s][r.scan_id] = f"error:{getattr(exc, 'code', 'E103')}"
            continue
        for s in stages:
            k = keys.get(s)
            if k and (hit := cache.lookup(s, r.scan_id, k)):
                out[s][r.scan_id] = "cached"
                if flagged is not None and (reasons := entry_flags(s, hit.path)):
                    flagged.setdefault(r.scan_id, []).extend(reasons)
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
    "ChainTask",
    "TaskResult",
    "entry_flags",
    "execute_chain",
    "output_flags",
    "run_pipeline",
    "scan_status",
    "select_rows",
    "stage_keys",
]
