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
from pathlib import Path

import numpy as np

from headprep.cache import Cache
from headprep.errors import CacheError, HeadprepError
from headprep.geometry.frames import apply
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


def export_ganhead(cfg, manifest, cache_root: Path, rows, out: Path) -> tuple[list[str], list[dict]]:
    """Export every scan whose sample and fit are cached; returns (exported ids, failures)."""
    from headprep.export_ganhead import export_scan, write_csv
    from headprep.flame.source import get_flame

    cache = Cache(cache_root)
    flame = get_flame(cfg.flame)
    done, failed = [], []
    for row in rows:
        try:
            keys = stage_keys("sample", row, cfg, manifest.root)
            outs = {}
            for stage in ("fit-flame", "sample"):
                entry = cache.lookup(stage, row.scan_id, keys[stage])
                if entry is None:
                    raise CacheError(
                        "E201",
                        f"no {stage!r} output for scan {row.scan_id!r}",
                        "run 'headprep run --until sample' first",
                    )
                outs[stage] = get_spec(stage).output_cls.load(entry.path)
            scan = _load_row(row, manifest.root)
            scan2, fit2, sample2 = ganhead_oriented(scan, outs["fit-flame"], outs["sample"])
            folder = export_scan(out, row.scan_id, sample2, fit2, flame, scan2)
            write_scan_obj(scan2, folder, row.scan_id)
            done.append(row.scan_id)
        except HeadprepError as exc:
            failed.append({"scan_id": row.scan_id, **exc.to_dict()})
    if done:
        write_csv(out, done)
    return done, failed
