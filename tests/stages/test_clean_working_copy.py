"""clean's working copy of a textured scan above the face budget: decimated (quadric edge
collapse with texture), it keeps its texture (the frontal render of the copy matches the full
scan's) and the landmarks found on it stay within the synthetic head's bar."""

import numpy as np
import pytest

from headprep.demo.synthetic_head import astronaut_head
from headprep.stages import clean, landmarks, render

N_FACES, BUDGET = 400_000, 150_000  # the budget set by config (default 300,000)
MAX_INNER_IOD = 0.03  # the synthetic head's landmark bar (tests/stages/test_landmarks_accuracy.py)


@pytest.fixture(scope="module")
def big_head():
    scan, truth = astronaut_head(N_FACES)
    out = clean.run(clean.Config(face_budget=BUDGET), {}, scan, rng=np.random.default_rng(0))
    return scan, truth, out


def test_working_copy_keeps_the_texture(big_head):
    scan, _, out = big_head
    assert len(scan.faces) > 0.99 * N_FACES and not out.changed  # nothing to repair
    work = clean.scan_for(scan, out, "working")
    assert clean.scan_for(scan, out, "full") is scan  # sample: the full-resolution scan
    assert out.n_faces_working == len(work.faces) and 0.95 * BUDGET <= len(work.faces) <= BUDGET
    assert work.uv is not None and work.texture is scan.texture
    assert work.uv.min() >= 0.0 and work.uv.max() <= 1.0
    cfg = render.Config(backend="embree", yaws_deg=(0.0,), pitches_deg=())
    full_r = render.run(cfg, {}, scan, rng=np.random.default_rng(0))
    work_r = render.run(cfg, {}, work, rng=np.random.default_rng(0))
    assert work_r.color_source == "texture"
    both = full_r.mask[0] & work_r.mask[0]
    assert both.sum() > 0.99 * full_r.mask[0].sum()
    diff = np.abs(full_r.rgb_unlit[0].astype(int) - work_r.rgb_unlit[0])[both].max(axis=1)
    print(
        f"frontal unlit render, working copy vs full: mean {diff.mean():.2f}, "
        f"p99 {np.percentile(diff, 99):.0f}"
    )
    assert diff.mean() < 2.0 and np.percentile(diff, 99) < 40


def test_landmarks_on_the_working_copy_are_within_the_bar(big_head):
    scan, truth, out = big_head
    work = clean.scan_for(scan, out, "working")
    r = render.run(render.Config(backend="embree"), {}, work, rng=np.random.default_rng(0))
    lm = landmarks.run(landmarks.Config(), {"render": r}, work, rng=np.random.default_rng(0))
    err = np.where(lm.valid, np.linalg.norm(lm.lmk3d - truth, axis=1), np.inf)
    iod = float(np.linalg.norm(truth[36] - truth[45]))
    inner = float(np.median(err[17:]))
    print(
        f"working copy ({len(work.faces):,} of {len(scan.faces):,} faces): inner median {inner:.2f} mm "
        f"= {100 * inner / iod:.2f} % IOD, {int(lm.valid.sum())}/68 valid"
    )
    assert lm.valid[17:].all() and inner <= MAX_INNER_IOD * iod  # the inner 51 (the bar's points)
    ok = lm.valid
    tri = work.vertices[work.faces[lm.face_ids[ok]]]  # the landmarks lie on the working copy
    np.testing.assert_allclose(np.einsum("nk,nkd->nd", lm.bary[ok], tri), lm.lmk3d[ok], rtol=0, atol=1e-6)
