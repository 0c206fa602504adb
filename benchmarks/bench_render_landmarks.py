"""Seconds per scan of the ``render`` and ``landmarks`` stages, per backend, on one CPU core.

Scans: the synthetic astronaut head (:mod:`headprep.demo.synthetic_head`: textured lat-long
ellipsoid with a nose, millimetres, +y up, +z forward) at ~100k and ~1M faces, plus the real
menpo3d ``james`` scan (12k faces) when it is cached in ``.testdata/menpo3d`` (the render
tests download it). Default configs (7 views of 512 px, dlib upsample 1). Each figure is
the median of ``--repeat`` runs after one warm-up run (dlib model load, GL context); every
run includes the whole stage (BVH builds, normals, QA image).

"One core": the process is pinned to one CPU (``sched_setaffinity``), with OMP / torch /
llvmpipe / TBB threads at 1. Goal: render + landmarks <= 1.5 s per 100k-face scan.

Run: ``.venv/bin/python benchmarks/bench_render_landmarks.py [--repeat 3] [--faces 100000 1000000]
[--compare-face-view]`` (the last also times landmarks with the face view, alternating).
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("LP_NUM_THREADS", "1")  # llvmpipe (OSMesa / EGL) rasteriser threads
os.environ.setdefault("TBB_NUM_THREADS", "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from headprep.demo.synthetic_head import astronaut_head  # noqa: E402
from headprep.imaging import backends as rb  # noqa: E402
from headprep.scan.load import read_scan  # noqa: E402
from headprep.stages import landmarks, render  # noqa: E402

JAMES = Path(__file__).resolve().parents[1] / ".testdata" / "menpo3d" / "james.obj"


def pin_one_core() -> str:
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    if hasattr(os, "sched_setaffinity"):
        cpu = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        return f"pinned to CPU {cpu}"
    return "not pinned (no sched_setaffinity)"


def _clock() -> tuple[float, float]:
    return time.perf_counter(), time.process_time()


def time_scan(scan, backend: str, repeat: int, lcfgs: list) -> tuple[list[float], str]:
    """Medians (render wall, render CPU, then landmarks wall and CPU per config in ``lcfgs``)
    in seconds; the landmarks configs alternate within each repeat (the same render)."""
    rcfg = render.Config(backend=backend)
    rng = np.random.default_rng(0)
    rows = []
    for i in range(repeat + 1):
        w0, c0 = _clock()
        r = render.run(rcfg, {}, scan, rng=rng)
        w1, c1 = _clock()
        row = [w1 - w0, c1 - c0]
        for lcfg in lcfgs if i % 2 == 0 else lcfgs[::-1]:
            a = _clock()
            landmarks.run(lcfg, {"render": r}, scan, rng=rng)
            b = _clock()
            row.append((lcfg, b[0] - a[0], b[1] - a[1]))
        if i > 0:  # the first run is the warm-up
            rows.append(row)
    out = [statistics.median(r[0] for r in rows), statistics.median(r[1] for r in rows)]
    for lcfg in lcfgs:
        times = [next(t for t in r[2:] if t[0] is lcfg) for r in rows]
        out += [statistics.median(t[1] for t in times), statistics.median(t[2] for t in times)]
    return out, r.backend


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--faces", type=int, nargs="+", default=[100_000, 1_000_000])
    ap.add_argument("--backends", nargs="+", default=["embree", "pyrender"])
    ap.add_argument(
        "--compare-face-view",
        action="store_true",
        help="also time landmarks with the face view (landmarks.face_view = true), alternating",
    )
    args = ap.parse_args()
    lcfgs = [landmarks.Config()]
    if args.compare_face_view:
        lcfgs.append(landmarks.Config(face_view=True))
    print(pin_one_core())
    scans = [(f"synthetic {n // 1000}k", astronaut_head(n)[0]) for n in args.faces]
    if JAMES.is_file():
        scans.append(("james (real)", read_scan(JAMES, scan_id="james", unit="mm", up="+y", forward="+z")))
    backends = [b for b in args.backends if b != "pyrender" or rb.gl_available()]
    print("seconds per scan, wall (CPU time of the process); the machine may be shared, CPU time is the")
    print("better single-core figure under contention")
    extra = f" {'with face view':>14s}" if args.compare_face_view else ""
    print(
        f"{'scan':16s} {'faces':>9s} {'backend':16s} {'render':>14s} {'landmarks':>14s} {'total':>14s}{extra}"
    )
    for name, scan in scans:
        for backend in backends:
            t, used = time_scan(scan, backend, args.repeat, lcfgs)
            rw, rc, lw, lc = t[:4]
            cells = [f"{w:5.2f} ({c:5.2f})" for w, c in ((rw, rc), (lw, lc), (rw + lw, rc + lc))]
            if args.compare_face_view:
                cells.append(f"{t[4]:5.2f} ({t[5]:5.2f})")
            print(
                f"{name:16s} {len(scan.faces):9d} {used:16s} " + " ".join(f"{c:>14s}" for c in cells),
                flush=True,
            )


if __name__ == "__main__":
    main()
