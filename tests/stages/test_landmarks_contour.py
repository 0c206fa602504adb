"""Silhouette lifts of the contour landmarks (headprep.stages.contour) and their fusion
(headprep.stages.lift.fuse_contour), against exact geometry: the contour generator of a
sphere seen from a point at distance d is the circle of points x with x . c = r^2."""

import numpy as np
import trimesh

from headprep.geometry.cameras import intrinsics, look_at, project
from headprep.geometry.mesh_sampling import vertex_normals
from headprep.geometry.raycast import MeshRaycaster
from headprep.stages import contour, lift

R, D, SIZE = 1.0, 5.0, 512


def _sphere():
    m = trimesh.creation.icosphere(subdivisions=5, radius=R)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def _camera():
    K = intrinsics(800.0, SIZE, SIZE)
    c2w = look_at(np.array([0.0, 0.0, D]), np.zeros(3), np.array([0.0, 1.0, 0.0]))
    return K, c2w


def test_contour_generator_of_a_sphere_is_the_tangent_circle():
    v, f = _sphere()
    gen = contour.contour_generator(v, f, vertex_normals(v, f), np.array([0.0, 0.0, D]))
    assert len(gen.points) > 100
    # tangent circle: z = r^2 / d, |x| = r (to the tessellation: edge ~0.03 r)
    np.testing.assert_allclose(gen.points[:, 2], R * R / D, rtol=0, atol=0.01)
    np.testing.assert_allclose(np.linalg.norm(gen.points, axis=1), R, rtol=0, atol=0.005)
    tri = v[f[gen.face_id]]
    np.testing.assert_allclose(np.einsum("nk,nkd->nd", gen.bary, tri), gen.points, rtol=0, atol=1e-12)


def test_silhouette_lift_replaces_a_missing_ray_and_keeps_a_good_hit():
    v, f = _sphere()
    K, c2w = _camera()
    caster = MeshRaycaster(v, f)
    # The silhouette's radius in pixels: the tangent circle's projection.
    rim = np.array([[np.sqrt(R * R - (R * R / D) ** 2), 0.0, R * R / D]])
    rim_uv, _ = project(K, c2w, rim)
    centre_uv, _ = project(K, c2w, np.zeros((1, 3)))
    outside = rim_uv[0] + np.array([3.0, 0.0])  # 3 px outside the outline: the ray misses
    inside = centre_uv[0]  # the sphere's front: the ray's own hit stands
    uv = np.stack([outside, inside])
    from headprep.geometry.cameras import pixel_rays

    o, d = pixel_rays(K, c2w, uv)
    h = caster.cast(o, d)
    assert not h.hit[0] and h.hit[1]
    s = contour.silhouette_lifts(
        caster,
        vertex_normals(v, f),
        K,
        c2w,
        uv,
        h.t,
        h.hit,
        radius_px=6.0,
        step=0.05,
        vis_tol=0.01,
    )
    assert s.found.tolist() == [True, False]
    p = s.points[0]
    assert abs(np.linalg.norm(p) - R) <= 0.005 and abs(p[2] - R * R / D) <= 0.01
    puv, _ = project(K, c2w, p[None])
    assert np.linalg.norm(puv[0] - outside) <= 6.0


def _lifts(points: np.ndarray) -> lift.Lifts:
    """Lifts of one landmark in V views at ``points`` (V, 3), on face 0."""
    n = len(points)
    return lift.Lifts(
        ok=np.ones((n, 1), bool),
        hit=np.ones((n, 1), bool),
        points=points[:, None],
        face_id=np.zeros((n, 1), np.int64),
        bary=np.tile([1.0, 0.0, 0.0], (n, 1, 1)),
        cos_view=np.zeros((n, 1)),
        rays=np.tile([0.0, 0.0, -1.0], (n, 1, 1)),
        kind=np.full((n, 1), lift.SILHOUETTE, np.int8),
    )


def test_fuse_contour_needs_agreeing_near_frontal_views():
    v = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    caster = MeshRaycaster(v, np.array([[0, 1, 2]]))
    empty = lift.fuse(caster, _lifts(np.zeros((3, 3))), 3.0, 0.0, 1, 0.1, index=np.array([], np.int64))
    # Two frontal views agree (0.002 apart), the third is oblique: valid, from the two.
    lf = _lifts(np.array([[0.0, 0.0, 0.0], [0.002, 0.0, 0.0], [0.5, 0.0, 0.0]]))
    out = lift.fuse_contour(lf, caster, np.array([0]), np.array([0.0, 10.0, 40.0]), 25.0, 0.008, 2, empty)
    assert out.valid[0] and out.reason[0] == ""
    assert out.used[0].tolist() == [True, True, False]
    # The frontal views disagree by 10x the tolerance: invalid, with the reason.
    lf = _lifts(np.array([[0.0, 0.0, 0.0], [0.08, 0.0, 0.0], [0.0, 0.0, 0.0]]))
    out = lift.fuse_contour(lf, caster, np.array([0]), np.array([0.0, 10.0, 40.0]), 25.0, 0.008, 2, empty)
    assert not out.valid[0] and "agree" in out.reason[0]
    # Only one view near the front: invalid.
    out = lift.fuse_contour(lf, caster, np.array([0]), np.array([0.0, 30.0, 40.0]), 25.0, 0.008, 2, empty)
    assert not out.valid[0] and "within 25 deg" in out.reason[0]
