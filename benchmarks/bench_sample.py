"""Seconds per scan for the ``sample`` and ``skin-targets`` stages, pinned to one CPU core.

Synthetic scans: a textured lat-long ellipsoid head (open at the neck, like a raw scan)
with ~100k and ~1M faces, millimetres, fitted by FLAME-format models of 5,120 and 20,480
faces (the test suite's toy, ``tests/stages/sample_toys.py``) and by the seeded stand-in
(10,368 faces; real FLAME: 9,976).
Default GANHead counts: 200k occupancy + 100k surface points + 9 views of 256 px; the
skin-targets stage queries all 300k points.

Run: ``.venv/bin/python benchmarks/bench_sample.py [--repeat 2]``. Goals: sample <= 3 s and
skin-targets <= 1 s per 100k-face scan.
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("IGL_NUM_THREADS", "1")

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from headprep.geometry.frames import apply, flame_to_train  # noqa: E402
from headprep.geometry.mesh_sampling import vertex_normals  # noqa: E402
from headprep.geometry.winding import inside_labels  # noqa: E402
from headprep.imaging.ortho import render_yaw_views  # noqa: E402
from headprep.scan.load import Scan  # noqa: E402
from headprep.stages import sample as sample_stage  # noqa: E402
from headprep.stages import skin_targets as skin_stage  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _toys():
    spec = importlib.util.spec_from_file_location("sample_toys", ROOT / "tests" / "sample" / "sample_toys.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def ellipsoid_scan(n_side: int, T_f2s: np.ndarray, seed: int = 0) -> Scan:
    """Lat-long ellipsoid (FLAME-frame radii of the toy head) with 2 n_side^2 faces minus the
    neck opening, UV = (longitude, latitude), a smooth random 1024^2 texture."""
    lat = np.linspace(0.0, np.pi * 0.92, n_side + 1)  # stop short of the bottom pole: neck hole
    lon = np.linspace(0.0, 2 * np.pi, n_side + 1)
    La, Lo = np.meshgrid(lat, lon, indexing="ij")
    xyz = np.stack([np.sin(La) * np.sin(Lo), np.cos(La), np.sin(La) * np.cos(Lo)], axis=-1)
    V = (xyz * np.array([0.075, 0.1, 0.09]) + np.array([0.0, 0.01, 0.0])).reshape(-1, 3)
    idx = np.arange((n_side + 1) ** 2).reshape(n_side + 1, n_side + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    F = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    uv = np.stack([Lo.ravel() / (2 * np.pi), 1.0 - La.ravel() / np.pi], axis=1)
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (16, 16, 3)).astype(np.uint8)
    from PIL import Image

    tex = np.asarray(Image.fromarray(small).resize((1024, 1024), Image.BICUBIC), dtype=np.uint8)
    return Scan("bench", apply(T_f2s, V), F.astype(np.int64), unit="mm", uv=uv, texture=tex)


def timed(fn, repeat):
    """Best-of-``repeat`` process CPU seconds (all threads; the process is pinned to one core,
    so this is the time on an idle core even when other users load the machine) and the
    matching wall seconds."""
    best_cpu, best_wall, out = np.inf, np.inf, None
    for _ in range(repeat):
        c, w = time.process_time(), time.perf_counter()
        out = fn()
        best_cpu = min(best_cpu, time.process_time() - c)
        best_wall = min(best_wall, time.perf_counter() - w)
    return best_cpu, best_wall, out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=2, help="best of N runs")
    ap.add_argument(
        "--sides", type=int, nargs="*", default=[224, 708], help="lat-long size (224: ~100k faces)"
    )
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core for every thread
    toys = _toys()
    cfg = sample_stage.Config()
    print(f"one core (affinity {sorted(os.sched_getaffinity(0))}), OMP_NUM_THREADS=1, best of {args.repeat}")
    print("CPU seconds (wall seconds where shown; wall includes other users' load)")
    print(
        f"{'scan faces':>10} {'FLAME faces':>11} | {'sample':>8} {'wall':>6} ({'labels':>6} {'views':>5}) | "
        f"{'skin':>6} {'wall':>6} | {'save':>6}"
    )
    from headprep.flame.standin import make_standin

    # toy (5,120 faces), the FLAME-format stand-in (10,368; real FLAME 9,976), toy (20,480)
    for flame in (toys.make_toy_flame(0, 4), make_standin(0), toys.make_toy_flame(0, 5)):
        case = toys.make_case(flame, seed=1)
        for n_side in args.sides:
            scan = ellipsoid_scan(n_side, case.T_flame_to_scan)
            print(bench_one(cfg, flame, case.fit, scan, args.repeat))
            sys.stdout.flush()


def bench_one(cfg, flame, fit, scan, repeat: int) -> str:
    """One table row: sample (with its label and view parts), skin-targets and save times."""
    import tempfile

    def run_sample():
        return sample_stage.run(cfg, {"fit-flame": fit}, scan, rng=np.random.default_rng(0), flame=flame)

    t_sample, w_sample, out = timed(run_sample, repeat)
    V = apply(flame_to_train(flame.v_template) @ fit.T_scan_to_flame, scan.vertices)
    t_lab, _, _ = timed(lambda: inside_labels(V, scan.faces, out.occ_points.astype(np.float64)), repeat)
    normals = vertex_normals(V, scan.faces)
    t_view, _, _ = timed(
        lambda: render_yaw_views(
            V, scan.faces, scan.colors_at, out.view_yaw, out.root_joint, normals=normals
        ),
        repeat,
    )
    inputs = {"sample": out, "fit-flame": fit}
    rng = np.random.default_rng(0)
    t_skin, w_skin, _ = timed(
        lambda: skin_stage.run(skin_stage.Config(), inputs, scan, rng=rng, flame=flame), repeat
    )
    with tempfile.TemporaryDirectory() as d:
        t_save, _, _ = timed(lambda: out.save(Path(d)), 1)
    return (
        f"{len(scan.faces):>10,} {len(flame.faces):>11,} | {t_sample:8.2f} {w_sample:6.2f} "
        f"({t_lab:6.2f} {t_view:5.2f}) | {t_skin:6.2f} {w_skin:6.2f} | {t_save:6.2f}"
    )


if __name__ == "__main__":
    main()
