"""Seconds per scan and LM iterations of the ``fit-flame`` stage, pinned to one CPU thread.

Scans: demo scan 0 (stand-in FLAME seed 0, millimetres, hair, shoulders, mouth interior,
holes) midpoint-subdivided to about 50k and 500k vertices.
Landmarks: the demo's true 3D landmarks plus 2 mm noise (the benchmark times the fit, not
the detector). Default Config, QA image included. Also prints the per-vertex error of the
fitted mesh against the true FLAME mesh (face region, mm) as a check that the fit ran well.

Run: ``.venv/bin/python benchmarks/bench_fit.py [--repeat 3] [--out DIR]``. Goal: <= 10 s
per scan.
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("IGL_NUM_THREADS", "1")

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from types import SimpleNamespace  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
import trimesh  # noqa: E402

from headprep.artifacts import load_npz  # noqa: E402
from headprep.flame.standin import make_standin  # noqa: E402
from headprep.scan.load import Scan, read_scan  # noqa: E402
from headprep.stages import fit_flame as ff  # noqa: E402


def subdivided(scan: Scan, n_vertices: int, rng: np.random.Generator) -> Scan:
    """Midpoint-subdivide the scan to about ``n_vertices``: whole rounds while they fit, then a
    random subset of faces (T-junctions are harmless for timing)."""
    v, f = scan.vertices, scan.faces
    while 4 * len(v) <= n_vertices:
        v, f = trimesh.remesh.subdivide(v, f)
    while len(v) < 0.98 * n_vertices:
        k = int(min(len(f), max(1, (n_vertices - len(v)) / 2.9)))
        v, f = trimesh.remesh.subdivide(v, f, face_index=rng.choice(len(f), size=k, replace=False))
    return Scan(f"{scan.scan_id}-{len(v)}", np.asarray(v), np.asarray(f, dtype=np.int64), unit=scan.unit)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None, help="demo folder (default: a temporary one)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    from headprep.demo.build import build_demo

    out = args.out or Path(tempfile.mkdtemp(prefix="bench_fit_"))
    build_demo(out, n_scans=1, seed=0)  # always rebuilt: the truth must match the current stand-in
    gt_path = sorted((out / "ground_truth").glob("*.npz"))[0]
    sid = gt_path.stem
    gt = load_npz(gt_path)
    base = read_scan(out / "scans" / sid / f"{sid}.obj", scan_id=sid, unit="mm")
    flame = make_standin(int(gt["standin_seed"]))
    rng = np.random.default_rng(0)
    lm = SimpleNamespace(
        lmk3d=gt["landmarks3d"] + rng.normal(size=(68, 3)) * 2.0,
        valid=np.ones(68, dtype=bool),
        spread=np.zeros(68),
    )
    face = flame.masks["face"]
    cfg = ff.Config()
    ff.run(cfg, {"landmarks": lm}, base, rng=np.random.default_rng(0), flame=flame)  # warm-up (imports)
    print(
        f"demo scan {sid}: {len(base.vertices)} vertices; FLAME stand-in {flame.n_vertices} vertices; "
        f"torch threads {torch.get_num_threads()}"
    )
    print(
        f"{'scan vertices':>14} {'faces':>9} {'s/scan (median)':>16} {'min':>7} {'iterations':>12} "
        f"{'face err median/p95 mm':>24}"
    )
    for target in (50_000, 500_000):
        scan = subdivided(base, target, np.random.default_rng(1))
        times = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            res = ff.run(cfg, {"landmarks": lm}, scan, rng=np.random.default_rng(0), flame=flame)
            times.append(time.perf_counter() - t0)
        err = np.linalg.norm(res.vertices_in_scan()[face] - gt["flame_vertices"][face], axis=1)
        its = "+".join(str(i) for i in res.iterations)
        print(
            f"{len(scan.vertices):>14} {len(scan.faces):>9} {np.median(times):>16.2f} {min(times):>7.2f} "
            f"{its:>12} {np.median(err):>11.3f}/{np.percentile(err, 95):.3f}"
        )


if __name__ == "__main__":
    main()
