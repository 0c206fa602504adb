"""``headprep demo``: build the demo data set, run every built stage, measure against truth.

The demo scans carry their true FLAME parameters, mesh and landmarks
(``ground_truth/<id>.npz``), so each stage's error is printed next to its summary.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from headprep.cache import Cache
from headprep.config import load_config
from headprep.executors import make_executor
from headprep.geometry.frames import apply
from headprep.manifest import read_manifest
from headprep.report_text import print_summary
from headprep.runner import run_pipeline, select_rows, stage_keys
from headprep.stages import built_stages, get_spec

PRESET = Path(__file__).resolve().parent.parent / "pipelines" / "demo.toml"


def run_demo(out: Path, n_scans: int, seed: int, workers: int, build_only: bool, console: Console) -> int:
    from headprep.demo import build_demo

    out = Path(out)
    console.rule("demo data")
    build_demo(out, n_scans=n_scans, seed=seed)
    console.print(f"wrote {n_scans} scans, manifest and ground truth to {out}")
    if build_only:
        return 0
    cfg = load_config(PRESET if PRESET.is_file() else None)
    manifest = read_manifest(out / "manifest.csv")
    rows = select_rows(manifest)
    cache_root = out / "cache"
    stages = built_stages()
    with make_executor("local", workers) as ex:
        summaries = run_pipeline(stages, cfg, manifest, cache_root, executor=ex, rows=rows, keep_going=True)
    print_summary(console, summaries)
    errors = measure(cfg, manifest, cache_root, rows, out / "ground_truth", stages)
    print_errors(console, errors)
    (out / "report.txt").write_text(_errors_text(errors))
    return 0 if all(s.ok for s in summaries) else 1


def measure(cfg, manifest, cache_root: Path, rows, truth_dir: Path, stages: list[str]) -> dict[str, dict]:
    """Per scan, each built stage's error against the ground truth."""
    cache = Cache(cache_root)
    out: dict[str, dict] = {}
    for row in rows:
        gt = dict(np.load(truth_dir / f"{row.scan_id}.npz"))
        keys = stage_keys(stages[-1], row, cfg, manifest.root) if stages else {}
        res = {}
        loaded = {}
        for s in stages:
            entry = cache.lookup(s, row.scan_id, keys[s])
            if entry is not None:
                loaded[s] = get_spec(s).output_cls.load(entry.path)
        if "landmarks" in loaded:
            res.update(landmark_errors(loaded["landmarks"].lmk3d, gt["landmarks3d"]))
        if "fit-flame" in loaded:
            res.update(fit_errors(loaded["fit-flame"], gt, cfg))
        out[row.scan_id] = res
    return out


def landmark_errors(pred: np.ndarray, true: np.ndarray) -> dict:
    iod = float(np.linalg.norm(true[36] - true[45]))
    err = np.linalg.norm(pred - true, axis=1) / iod * 100
    return {
        "lmk_inner51_median_pct_iod": float(np.nanmedian(err[17:])),
        "lmk_jaw_median_pct_iod": float(np.nanmedian(err[:17])),
    }


def fit_errors(fit, gt: dict, cfg) -> dict:
    from headprep.flame.source import get_flame

    flame = get_flame(cfg.flame)
    T_flame_to_scan = np.linalg.inv(fit.T_scan_to_flame)
    pred = apply(T_flame_to_scan, np.asarray(fit.vertices))
    face = flame.region_vertices("face")
    face = face if len(face) else np.arange(len(pred))
    unit_mm = 1000.0 * float(np.linalg.norm(gt["T_flame_to_scan"][:3, 0])) ** -1  # scan units -> mm
    err = np.linalg.norm(pred[face] - gt["flame_vertices"][face], axis=1) * unit_mm
    return {
        "fit_face_median_mm": float(np.median(err)),
        "fit_face_p95_mm": float(np.percentile(err, 95)),
        "fit_lmk_rms_mm": float(fit.lmk_rms_mm),
        "fit_s2m_median_mm": float(fit.s2m_median_mm),
    }


def print_errors(console: Console, errors: dict[str, dict]) -> None:
    cols = sorted({k for v in errors.values() for k in v})
    if not cols:
        return
    console.rule("errors against the ground truth")
    t = Table("scan", *cols)
    for sid, v in errors.items():
        t.add_row(sid, *(f"{v[c]:.3f}" if c in v else "-" for c in cols))
    console.print(t)


def _errors_text(errors: dict[str, dict]) -> str:
    lines = []
    for sid, v in errors.items():
        lines.append(sid + ": " + ", ".join(f"{k}={x:.3f}" for k, x in sorted(v.items())))
    return "\n".join(lines) + "\n"
