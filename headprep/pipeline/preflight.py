"""Checks made once, before any scan is processed, by ``headprep run`` and every stage command.

A run that cannot succeed should say so in seconds, not after hours of render and landmarks
on every scan. :func:`preflight` checks, in this order, and raises the first problem as one
coded error with the next step:

1. **cache path** (E203): ``--cache`` is, or can become, a folder (:func:`check_cache`).
2. **manifest rows** (E111 / E101 / E103): every selected row's mesh (and its manifest
   texture) lies inside the dataset root, exists and can be opened for reading. What
   :func:`headprep.scan.manifest.read_manifest` already checks (columns, scan ids, unique ids,
   units, axes, sha256 cells) is not repeated; a file's content (empty, truncated, NaN) is
   the scan loader's business, per scan. With ``--keep-going`` these per-scan problems are
   a warning instead (those scans fail with the same codes, the others run).
3. **cache writable** (E203): an existing cache folder gets a probe file (created and
   removed); a missing one needs a writable parent. A cache that cannot be written is
   still fine when every requested output is already in it (a fully cached run only reads;
   checked by entry presence, without hashing contents twice).
4. **free space** (E204): ``shutil.disk_usage`` of the cache's file system against
   :data:`BYTES_PER_SCAN` per requested stage times the scans that have no folder of that
   stage in the cache yet (all selected scans with ``--force``), times :data:`SPACE_MARGIN`.
   Scans that already have a folder are taken as cached, so rerunning a cached run on a
   nearly full disk is not refused; the estimate can therefore be low after a config
   change (then a full disk is still caught per scan, E696).
4b. **pymeshlab** (E644): when ``clean`` runs (``clean.enabled``), the package is found
   (``importlib.util.find_spec``; the coordinator does not import it).

Then the checks of the environment the stages run in (:func:`check_environment`), sent
through the run's executor, so they run where the scans will (a pool worker, a Ray node) and
the coordinator stays free of torch, dlib and OpenGL; a local pool gets one copy per worker
the run will use (:func:`warm_workers`), so its workers load side by side, and each keeps
what it loaded for its first scan:

5. **FLAME** (E501-E503): when a requested stage uses FLAME (``SPEC.needs_flame``), the
   model the config selects is loaded (real files: the safe loader; stand-in: built), so
   missing or bad files stop the run before render starts.
6. **render backend** (E610): when ``render`` is requested with ``render.backend =
   "pyrender"``, an OpenGL context (OSMesa / EGL) is created. ``auto`` falls back to
   embree by design and ``embree`` needs no GL, so neither is checked.
7. **dlib model** (E619): when ``landmarks`` is requested, ``dlib`` imports and the 68-point
   model file of ``face-recognition-models`` is there and readable.

The checks do not depend on what is cached (except 3 and 4), so they always run. Measured
on the 6-scan demo (``pipelines/demo.toml``, all five stages, 2-core dev machine shared
with benchmarks): 1.7 s in-process (``--workers 1``: nearly all of it importing torch and
building the stand-in model, which the run then reuses), 2.3 s with ``--workers 2`` (the
pool workers' start-up, which the run would pay anyway, and the same loading, kept for
their first scans); the coordinator then still holds no torch, dlib or OpenGL. Warm
(everything loaded), the checks take under 0.01 s.
"""

from __future__ import annotations

import logging
import os
import shutil
import stat
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from headprep import stages as stage_registry
from headprep.errors import CacheError, HeadprepError, InputError, StageError
from headprep.scan.manifest import Manifest, ScanRow, resolve_inside
from headprep.scan.pathcheck import check_cache, path_problem

LOG = logging.getLogger("headprep")

