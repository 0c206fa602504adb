"""The keys and the lookup of imported ``fit-flame`` entries (``[fit_import]``), for the runner.

``headprep import ganhead-fits DIR`` (:mod:`headprep.export.import_fits`) turns the GANHead
authors' ``<id>_flame.pkl`` files into ``fit-flame`` cache entries; this module says under
which key such an entry lives and finds it, so that :mod:`headprep.pipeline.runner` can key
and read imported fits without depending on the command that writes them.

An imported entry lives where
fit-flame's do (``<cache>/fit-flame/<scan_id>/<key16>/``) under its own key,
:func:`imported_key`: ``stage_key("fit-flame", IMPORT_VERSION, {source: "ganhead-pkl",
scan_frame, the QA settings, seed}, {scan, pkl sha256, reference mesh sha256, FLAME})``.
It depends on the pkl's bytes, not on the landmarks or on ``[fit_flame]``'s fitting
settings, and never equals an own fit's key. Where a stage before fit-flame is *implicit*
(``StageSpec.implicit``: a scan clean-up whose mesh the later stages read) its key is part
of the import key too, since sample / skin-targets see it only through fit-flame's key.

The switch is the config section ``[fit_import]`` (:class:`headprep.pipeline.config.FitImportConfig`):
with ``source = "imported"`` and ``dir`` the imported folder,
:func:`headprep.pipeline.runner.stage_keys` gives fit-flame this key (so sample / skin-targets keys,
their cache entries and training's dataset key follow it), and the runner never fits a
scan under it: a scan not imported is E636. Why a config switch rather than, say, a
pointer file in the cache: keys stay pure functions of the inputs and the config
(``stage_keys`` sees no cache), a changed pkl changes every downstream key by itself, and
one config file says which fits a run used. Why not a field of ``[fit_flame]``: every
field there enters the own fits' key (a new one would re-key every cached fit), and it is
the fitting algorithm's config.

Error codes: E631 no pkl for a scan; E635 no mesh beside the pkl with ``scan_frame =
"beside"``; E636 ``source = "imported"`` but the scan's pkl was not imported into this
cache; E402 ``source = "imported"`` without ``dir``.
"""

from __future__ import annotations

import os
from pathlib import Path

from headprep.cache import Cache, Entry, file_sha256, stage_key
from headprep.errors import CacheError, ConfigError, StageError
from headprep.scan.manifest import resolve_inside

IMPORT_VERSION = 1  # bump when the conversion or the QA changes
SOURCE = "ganhead-pkl"
MESH_SUFFIXES = (".obj", ".ply")  # a mesh beside the pkl, in this order
QA_FIELDS = (  # fit_flame settings the import's QA uses (they enter the import key)
    "n_samples",
    "report_gate_mm",
    "gate_mm",
    "max_s2m_median_mm",
    "max_s2m_p90_mm",
    "max_abs_beta",
    "max_abs_expr",
    "max_pose_rad",
    "min_face_coverage",
)


def pkl_path(folder: Path, scan_id: str) -> Path | None:
    """``folder/<id>_flame.pkl`` or ``folder/<id>/<id>_flame.pkl`` (first found), or None."""
    for p in (Path(folder) / f"{scan_id}_flame.pkl", Path(folder) / scan_id / f"{scan_id}_flame.pkl"):
        if p.is_file():
            return p
    return None


def resolve_frame(mode: str, pkl: Path, scan_id: str, scan_path: Path) -> tuple[str, Path | None]:
    """(``"beside"`` / ``"manifest"``, the mesh the pkl describes when beside) for ``mode``."""
    beside = next(
        (pkl.parent / f"{scan_id}{s}" for s in MESH_SUFFIXES if (pkl.parent / f"{scan_id}{s}").is_file()),
        None,
    )
    if beside is not None and os.path.samefile(beside, scan_path):
        beside = None  # the pkl sits next to the manifest's own scan file
    if mode == "manifest" or (mode == "auto" and beside is None):
        return "manifest", None
    if beside is None:
        raise StageError(
            "E635",
            f"scan {scan_id!r}: fit_import.scan_frame = 'beside' but there is no {scan_id}.obj / .ply "
            f"next to {pkl} (other than the manifest's own scan)",
            "put the exported <id>.obj next to the pkl, or set fit_import.scan_frame = 'manifest'",
        )
    return "beside", beside


_HASHES: dict[tuple[str, int, int], str] = {}


def memo_sha256(path: Path) -> str:
    """File sha256, memoised while the file's size and mtime are unchanged."""
    st = path.stat()
    k = (os.path.abspath(path), st.st_size, st.st_mtime_ns)
    if k not in _HASHES:
        if len(_HASHES) > 65536:
            _HASHES.clear()
        _HASHES[k] = file_sha256(path)
    return _HASHES[k]


def _folder(cfg) -> Path:
    if not cfg.fit_import.dir:
        raise ConfigError(
            "E402",
            "fit_import.source = 'imported' needs fit_import.dir (the folder of the <id>_flame.pkl files)",
            "--set fit_import.dir=DIR (the folder given to 'headprep import ganhead-fits DIR')",
        )
    return Path(cfg.fit_import.dir)


def imported_key(
    row, cfg, root: Path, scan_info: dict, flame_inputs: dict, upstream: dict | None = None
) -> str:
    """The fit-flame key of a scan's imported pkl (module docstring); E631 / E635 / E402.
    ``upstream``: keys of the implicit stages before fit-flame (clean, where it exists),
    whose meshes the stages after fit-flame read."""
    folder = _folder(cfg)
    pkl = pkl_path(folder, row.scan_id)
    if pkl is None:
        raise StageError(
            "E631",
            f"scan {row.scan_id!r}: no {row.scan_id}_flame.pkl in {folder} (nor in {folder / row.scan_id})",
            "add it and run 'headprep import ganhead-fits', drop the scan from the manifest, or set "
            "fit_import.source = 'fit'",
        )
    mesh = resolve_inside(root, row.mesh, row.scan_id)
    mode, ref = resolve_frame(cfg.fit_import.scan_frame, pkl, row.scan_id, mesh)
    config = {
        "source": SOURCE,
        "scan_frame": mode,
        "qa": {k: _plain(getattr(cfg.fit_flame, k)) for k in QA_FIELDS},
        "seed": {"base": cfg.run.seed, "per_scan": "content"},
    }
    inputs = {
        "scan": scan_info,
        "pkl": memo_sha256(pkl),
        "reference_mesh": None if ref is None else memo_sha256(ref),
        "flame": flame_inputs,
    }
    if upstream:
        inputs["upstream"] = dict(upstream)
    return stage_key("fit-flame", IMPORT_VERSION, config, inputs)


def _plain(v):
    return list(v) if isinstance(v, tuple) else v


def require_imported(cache: Cache, row, key: str) -> Entry:
    """The scan's imported entry under ``key`` (verified): E202 corrupt, E636 not imported."""
    try:
        return cache.require("fit-flame", row.scan_id, key)
    except CacheError as exc:
        if exc.code != "E201":
            raise
        raise StageError(
            "E636",
            f"scan {row.scan_id!r}: fit_import.source = 'imported' but its pkl is not imported into "
            f"{cache.root} (fit-flame key {key[:16]}; a changed pkl, [fit_import] or FLAME needs a "
            "new import)",
            "run 'headprep import ganhead-fits DIR' with the same --manifest, --cache and --config",
        ) from exc
