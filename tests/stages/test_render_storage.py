"""Compact render storage (issue 16): the landmarks stage gives the same output from a loaded
render entry (lossless WebP images, depth on its 2^-13 grid, the per-pixel face ids and
barycentrics not stored) as from the computed render. Only a per-view lift whose depth test
sits within the depth error (0.03 mm) of its threshold could differ: with 12 bits one jaw
lift of the 476 did (3 mm, the fused landmarks unchanged); with 13 none does."""

import dataclasses

import numpy as np
from render_testlib import rng0

from headprep.stages import landmarks, render
from headprep.tolerances import STORE


def test_landmarks_from_a_loaded_render_are_unchanged(head, head_render, head_landmarks, tmp_path):
    head_render.save(tmp_path)
    loaded = render.Output.load(tmp_path)
    assert loaded.face_id is None and loaded.bary is None and loaded.normal is None
    err = np.abs(loaded.depth.astype(np.float64) - head_render.depth).max()
    assert err <= STORE.depth_rel * float(head_render.depth.max()) + 1e-4
    got = landmarks.run(landmarks.Config(), {"render": loaded}, head[0], rng=rng0())
    for f in dataclasses.fields(got):
        a, b = getattr(head_landmarks, f.name), getattr(got, f.name)
        if f.name == "lift_points":  # per-view diagnostics (module docstring)
            same = (np.abs(a - b) <= 1e-9).all(axis=-1)
            assert a.dtype == b.dtype and same.mean() >= 0.99, f.name
        elif isinstance(a, np.ndarray):
            nan = a.dtype.kind == "f"
            assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=nan), f.name
        elif isinstance(a, float) and np.isnan(a):
            assert np.isnan(b), f.name
        else:
            assert a == b, f.name
    size = sum(p.stat().st_size for p in tmp_path.iterdir())
    print(
        f"render entry of the synthetic head: {size / 1e6:.2f} MB "
        f"(arrays in memory {_nbytes(head_render):.1f} MB)"
    )


def _nbytes(out) -> float:
    return sum(getattr(out, n).nbytes for n in out.array_fields() if getattr(out, n) is not None) / 1e6