# Cache bytes one scan adds per stage, measured on a demo scan with the default config
# (benchmarks/RESULTS.md, "Cache footprint": 9.9 MB per scan with compact storage, issue
# 16). render scales with its pixel count (views x image_size^2) relative to the default
# render config; the others with nothing. clean stores a mesh only for a scan it changed
# (the demo scans: their small holes are closed) and a working copy above clean.face_budget.
BYTES_PER_SCAN = {
    "clean": 0.21e6,
    "render": 2.0e6,
    "landmarks": 0.47e6,
    "fit-flame": 0.74e6,
    "sample": 4.36e6,
    "skin-targets": 2.12e6,
}
SPACE_MARGIN = 1.1  # run summaries, failure records, temporary folders while committing
LISTED = 5  # problems named in one error message


@dataclass
class PreflightResult:
    """What the checks found (nothing fatal: that was raised)."""

    seconds: float = 0.0
    flame: dict | None = None  # {"source", "name"} of the FLAME model, when a requested stage uses it
    warnings: list[str] = field(default_factory=list)  # shown before the run
    bytes_needed: float = 0.0
    bytes_free: int | None = None


@dataclass(frozen=True)
class EnvTask:
    """What :func:`check_environment` checks (plain data: it travels to a worker)."""

    config_json: str
    stages: tuple[str, ...]
    needs_flame: bool


def preflight(
    cfg,
    manifest: Manifest,
    rows: list[ScanRow],
    stages: list[str],
    cache_root: str | Path,
    *,
    keep_going: bool = False,
    force: bool = False,
    executor=None,
) -> PreflightResult:
    """Run the checks of the module docstring for ``stages`` on ``rows``; the environment
    checks go through ``executor`` (``None``: in this process).

    Raises:
        HeadprepError: the first problem (E203, E111, E101, E103, E204, E501-E503, E610,
            E619; E698 when the worker running the environment checks died).
    """
    from headprep.pipeline.executors import Died

    t0 = time.perf_counter()
    res = PreflightResult()
    cache_root = check_cache(cache_root)
    _check_rows(manifest, rows, keep_going, res)
    _check_cache_space(cfg, manifest, rows, stages, Path(cache_root), force, res)
    if "clean" in stages and cfg.clean.enabled:
        _check_pymeshlab()
    specs = [stage_registry.get_spec(s) for s in stages]
    task = EnvTask(
        cfg.model_dump_json(), tuple(stages), any(getattr(sp, "needs_flame", False) for sp in specs)
    )
    if task.needs_flame or "landmarks" in stages or ("render" in stages and cfg.render.backend == "pyrender"):
        copies = warm_workers(executor, len(rows))
        results = (
            [check_environment(task)]
            if executor is None
            else list(executor.map(check_environment, [task] * copies))
        )
        for got in results:
            if isinstance(got, Died) or got is None:
                raise HeadprepError(
                    "E698",
                    f"the worker checking FLAME / OpenGL / dlib died: {getattr(got, 'message', got)}",
                    "rerun with --workers 1 -V to see which check fails",
                )
            if got["error"]:
                raise HeadprepError(**got["error"])
        res.flame = results[0]["flame"]
    res.seconds = time.perf_counter() - t0
    LOG.info("preflight: %.2f s for %d scans, stages %s", res.seconds, len(rows), ", ".join(stages))
    return res


def warm_workers(executor, n_rows: int) -> int:
    """How many copies of the environment check go to ``executor``: one per pool worker the
    run will use (``min(workers, rows, CPUs)``), so that every worker loads torch, FLAME,
    OpenGL and dlib at once, during the preflight, instead of the second and later ones
    starting only when the scans are handed out (on 2 cores that was a whole worker's
    start-up, ~4 s, on one core while the other idled). In-process and Ray: one."""
    workers = getattr(executor, "workers", None)
    if not isinstance(workers, int) or getattr(executor, "name", "") != "local":
        return 1
    return max(1, min(workers, n_rows, os.cpu_count() or 1))


def _check_pymeshlab() -> None:
    """E644 when the clean stage's pymeshlab is not installed (found, not imported: cheap)."""
    import importlib.util

    if importlib.util.find_spec("pymeshlab") is None:
        raise StageError(
            "E644",
            "the clean stage needs pymeshlab, which is not installed",
            "pip install pymeshlab (requirements.txt), or set clean.enabled=false",
        )


