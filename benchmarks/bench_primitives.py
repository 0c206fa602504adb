"""Seconds of two primitives on one CPU core, old way against the way the code does it now.

1. Winding numbers (``headprep.geometry.winding``): igl's fast winding number for 200k points
   like the sample stage's (100k uniform in the scan's box, 100k within ~2 mm of its
   surface), in input order against Morton order; the values must agree to the last bit.
2. The OBJ precheck (``headprep.scan.load``): the line-by-line check against the
   vectorised pass, and the whole ``read_scan``.

Scans: the second of 3 demo scans refined to ``--faces`` (default 100k and 1M) as
``bench_pipeline.py`` makes them (built into ``--work`` when missing). Both precheck
figures include reading the file. Figures are the median of
``--repeat`` runs of CPU time, the process pinned to one CPU.

Run: ``.venv/bin/python benchmarks/bench_primitives.py [--repeat 5] [--faces 100000 1000000]``.
"""

import os

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "TBB_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_pipeline as bp  # noqa: E402


def cpu(repeat: int, fn, *args, **kw) -> float:
    fn(*args, **kw)  # warm-up
    out = []
    for _ in range(repeat):
        t = time.process_time()
        fn(*args, **kw)
        out.append(time.process_time() - t)
    return statistics.median(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--faces", type=int, nargs="+", default=[100_000, 1_000_000])
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_primitives"))
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    import igl

    from headprep.geometry.closest import morton_order
    from headprep.geometry.winding import winding_numbers
    from headprep.scan import load

    args.work.mkdir(parents=True, exist_ok=True)
    print(f"{bp.machine()}; one CPU; median of {args.repeat} runs, CPU seconds")
    print(f"{'faces':>9} {'winding: input order':>21} {'Morton':>7} {'equal':>6} "
          f"{'precheck: lines':>16} {'vectorised':>10} {'read_scan':>10}")  # fmt: skip
    for n in args.faces:
        root = bp.ensure_dense(args.work, bp.ensure_demo(args.work, 3, 0), n, 3, 0)  # reused when there
        path = sorted((root / "scans").glob("*/*.obj"))[1]
        scan = load.read_scan(path, scan_id="bench", unit="mm", up="+y", forward="+z")
        V = np.ascontiguousarray(scan.vertices, dtype=np.float64)
        F = np.ascontiguousarray(scan.faces, dtype=np.int64)
        rng = np.random.default_rng(0)
        lo, hi = V.min(0), V.max(0)
        near = V[rng.integers(0, len(V), 100_000)] + rng.normal(0.0, 2.0, (100_000, 3))
        Q = np.concatenate([lo + (hi - lo) * rng.random((100_000, 3)), near])
        plain = igl.fast_winding_number(V, F, Q)
        equal = np.array_equal(plain, winding_numbers(V, F, Q))
        o = morton_order(Q)
        Qo = np.ascontiguousarray(Q[o])
        r = args.repeat
        t_plain = cpu(r, igl.fast_winding_number, V, F, Q)
        t_morton = cpu(r, igl.fast_winding_number, V, F, Qo)
        t_lines = cpu(r, lambda p: load._precheck_obj_lines(p.read_bytes(), p, "bench"), path)
        t_fast = cpu(r, load._precheck_obj, path, "bench")
        t_read = cpu(r, load.read_scan, path, scan_id="bench", unit="mm", up="+y", forward="+z")
        print(f"{len(F):>9,} {t_plain:>21.2f} {t_morton:>7.2f} {str(equal):>6} "
              f"{t_lines:>16.2f} {t_fast:>10.2f} {t_read:>10.2f}", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
