"""Shared constants and helpers of the render / landmarks tests (imported by name)."""

from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
MENPO_DIR = REPO / ".testdata" / "menpo3d"
MENPO_SDIST = "menpo3d-0.8.6.tar.gz"
# sha256 of the PyPI sdist menpo3d==0.8.6 as observed when this test was written.
MENPO_SHA256 = "96ad2c8b55b74e026cdc190cf6b1564ad7c8e6c53976cf897d6a1bf4940f084a"
JAMES_FILES = ("james.obj", "james.obj.mtl", "james.jpg", "james.ljson")
# james.ljson groups -> iBUG 68 order (reference/testdata.md).
JAMES_TO_IBUG = [
    *range(17),
    *range(29, 34),
    *range(43, 48),
    *range(34, 43),
    *range(17, 23),
    *range(23, 29),
    *range(48, 68),
]


def rng0():
    return np.random.default_rng(0)


def demo_scan(demo_data, sid):
    """Demo scan ``sid`` read through its manifest row (unit, texture, axes), the way the
    pipeline's runner reads a row."""
    from headprep.pipeline.runner import _load_row
    from headprep.scan.manifest import read_manifest

    manifest = read_manifest(demo_data / "manifest.csv")
    row = next(r for r in manifest.sorted_rows() if r.scan_id == sid)
    return _load_row(row, manifest.root)


def landmark_errors(lmk3d: np.ndarray, truth: np.ndarray) -> tuple[float, float, float]:
    """(median inner error, median jaw error, outer inter-ocular distance of the truth)."""
    err = np.linalg.norm(lmk3d - truth, axis=1)
    return (
        float(np.median(err[17:])),
        float(np.median(err[:17])),
        float(np.linalg.norm(truth[36] - truth[45])),
    )


def contour_errors(out, truth: np.ndarray) -> tuple[int, float]:
    """(valid contour points of 17, median error of the valid ones; NaN when none)."""
    jv = out.valid[:17]
    err = np.linalg.norm(out.lmk3d[:17] - truth[:17], axis=1)[jv]
    return int(jv.sum()), float(np.median(err)) if len(err) else float("nan")