def check_environment(task: EnvTask) -> dict:
    """Checks 5-7 of the module docstring, where the stages run. Returns ``{"flame":
    {"source", "name"} | None, "error": {"code", "message", "hint"} | None}`` (plain data:
    the result comes back from a worker)."""
    from headprep.pipeline.config import PipelineConfig

    cfg = PipelineConfig.model_validate_json(task.config_json)
    flame = None
    try:
        if task.needs_flame:
            from headprep.flame.source import flame_info

            flame = flame_info(cfg.flame)  # get_flame: FlameFileError E501-E503 (memoised for the run)
        if "render" in task.stages and cfg.render.backend == "pyrender":
            _check_gl()
        if "landmarks" in task.stages:
            _check_dlib()
    except HeadprepError as exc:
        return {"flame": flame, "error": exc.to_dict()}
    return {"flame": flame, "error": None}


# ---------------------------------------------------------------------------- manifest rows


def _row_problem(root: Path, row: ScanRow) -> HeadprepError | None:
    """Why a row's mesh (or manifest texture) cannot be read, or None."""
    try:
        targets = [("mesh", resolve_inside(root, row.mesh, row.scan_id))]
        if row.texture:
            targets.append(("texture", resolve_inside(root, row.texture, row.scan_id)))
    except HeadprepError as exc:
        return exc
    for what, path in targets:
        try:
            st = os.stat(path)
            if not stat.S_ISREG(st.st_mode):
                raise FileNotFoundError
            with open(path, "rb") as fh:
                fh.read(1)
        except (FileNotFoundError, NotADirectoryError):
            return InputError(
                "E101", f"scan {row.scan_id!r}: {what} file not found ({path})", "fix the manifest's path"
            )
        except OSError as exc:
            return InputError(
                "E103",
                f"scan {row.scan_id!r}: cannot read {path}: {exc.strerror or exc}",
                "check the file's permissions and the manifest's path (names: at most 255 bytes)",
            )
    return None


def _check_rows(manifest: Manifest, rows: list[ScanRow], keep_going: bool, res: PreflightResult) -> None:
    problems = [p for p in (_row_problem(Path(manifest.root), r) for r in rows) if p is not None]
    if not problems:
        return
    shown = "; ".join(f"[{p.code}] {p.message}" for p in problems[:LISTED])
    more = f"; and {len(problems) - LISTED} more" if len(problems) > LISTED else ""
    if keep_going:
        res.warnings.append(
            f"{len(problems)} of {len(rows)} scans cannot be read and will fail (--keep-going runs "
            f"the others): {shown}{more}"
        )
        return
    first = problems[0]
    if len(problems) == 1:
        raise InputError(first.code, first.message, f"{first.hint}; or pass --keep-going to run the others")
    raise InputError(
        first.code,
        f"{len(problems)} of {len(rows)} scans cannot be read: {shown}{more}",
        "fix the manifest's paths (or drop those rows), or pass --keep-going to run the others",
    )


# ---------------------------------------------------------------------------- environment


def _check_gl() -> None:
    from headprep.imaging import backends as rb

    if not rb.gl_available():
        raise StageError(
            "E610",
            f"render.backend is 'pyrender' but no OpenGL context can be made: {rb._GL.get('error')}",
            "install libosmesa6 (or set PYOPENGL_PLATFORM=egl with a GPU), or use "
            "--set render.backend=embree (or auto)",
        )


def _check_dlib() -> None:
    from headprep.imaging.face2d import predictor_path

    try:
        import dlib  # noqa: F401
    except ImportError as exc:
        raise StageError("E619", f"dlib cannot be imported ({exc})", "pip install dlib") from exc
    path = Path(predictor_path())  # E619 when face-recognition-models is not installed
    try:
        ok = path.stat().st_size > 0
        with open(path, "rb") as fh:
            fh.read(1)
    except OSError:
        ok = False
    if not ok:
        raise StageError(
            "E619",
            f"dlib's 68-point landmark model is missing or unreadable ({path})",
            "pip install --force-reinstall face-recognition-models==0.3.0",
        )


