"""``headprep import ganhead-fits DIR``: the GANHead authors' ``<id>_flame.pkl`` files as
``fit-flame`` cache entries that ``sample``, ``skin-targets`` and ``train`` use like
headprep's own fits.

**What a pkl says** (reference/ganhead.md 2.2, ``preprocess.py``): ``scan'' ~ scale *
FLAME_m(pose, betas) + transl``, where FLAME_m is metric FLAME with zero translation and
scan'' is the OBJ's *raw* coordinates with y and z negated, then z-centred by the midpoint
of their z-range. The reference converts no unit, so the pkl's ``scale`` absorbs the OBJ's
unit and the import needs none. With ``D = diag(1, -1, -1)`` (a rotation) and ``zc`` that
midpoint, ``FLAME_m = (D p - zc e_z - transl) / scale`` for a scan point ``p``: a similarity,
stored as ``T_scan_to_flame = [D / scale | -(zc e_z + transl) / scale]``.

**Which mesh a pkl describes** (``fit_import.scan_frame``):

- ``manifest``: the manifest's scan file itself (the authors' FaceVerse fits, whose
  manifest rows are the raw FaceVerse OBJs);
- ``beside``: the ``<id>.obj`` (or ``.ply``) next to the pkl, which is what ``headprep
  export ganhead`` writes (a copy of the scan in metres, FaceVerse orientation). That mesh
  must have the manifest scan's vertices in the same order up to a similarity ``S``
  (Umeyama on all vertices, residual below :data:`REFERENCE_REL_TOL` of its size, else
  E635); then ``T_scan_to_flame = T_beside_to_flame S``;
- ``auto`` (default): ``beside`` when that mesh exists and is not the manifest's own file,
  else ``manifest``.

**The entry** is a ``fit-flame`` :class:`~headprep.stages.fit_flame.Output`: ``betas`` =
the pkl's first 100, ``expression`` its last 50, the five poses from ``pose``, ``transl`` =
0 (the pkl's translation is in ``T_scan_to_flame``), ``vertices`` = FLAME_m of the pkl's
parameters, ``scale`` = FLAME metres per scan unit. No landmarks were used: the landmark
fields are NaN. The scan-to-model errors are measured here as fit-flame reports them
(area-uniform scan samples, FLAME face region, ``fit_flame.report_gate_mm`` gate, mm of the
FLAME frame) and give the same quality flags with fit-flame's bounds. **Marked as
imported**: ``unit_source = "imported"`` in ``output.json``, and an ``imported`` record in
``meta.json`` (the pkl's path and sha256, the scan frame used, the reference mesh and the
similarity residual); :func:`is_imported` reads it. "imported" is not put into ``flags``:
any flag marks a fit as a problem (status, report, ``export ganhead``), and an imported fit
is not one.

**Keys and how the downstream stages find the entry**: :mod:`headprep.pipeline.fit_import`
(the runner uses them; this command writes the entries they find).

The conversion itself is :func:`headprep.fit.ganhead_params.fit_from_ganhead` (a
:class:`~headprep.fit.result.FitResult`, stored through :func:`headprep.stages.fit_flame.output_of`).

Error codes: E631 no pkl for a scan (or none in DIR for any manifest scan); E632 the pkl
is refused or unreadable (restricted unpickler, :func:`headprep.fit.ganhead_params.load_ganhead_pkl`);
E633 the pkl's values are malformed (missing key, shape, non-finite, ``scale <= 0``); E634
the imported FLAME head is not on the scan (wrong scan frame or wrong file); E635 the mesh
beside the pkl is not the manifest scan up to a similarity; E636 ``source = "imported"``
but the scan's pkl was not imported into this cache; E402 ``source = "imported"`` without
``dir``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from headprep.cache import Cache
from headprep.errors import HeadprepError, StageError
from headprep.fit.ganhead_params import check_params, fit_from_ganhead
from headprep.pipeline.fit_import import IMPORT_VERSION, SOURCE, memo_sha256, pkl_path, resolve_frame
from headprep.stages.fit_flame import output_of

LOG = logging.getLogger("headprep")


# ---------------------------------------------------------------------------- files


def pkl_files(folder: Path) -> dict[str, Path]:
    """scan id -> pkl of every ``<id>_flame.pkl`` in ``folder`` and its subfolders (one level)."""
    out = {}
    for p in sorted([*Path(folder).glob("*_flame.pkl"), *Path(folder).glob("*/*_flame.pkl")]):
        sid = p.name[: -len("_flame.pkl")]
        if p.parent != Path(folder) and p.parent.name != sid:
            continue  # a subfolder's pkl must be <id>/<id>_flame.pkl
        out.setdefault(sid, p)
    return out


def with_import(cfg, folder: Path | str | None = None, source: str = "imported"):
    """``cfg`` with ``fit_import.source`` (and ``dir`` when given) replaced."""
    update = {"source": source} | ({} if folder is None else {"dir": str(folder)})
    return cfg.model_copy(update={"fit_import": cfg.fit_import.model_copy(update=update)})


def is_imported(entry_path: Path) -> bool:
    """Whether a fit-flame entry was imported (its meta.json has an ``imported`` record)."""
    from headprep.artifacts import read_json

    try:
        return "imported" in read_json(Path(entry_path) / "meta.json")
    except (OSError, ValueError):
        return False


# ---------------------------------------------------------------------------- the command


@dataclass
class ImportResult:
    """What one import did (lists in manifest order)."""

    folder: str
    done: list[dict] = field(default_factory=list)  # scan_id, status (imported|cached), key, frame, ...
    failed: list[dict] = field(default_factory=list)  # scan_id, code, message, hint
    missing: list[str] = field(default_factory=list)  # manifest scans without a pkl
    unmatched: list[str] = field(default_factory=list)  # pkl ids without a manifest row


def import_ganhead_fits(cfg, manifest, cache_root: Path, rows, folder: Path, *, force: bool = False):
    """Import every ``<id>_flame.pkl`` of ``folder`` whose id is a scan of ``rows``.

    ``cfg.fit_import.scan_frame`` says which mesh the pkls describe; ``source`` and ``dir``
    are taken as ``"imported"`` and ``folder``. An entry already imported under the same key
    is kept (``force``: rewritten). Manifest scans without a pkl and pkls without a scan are
    listed, not errors; per-scan failures are collected (E631-E635).

    Raises:
        HeadprepError: E631 when no pkl of ``folder`` matches a scan of ``rows``; E501-E503
            the FLAME files.
    """
    from headprep.flame.source import get_flame

    folder = Path(folder)
    cfg = with_import(cfg, folder)
    found = pkl_files(folder) if folder.is_dir() else {}
    ids = {r.scan_id for r in rows}
    res = ImportResult(str(folder), unmatched=sorted(set(found) - ids))
    res.missing = [r.scan_id for r in rows if pkl_path(folder, r.scan_id) is None]
    todo = [r for r in rows if r.scan_id not in res.missing]
    if not todo:
        where = (
            f"{folder} is not a folder" if not folder.is_dir() else f"{len(found)} pkl file(s) in {folder}"
        )
        raise StageError(
            "E631",
            f"no <id>_flame.pkl in {folder} matches a scan of the manifest ({where}, {len(rows)} scans)",
            "point DIR at the folder of the <id>_flame.pkl files (or <id>/<id>_flame.pkl), with ids as in "
            "the manifest's scan_id column",
        )
    flame = get_flame(cfg.flame)
    cache = Cache(cache_root)
    for row in todo:
        try:
            res.done.append(_import_one(cfg, manifest, cache, row, folder, flame, force))
        except HeadprepError as exc:
            res.failed.append({"scan_id": row.scan_id, **exc.to_dict()})
    return res


def _import_one(cfg, manifest, cache: Cache, row, folder: Path, flame, force: bool) -> dict:
    from headprep.fit.ganhead_params import load_ganhead_pkl
    from headprep.pipeline.runner import _load_row, compute_platform, scan_hash, scan_seed, stage_keys
    from headprep.scan.load import read_scan
    from headprep.scan.manifest import resolve_inside

    sid = row.scan_id
    key = stage_keys("fit-flame", row, cfg, manifest.root)["fit-flame"]
    pkl = pkl_path(folder, sid)
    mode, ref_path = resolve_frame(
        cfg.fit_import.scan_frame, pkl, sid, resolve_inside(manifest.root, row.mesh, sid)
    )
    record = {"scan_id": sid, "key": key, "scan_frame": mode, "pkl": str(pkl)}
    if not force and (hit := cache.lookup("fit-flame", sid, key)) is not None:
        return {**record, "status": "cached", **_summary(hit.path)}
    params = check_params(load_ganhead_pkl(pkl), pkl)
    scan = _load_row(row, manifest.root)
    ref = None
    if ref_path is not None:
        ref = read_scan(ref_path, scan_id=sid, allowed_root=ref_path.parent)
    rng = scan_seed(cfg.run.seed, scan_hash(row, manifest.root), "fit-flame-import")
    fit, info = fit_from_ganhead(cfg, params, scan, flame, rng, ref, ref_path)
    meta = {
        "inputs": {},
        "stage_version": IMPORT_VERSION,
        "warnings": list(scan.warnings),
        "computed_on": compute_platform(),
        "flame": {"source": cfg.flame.source, "name": flame.name},
        "imported": {
            "source": SOURCE,
            "pkl": str(pkl.resolve()),
            "pkl_sha256": memo_sha256(pkl),
            "scan_frame": mode,
            "reference_mesh": None if ref_path is None else str(ref_path.resolve()),
            **info,
        },
    }
    entry = cache.write("fit-flame", sid, key, output_of(fit).save, meta, replace=force)
    return {**record, "status": "imported", **_summary(entry.path)}


def _summary(entry_path: Path) -> dict:
    from headprep.artifacts import read_json

    o = read_json(Path(entry_path) / "output.json")
    return {k: o.get(k) for k in ("s2m_median_mm", "s2m_p90_mm", "face_coverage", "plausible", "flags")}


def print_import(console, res: ImportResult, cfg) -> None:
    """One line per scan, what was left out, and the settings that use the imported fits."""
    for r in res.done:
        s2m = r.get("s2m_median_mm")
        s2m = "--" if s2m is None or not np.isfinite(s2m) else f"{s2m:.2f} mm"
        flags = ", ".join(r.get("flags") or []) or "none"
        console.print(
            f"{r['scan_id']}: {r['status']} ({r['scan_frame']}), face scan-to-model median {s2m}, "
            f"flags {flags}, key {r['key'][:16]}",
            highlight=False,
        )
    for f in res.failed:
        console.print(f"[red]{f['scan_id']}: [{f['code']}] {f['message']}[/red]", highlight=False)
    if res.missing:
        console.print(f"[yellow]no pkl for {len(res.missing)} scan(s): {', '.join(res.missing)}[/yellow]")
    if res.unmatched:
        console.print(f"[yellow]pkl without a manifest scan: {', '.join(res.unmatched)}[/yellow]")
    n = sum(r["status"] == "imported" for r in res.done)
    console.print(
        f"imported {n}, already imported {len(res.done) - n}, failed {len(res.failed)} ({res.folder})"
    )
    if res.done:
        extra = (
            ""
            if cfg.fit_import.scan_frame == "auto"
            else f" --set fit_import.scan_frame={cfg.fit_import.scan_frame}"
        )
        console.print(
            "use them: --set fit_import.source=imported --set fit_import.dir="
            f"{res.folder}{extra} (or a [fit_import] section in the config), e.g. 'headprep sample'",
            highlight=False,
            markup=False,
        )
