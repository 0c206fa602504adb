"""``headprep export ganhead``: cached artifacts -> the original GANHead trainer's files.

The reference ``preprocess.py`` negates y and z of every raw OBJ (FaceVerse's scans are
y-down, face -z). So that its frame comes out upright for scans of any orientation, the
export writes, per scan, a **GANHead-oriented copy of the scan** (``<id>/<id>.obj`` with
MTL and texture: the scan mapped into the FLAME frame in metres, then y and z negated, i.e.
FaceVerse's convention) and the ``<id>_flame.pkl`` for that copy. The npz arrays and views
are then exactly what the reference would compute from this copy and pkl, in its upright
FLAME6 frame (see :mod:`headprep.export_ganhead`).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from headprep.cache import Cache, load_output
from headprep.errors import HeadprepError
from headprep.geometry.frames import apply
from headprep.manifest import scan_id_problem
from headprep.runner import _load_row, stage_keys
from headprep.scan import Scan
from headprep.stages import get_spec

LOG = logging.getLogger("headprep")
FLIP4 = np.diag([1.0, -1.0, -1.0, 1.0])  # FLAME frame <-> FaceVerse-style frame (an involution)


def ganhead_oriented(scan: Scan, fit_out, sample_out) -> tuple[Scan, object, object]:
    """The scan in FaceVerse orientation (metres) and the fit / sample outputs re-expressed
    for it, so that the reference's y/z flip lands it upright."""
    T = np.asarray(fit_out.T_scan_to_flame, dtype=np.float64)
    verts = apply(FLIP4 @ T, scan.vertices)
    copy = dataclasses.replace(scan, vertices=verts, unit="m", up="-y", forward="-z")
    fit2 = dataclasses.replace(fit_out, T_scan_to_flame=FLIP4.copy(), scale=1.0)
    T_s2t = np.asarray(sample_out.T_scan_to_train, dtype=np.float64) @ np.linalg.inv(T) @ FLIP4
    sample2 = dataclasses.replace(sample_out, T_scan_to_train=T_s2t)
    return copy, fit2, sample2


def write_scan_obj(scan: Scan, folder: Path, name: str) -> None:
    import trimesh
    from PIL import Image

    visual = None
    if scan.texture is not None and scan.uv is not None:
        visual = trimesh.visual.TextureVisuals(uv=scan.uv, image=Image.fromarray(scan.texture))
    elif scan.vertex_colors is not None:
        visual = trimesh.visual.ColorVisuals(
            vertex_colors=(np.clip(scan.vertex_colors, 0, 1) * 255).astype(np.uint8)
        )
    mesh = trimesh.Trimesh(scan.vertices, scan.faces, visual=visual, process=False)
    mesh.export(folder / f"{name}.obj", mtl_name=f"{name}.mtl")


def export_ganhead(
    cfg, manifest, cache_root: Path, rows, out: Path, *, overwrite: bool = False
) -> tuple[list[str], list[dict]]:
    """Export every scan whose sample and fit are cached; returns (exported ids, failures).

    ``out`` must be new, empty or an earlier export's folder unless ``overwrite``
    (:func:`headprep.out_folder.claim`: E905 / E906). Each scan folder is written into a
    hidden temporary sibling and renamed into place, so a killed export never leaves a
    half-written scan folder; the csv is written after the scan folders (temporary file +
    ``os.replace``). On a re-export the scan folders the earlier export made that this one
    did not write (scans dropped from the manifest, or failing now) are removed after the
    csv is replaced, so no stale scan stays mixed in; only folders the marker lists are
    ever removed.
    """
    from headprep.export_ganhead import write_csv
    from headprep.flame.source import get_flame
    from headprep.manifest import check_scan_id
    from headprep.out_folder import claim, write_marker

    out = Path(out)
    prev = claim(out, "export ganhead", overwrite=overwrite)
    earlier = [s for s in prev.get("scans", []) if isinstance(s, str) and scan_id_problem(s) is None]
    _remove_temporaries(out)
    cache = Cache(cache_root)
    flame = get_flame(cfg.flame)
    done, failed = [], []
    for row in rows:
        try:
            check_scan_id(row.scan_id, "export")
            keys = stage_keys("sample", row, cfg, manifest.root)
            outs = {}
            for stage in ("fit-flame", "sample"):
                entry = cache.require(stage, row.scan_id, keys[stage])  # verified; E202 / E201
                outs[stage] = load_output(entry, get_spec(stage).output_cls)
            scan = _load_row(row, manifest.root)
            scan2, fit2, sample2 = ganhead_oriented(scan, outs["fit-flame"], outs["sample"])
            listed = sorted(set(earlier) | set(done) | {row.scan_id})
            _write_scan_folder(out, row.scan_id, (sample2, fit2, flame, scan2), listed)
            done.append(row.scan_id)
        except HeadprepError as exc:
            failed.append({"scan_id": row.scan_id, **exc.to_dict()})
    write_csv(out, done)
    for sid in sorted(set(earlier) - set(done)):
        stale = out / sid
        if stale.is_dir() and not stale.is_symlink():
            shutil.rmtree(stale)
            LOG.info("export: removed %s (exported earlier, not in this export)", stale)
    write_marker(out, "export ganhead", scans=sorted(done))
    return done, failed


def _export_one(parent: Path, scan_id: str, sample_out, fit_out, flame, scan: Scan) -> Path:
    from headprep.export_ganhead import export_scan

    folder = export_scan(parent, scan_id, sample_out, fit_out, flame, scan)
    write_scan_obj(scan, folder, scan_id)
    return folder


def _write_scan_folder(out: Path, scan_id: str, parts: tuple, listed: list[str]) -> Path:
    """Build ``out/<scan_id>`` (:func:`_export_one` of ``parts`` = sample, fit, flame,
    scan) in a hidden temporary sibling, record ``listed`` in the marker, then rename the
    folder into place; an older folder of that name is moved aside first and deleted with
    the temporary folder."""
    from headprep.out_folder import TEMP_PREFIX, write_marker

    tmp = Path(tempfile.mkdtemp(prefix=f"{TEMP_PREFIX}{scan_id}-", dir=out))
    try:
        _export_one(tmp, scan_id, *parts)
        write_marker(out, "export ganhead", scans=listed)  # before the folder becomes visible
        final = out / scan_id
        if final.is_symlink() or final.is_file():
            final.unlink()
        elif final.exists():
            os.rename(final, tmp / ".old")
        os.rename(tmp / scan_id, final)
        return final
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _remove_temporaries(out: Path) -> None:
    """Delete what a killed export left behind (hidden temporary siblings)."""
    from headprep.out_folder import TEMP_PREFIX

    for p in Path(out).glob(f"{TEMP_PREFIX}*"):
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
