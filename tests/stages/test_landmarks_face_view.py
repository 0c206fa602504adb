"""landmarks: the face view, a render aimed along the face's own front (headprep.stages.face_view,
``landmarks.face_view``, off by default)."""

import dataclasses

import numpy as np
from render_testlib import demo_scan, landmark_errors, rng0

from headprep.artifacts import load_npz
from headprep.geometry.cameras import project
from headprep.stages import face_view, landmarks, lift, render


def _scan(demo_data, sid):
    return demo_scan(demo_data, sid), load_npz(demo_data / "ground_truth" / f"{sid}.npz")["landmarks3d"]


def test_face_view_looks_along_the_true_front_and_carries_the_fusion(demo_data):
    """demo001 is turned ~11 deg from the ring's nearest view. The face view's camera looks
    at the face within 3 deg of the true front (the normal of the true eye / mouth corners),
    the true landmarks project inside its image, it carries most of the inner points'
    weight, and the inner error drops against the ring alone (measured 3.06 -> 2.50 % IOD)."""
    scan, truth = _scan(demo_data, "demo001")
    r = render.run(render.Config(), {}, scan, rng=rng0())
    out = landmarks.run(landmarks.Config(face_view=True), {"render": r}, scan, rng=rng0())
    ring = landmarks.run(landmarks.Config(), {"render": r}, scan, rng=rng0())
    assert out.view_names == (*r.view_names, face_view.FACE_VIEW)
    assert ring.view_names == tuple(r.view_names)
    f = len(r.view_names)
    true_front = lift.face_forward(truth, np.ones(68, bool), r.c2w[:, :3, 3])
    to_camera = out.c2w[f, :3, 3] - truth[17:].mean(axis=0)
    angle = np.rad2deg(np.arccos(to_camera @ true_front / np.linalg.norm(to_camera)))
    ring_best = np.rad2deg(
        np.arccos(
            np.max(
                (r.c2w[:, :3, 3] - truth[17:].mean(0))
                @ true_front
                / np.linalg.norm(r.c2w[:, :3, 3] - truth[17:].mean(0), axis=1)
            )
        )
    )
    print(f"face view {angle:.1f} deg off the true front (ring's best {ring_best:.1f} deg)")
    assert angle <= 3.0 < ring_best
    uv, z = project(out.K[f], out.c2w[f], truth)
    size = r.rgb_unlit.shape[1]
    assert (z > 0).all() and ((uv >= 0) & (uv < size)).all()
    assert out.detected[f] and np.isfinite(out.pts2d[f]).all()
    inner = np.arange(17, 68)
    share = out.weight[inner, f][out.valid[inner]]
    assert np.median(share) >= 0.5
    e_face, _, iod = landmark_errors(out.lmk3d, truth)
    e_ring, _, _ = landmark_errors(ring.lmk3d, truth)
    print(
        f"inner median: ring only {100 * e_ring / iod:.2f} % IOD, "
        f"with the face view {100 * e_face / iod:.2f} %"
    )
    assert e_face < e_ring
    # the contour is fused from the ring's views only: the face view adds no contour vote
    assert not out.used[:17, f].any()
    assert np.array_equal(out.valid[:17], ring.valid[:17])
    # the QA sheet shows the face view as a tile of its own (8 tiles, 4 a row: two rows)
    assert out.qa_sheet.shape[0] > 2 * landmarks.QA_TILE


def test_no_face_view_where_the_lit_image_cannot_be_matched(demo_data):
    """An untextured scan is detected on the lit render; a render entry that does not say its
    lighting (written before ``ambient`` was stored) gets no face view rather than one lit
    differently from the ring."""
    scan, _ = _scan(demo_data, "demo000")
    bare = dataclasses.replace(scan, texture=None, uv=None)
    r = render.run(render.Config(), {}, bare, rng=rng0())
    assert r.color_source == "none" and r.ambient == render.Config().ambient
    on = landmarks.Config(face_view=True)
    out = landmarks.run(on, {"render": r}, bare, rng=rng0())
    assert out.image_kind == "lit" and out.view_names[-1] == face_view.FACE_VIEW
    old = dataclasses.replace(r, ambient=None)
    out_old = landmarks.run(on, {"render": old}, bare, rng=rng0())
    assert out_old.view_names == tuple(r.view_names)
