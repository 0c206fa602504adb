"""A 2M-face scan goes through render and landmarks (time reported)."""

import time

import numpy as np
import pytest
from render_testlib import landmark_errors, rng0

from headprep.demo.synthetic_head import astronaut_head
from headprep.stages import landmarks, render


@pytest.mark.slow  # ~20 s on a shared 2-core machine (5 s of it building the mesh)
def test_two_million_faces():
    scan, truth = astronaut_head(2_000_000)
    assert len(scan.faces) >= 1_990_000
    t0 = time.perf_counter()
    r = render.run(render.Config(), {}, scan, rng=rng0())
    t1 = time.perf_counter()
    out = landmarks.run(landmarks.Config(), {"render": r}, scan, rng=rng0())
    t2 = time.perf_counter()
    inner, _, iod = landmark_errors(out.lmk3d, truth)
    print(
        f"{len(scan.faces)} faces ({r.backend}): render {t1 - t0:.1f} s, landmarks {t2 - t1:.1f} s, "
        f"inner median {100 * inner / iod:.2f} % IOD"
    )
    assert out.valid[17:].all()
    assert inner <= 0.03 * iod
    assert (r.face_id.max() < len(scan.faces)) and np.isin(out.face_ids, np.arange(len(scan.faces))).all()
