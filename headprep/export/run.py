"""``headprep export ganhead``: cached artifacts -> the original GANHead trainer's files.

The reference ``preprocess.py`` negates y and z of every raw OBJ (FaceVerse's scans are
y-down, face -z). So that its frame comes out upright for scans of any orientation, the
export writes, per scan, a **GANHead-oriented copy of the scan** (``<id>/<id>.obj`` with
MTL and texture: the scan mapped into the FLAME frame in metres, then y and z negated, i.e.
FaceVerse's convention) and the ``<id>_flame.pkl`` for that copy. The npz arrays and views
are then exactly what the reference would compute from this copy and pkl, in its upright
FLAME6 frame (see :mod:`headprep.export.ganhead`).

What is exported (``headprep export ganhead``):

- **splits**: only the manifest splits asked for (``--split``, repeatable; default
  ``train``), one GANHead data list per split: ``faceverse.csv`` for train (the name the
  reference's ``config/datamodule/faceverse.yaml`` points ``data_list`` at, and the list it
  trains on in full), ``faceverse_val.csv`` and ``faceverse_test.csv`` for the others. Every
  split's scan folders share ``OUT/`` (the reference's ``dataset_path``). Rows of other
  splits (and ``exclude``) are left out.
- **flagged fits** are left out unless ``include_flagged``: a fit-flame output with
  ``plausible: false`` or any flag (:func:`headprep.pipeline.runner.output_flags`).
- **the stand-in FLAME**: fits made with the seeded stand-in are refused (E684) unless
  ``allow_standin``; the model's ``{source, name}`` is stamped into every pkl (extra key
  ``flame``), every csv row (columns ``flame_source``, ``flame_model``) and
  ``export_info.json``.
- ``OUT/export_info.json`` records the FLAME model, the csv of each split with its scans,
  and every scan left out or failed with the reason.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from headprep.cache import Cache
from headprep.errors import HeadprepError
from headprep.geometry.frames import apply
from headprep.pipeline.outputs import config_keys, load_outputs, require_outputs
from headprep.pipeline.runner import _load_row
from headprep.scan.load import Scan
from headprep.scan.manifest import scan_id_problem

LOG = logging.getLogger("headprep")
FLIP4 = np.diag([1.0, -1.0, -1.0, 1.0])  # FLAME frame <-> FaceVerse-style frame (an involution)
SPLIT_CSV = {"train": "faceverse.csv", "val": "faceverse_val.csv", "test": "faceverse_test.csv"}
INFO_FILE = "export_info.json"


@dataclass
class ExportResult:
    """What one export did."""

    done: list[str] = field(default_factory=list)  # exported scan ids (csv order, splits in order)
    failed: list[dict] = field(default_factory=list)  # scan_id, code, message, hint
    left_out: list[dict] = field(default_factory=list)  # scan_id, split, kind (split | flagged), reason
    csvs: dict[str, list[str]] = field(default_factory=dict)  # csv file name -> its scan ids
    flame: dict = field(default_factory=dict)  # {"source", "name"}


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
    cfg,
    manifest,
    cache_root: Path,
    rows,
    out: Path,
    *,
    overwrite: bool = False,
    splits: tuple[str, ...] = ("train",),
    include_flagged: bool = False,
    allow_standin: bool = False,
) -> ExportResult:
    """Export the scans of ``rows`` in ``splits`` whose sample and fit are cached (the
    module docstring says what is left out); returns an :class:`ExportResult`.

    ``out`` must be new, empty or an earlier export's folder unless ``overwrite``
    (:func:`headprep.out_folder.claim`: E905 / E906). Each scan folder is written into a
    hidden temporary sibling and renamed into place, so a killed export never leaves a
    half-written scan folder; the csvs are written after the scan folders (temporary file +
    ``os.replace``). On a re-export the scan folders (and csvs) the earlier export made that
    this one did not write (scans dropped from the manifest, left out or failing now) are
    removed after the csvs are replaced, so no stale scan stays mixed in; only what the
    marker lists is ever removed.

    Raises:
        HeadprepError: E684 stand-in fits without ``allow_standin``; E902 an unknown split;
            E905 / E906 ``out``; E501-E503 the FLAME files.
    """
    from headprep.export.ganhead import write_csv
    from headprep.flame.source import flame_info, get_flame
    from headprep.out_folder import claim, write_marker, write_text_atomic
    from headprep.pipeline.runner import entry_flags
    from headprep.scan.manifest import check_scan_id

    bad = [s for s in splits if s not in SPLIT_CSV]
    if bad or not splits:
        raise HeadprepError(
            "E902", f"--split {', '.join(bad) or '(none)'}", "train, val or test (repeatable)"
        )
    splits = tuple(dict.fromkeys(splits))  # in the order given, once each
    if cfg.flame.source == "standin" and not allow_standin:
        raise HeadprepError(
            "E684",
            f"the fits in {cache_root} were made with the seeded stand-in FLAME model (flame.source = "
            "'standin'), not the real FLAME: the reference trainer would train on stand-in parameters",
            "fit with the real files (flame.source = 'files', flame.dir or HEADPREP_FLAME_DIR), or pass "
            "--allow-standin to export stand-in fits anyway (tests, the demo)",
        )
    flame = get_flame(cfg.flame)
    info = flame_info(cfg.flame, flame)
    out = Path(out)
    prev = claim(out, "export ganhead", overwrite=overwrite)
    earlier = [s for s in prev.get("scans", []) if isinstance(s, str) and scan_id_problem(s) is None]
    legacy = [SPLIT_CSV["train"]] if "scans" in prev else []  # markers from before per-split csvs
    earlier_files = [f for f in prev.get("files", legacy) if f in (*SPLIT_CSV.values(), INFO_FILE)]
    _remove_temporaries(out)
    cache = Cache(cache_root)
    res = ExportResult(flame=info)
    by_split: dict[str, list[str]] = {s: [] for s in splits}
    ordered = [r for s in splits for r in rows if r.split == s]
    for row in rows:
        if row.split not in splits:
            how = "never exported" if row.split == "exclude" else f"--split {row.split} exports it"
            res.left_out.append(
                {
                    "scan_id": row.scan_id,
                    "split": row.split,
                    "kind": "split",
                    "reason": f"split {row.split!r} ({how})",
                }  # fmt: skip
            )
    files = sorted(set(earlier_files) | {SPLIT_CSV[s] for s in splits} | {INFO_FILE})
    for row in ordered:
        try:
            check_scan_id(row.scan_id, "export")
            keys = config_keys(row, ("fit-flame", "sample"), cfg, manifest.root)
            entries = require_outputs(cache, row.scan_id, ["fit-flame"], keys)  # verified; E202 / E201
            flags = entry_flags("fit-flame", entries["fit-flame"].path)
            if flags and not include_flagged:
                res.left_out.append(
                    {
                        "scan_id": row.scan_id,
                        "split": row.split,
                        "kind": "flagged",
                        "reason": "flagged: " + ", ".join(flags),
                    }  # fmt: skip
                )
                continue
            entries |= require_outputs(cache, row.scan_id, ["sample"], keys)
            outs = load_outputs(entries)
            scan = _load_row(row, manifest.root)
            scan2, fit2, sample2 = ganhead_oriented(scan, outs["fit-flame"], outs["sample"])
            listed = sorted(set(earlier) | set(res.done) | {row.scan_id})
            _write_scan_folder(out, row.scan_id, (sample2, fit2, flame, scan2, info), listed, files)
            res.done.append(row.scan_id)
            by_split[row.split].append(row.scan_id)
        except HeadprepError as exc:
            res.failed.append({"scan_id": row.scan_id, **exc.to_dict()})
    for split, ids in by_split.items():
        write_csv(out, ids, name=SPLIT_CSV[split], flame_info=info)
        res.csvs[SPLIT_CSV[split]] = list(ids)
    record = {"flame": info, "splits": list(splits), "include_flagged": include_flagged,
              "csvs": res.csvs, "left_out": res.left_out, "failed": res.failed}  # fmt: skip
    write_text_atomic(out / INFO_FILE, json.dumps(record, indent=1) + "\n")
    for sid in sorted(set(earlier) - set(res.done)):
        stale = out / sid
        if stale.is_dir() and not stale.is_symlink():
            shutil.rmtree(stale)
            LOG.info("export: removed %s (exported earlier, not in this export)", stale)
    written = sorted(set(res.csvs) | {INFO_FILE})
    for name in sorted(set(earlier_files) - set(written)):
        p = out / name
        if p.is_file() and not p.is_symlink():
            p.unlink()
            LOG.info("export: removed %s (written by an earlier export, not by this one)", p)
    write_marker(out, "export ganhead", scans=sorted(res.done), files=written)
    return res


def _export_one(parent: Path, scan_id: str, sample_out, fit_out, flame, scan: Scan, info: dict) -> Path:
    from headprep.export.ganhead import export_scan

    folder = export_scan(parent, scan_id, sample_out, fit_out, flame, scan, flame_info=info)
    write_scan_obj(scan, folder, scan_id)
    return folder


def _write_scan_folder(out: Path, scan_id: str, parts: tuple, listed: list[str], files: list[str]) -> Path:
    """Build ``out/<scan_id>`` (:func:`_export_one` of ``parts`` = sample, fit, flame,
    scan, FLAME info) in a hidden temporary sibling, record ``listed`` (and the csvs
    ``files``) in the marker, then rename the folder into place; an older folder of that
    name is moved aside first and deleted with the temporary folder."""
    from headprep.out_folder import TEMP_PREFIX, write_marker

    tmp = Path(tempfile.mkdtemp(prefix=f"{TEMP_PREFIX}{scan_id}-", dir=out))
    try:
        _export_one(tmp, scan_id, *parts)
        write_marker(out, "export ganhead", scans=listed, files=files)  # before the folder becomes visible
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
