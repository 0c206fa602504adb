"""Inner-lip points in the mouth gap (headprep.stages.mouth_gap) and the geometric-median
fusion (headprep.stages.lift.fuse), against exact geometry.

The mouth: a plane at depth Z0 with a slot (the gap between the lips) GAP px tall, DEEP
scan units deeper; the rim of the upper lip is the last row above the slot."""

import numpy as np
import pytest

from headprep.geometry.raycast import MeshRaycaster
from headprep.stages import lift, mouth_gap

H = W = 128
Z0, DEEP, F = 600.0, 10.0, 900.0  # scan units (mm), focal px: 1 mm = 1.5 px at Z0
SLOT = (60, 66)  # rows of the slot [60, 66): 6 px = 4 mm tall


def _mouth():
    depth = np.full((1, H, W), Z0)
    depth[0, SLOT[0] : SLOT[1], 30:100] = Z0 + DEEP
    mask = np.ones((1, H, W), bool)
    K = np.array([[[F, 0.0, W / 2], [0.0, F, H / 2], [0.0, 0.0, 1.0]]])
    pts = np.full((1, 68, 2), 10.0)  # every point well off the mouth, on the plane
    pts[0, 51] = (64.0, 50.0)  # outer upper lip, above the slot
    pts[0, 57] = (64.0, 76.0)  # outer lower lip, below
    return depth, mask, K, pts


def test_gap_mask_finds_the_slot_only():
    depth, mask, _, _ = _mouth()
    gap = mouth_gap.gap_mask(depth[0], mask[0], radius_px=4, depth_tol=3.0)
    assert gap[SLOT[0] : SLOT[1], 40:90].all()
    assert gap.sum() == (SLOT[1] - SLOT[0]) * 70  # nothing outside the slot
    # A slot wider than the opening's square is not a gap: it is a real hollow.
    assert not mouth_gap.gap_mask(depth[0], mask[0], radius_px=2, depth_tol=3.0).any()


def test_bridge_moves_a_point_in_the_gap_to_its_lip_rim():
    depth, mask, K, pts = _mouth()
    pts[0, 62] = (64.3, 62.6)  # upper inner lip, 2.6 px into the slot
    pts[0, 66] = (64.0, 68.0)  # lower inner lip, on the lower lip: stays
    out, moved = mouth_gap.bridge(pts, np.array([True]), depth, mask, K, half_width=4.0, depth_tol=3.0)
    # Walked towards 51 (straight up) to the first row above the slot, at a pixel centre.
    np.testing.assert_allclose(out[0, 62], (64.0, SLOT[0] - 1), rtol=0, atol=1e-12)
    assert moved[0].tolist() == [k == 62 for k in range(68)]
    np.testing.assert_array_equal(out[0, 66], pts[0, 66])
    np.testing.assert_array_equal(np.delete(out[0], 62, axis=0), np.delete(pts[0], 62, axis=0))
    # Off (half width 0), or a view without points: nothing moves.
    out, moved = mouth_gap.bridge(pts, np.array([True]), depth, mask, K, half_width=0.0, depth_tol=3.0)
    assert not moved.any() and np.array_equal(out, pts)
    out, moved = mouth_gap.bridge(pts, np.array([False]), depth, mask, K, half_width=4.0, depth_tol=3.0)
    assert not moved.any()


def _lifts(points: np.ndarray, face_id: np.ndarray) -> lift.Lifts:
    """Lifts of one landmark in V views at ``points`` (V, 3), seen along -z."""
    n = len(points)
    return lift.Lifts(
        ok=np.ones((n, 1), bool),
        hit=np.ones((n, 1), bool),
        points=points[:, None],
        face_id=face_id[:, None],
        bary=np.tile([1.0, 0.0, 0.0], (n, 1, 1)),
        cos_view=np.ones((n, 1)),
        rays=np.tile([0.0, 0.0, -1.0], (n, 1, 1)),
        kind=np.full((n, 1), lift.RAY, np.int8),
    )


def test_fused_point_is_the_geometric_median_on_the_surface():
    # Five views' lifts on the plane z = 0, at x = 0, 1, 2, 3 and 100 (one far off): the
    # geometric median is x = 2 (the middle one), the mean x = 21.2; both are re-projected
    # onto the plane along the views' ray (-z).
    v = np.array([[-200.0, -200.0, 0.0], [200.0, -200.0, 0.0], [0.0, 300.0, 0.0]])
    caster = MeshRaycaster(v, np.array([[0, 1, 2]]))
    pts = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [3.0, 0.0, 0.0], [100.0, 0.0, 0.0]])
    lf = _lifts(pts, np.zeros(5, np.int64))
    keep_all = dict(outlier_k=1e3, outlier_floor=1e3, min_views=1, backoff=1.0)
    atol = 1e-4  # embree casts in float32 (~3e-6 here); Weiszfeld stops within ~1e-5 of a data point
    out = lift.fuse(caster, lf, **keep_all)
    assert out.valid[0] and out.used[0].all() and out.face_id[0] == 0
    np.testing.assert_allclose(out.points[0], [2.0, 0.0, 0.0], rtol=0, atol=atol)
    out = lift.fuse(caster, lf, **keep_all, point="mean")
    np.testing.assert_allclose(out.points[0], [21.2, 0.0, 0.0], rtol=0, atol=atol)
    # Weights move the median: the view at x = 3 weighs as much as the other four.
    w = np.array([[1.0], [1.0], [1.0], [4.0], [1.0]])
    out = lift.fuse(caster, lf, **keep_all, weights=w)
    np.testing.assert_allclose(out.points[0], [3.0, 0.0, 0.0], rtol=0, atol=atol)
    np.testing.assert_allclose(out.weight[0], w[:, 0] / w.sum(), rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="median"):
        lift.fuse(caster, lf, **keep_all, point="medoid")


def test_geometric_median_is_robust_to_one_far_point():
    x = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [100.0, 100.0]])
    g = lift._geometric_median(x, np.ones(5))
    assert np.linalg.norm(g - 0.5) <= 0.6  # the mean is at (20.4, 20.4)
    # Symmetric points: the median is their centre.
    x = np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]])
    np.testing.assert_allclose(lift._geometric_median(x, np.ones(4)), 0.0, rtol=0, atol=1e-6)