# ---------------------------------------------------------------------------- cache


def _probe_write(folder: Path) -> str | None:
    """Why ``folder`` cannot be written (a probe file is created and removed), or None."""
    try:
        fd, name = tempfile.mkstemp(prefix=".preflight-", dir=folder)
    except OSError as exc:
        return f"cannot be written: {exc.strerror or exc}"
    os.close(fd)
    try:
        os.unlink(name)
    except OSError:
        pass
    return None


def _all_cached(cfg, manifest: Manifest, rows: list[ScanRow], stages: list[str], cache_root: Path) -> bool:
    """Whether every requested output of every row has a committed entry (its meta.json)."""
    from headprep.cache import META, Cache
    from headprep.pipeline.runner import stage_keys

    cache = Cache(cache_root)
    for row in rows:
        try:
            keys: dict[str, str] = {}
            for s in stages:
                keys.update(stage_keys(s, row, cfg, manifest.root))
        except (HeadprepError, OSError):
            return False
        if not all((cache.entry_dir(s, row.scan_id, keys[s]) / META).is_file() for s in stages):
            return False
    return True


def estimate_bytes(cfg, stages: list[str], n_scans: dict[str, int]) -> dict[str, float]:
    """Cache bytes the stages will add: :data:`BYTES_PER_SCAN` times ``n_scans[stage]``."""
    from headprep.stages import render as render_stage

    default = render_stage.Config()
    scale = (
        len(render_stage.default_views(cfg.render))
        * cfg.render.image_size**2
        / (len(render_stage.default_views(default)) * default.image_size**2)
    )
    out = {}
    for s in stages:
        per = BYTES_PER_SCAN.get(s, 0.0) * (scale if s == "render" else 1.0)
        out[s] = per * n_scans.get(s, 0)
    return out


def _scans_without_folder(cache_root: Path, stage: str, rows: list[ScanRow]) -> int:
    try:
        have = {e.name for e in os.scandir(cache_root / stage) if e.is_dir()}
    except OSError:
        have = set()
    return sum(r.scan_id not in have for r in rows)


def _size(n: float) -> str:
    return f"{n / 1e9:.2f} GB" if n >= 1e8 else f"{n / 1e6:.1f} MB"


def _check_cache_space(
    cfg, manifest: Manifest, rows: list[ScanRow], stages: list[str], cache_root: Path, force: bool, res
) -> None:
    exists = cache_root.is_dir()
    problem = _probe_write(cache_root) if exists else path_problem(cache_root, "dir", writable=True)
    if problem:
        if exists and rows and _all_cached(cfg, manifest, rows, stages, cache_root):
            res.warnings.append(
                f"the cache {cache_root} {problem}; every requested output is in it, so this run "
                "only reads it"
            )
            return
        raise CacheError(
            "E203",
            f"--cache {cache_root} {problem}, and this run has outputs to write",
            "make the cache folder writable (or pass another --cache) and rerun; "
            "a read-only cache can serve only a fully cached run",
        )
    n = {s: len(rows) if force else _scans_without_folder(cache_root, s, rows) for s in stages}
    need = estimate_bytes(cfg, stages, n)
    total = sum(need.values()) * SPACE_MARGIN
    anchor = cache_root if exists else next(p for p in cache_root.absolute().parents if p.is_dir())
    try:
        free = shutil.disk_usage(anchor).free
    except OSError:
        return
    res.bytes_needed, res.bytes_free = total, free
    if total > free:
        parts = ", ".join(f"{s} {_size(v)} ({n[s]} scans)" for s, v in need.items() if v)
        raise CacheError(
            "E204",
            f"not enough free space for the cache {cache_root}: about {_size(total)} needed "
            f"({parts}, plus {round((SPACE_MARGIN - 1) * 100)} % margin), {_size(free)} free",
            "free disk space, point --cache at a bigger disk, or run part of the manifest "
            "(--shard i/n); estimate: headprep.pipeline.preflight.BYTES_PER_SCAN",
        )
