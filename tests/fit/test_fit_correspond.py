"""Closest points on triangles and the correspondence gates."""

import igl
import numpy as np
import trimesh
from scipy.spatial import cKDTree

from headprep.fit.correspond import (
    FlameRegions,
    S2MGate,
    ScanCloud,
    closest_on_mesh,
    gate_s2m,
    neck_plane,
    pairs_m2s,
    sample_scan,
    triangle_normals,
)
from headprep.tolerances import TOL


def _sphere():
    m = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    return np.asarray(m.vertices), np.asarray(m.faces, dtype=np.int64)


def test_closest_point_is_the_projection_on_a_convex_mesh():
    """Outside a convex polyhedron, c + d n (c inside face f) has closest point c on f."""
    V, F = _sphere()
    rng = np.random.default_rng(0)
    f = rng.choice(len(F), 300)
    b = rng.uniform(0.1, 1.0, (300, 3))
    b /= b.sum(1, keepdims=True)
    c = np.einsum("nk,nkd->nd", b, V[F[f]])
    d = rng.uniform(1e-4, 5e-3, 300)
    p = c + d[:, None] * triangle_normals(V, F)[f]
    cl = closest_on_mesh(p, V, F)
    np.testing.assert_array_equal(cl.face_id, f)
    np.testing.assert_allclose(cl.dist, d, rtol=0, atol=TOL.f64)
    np.testing.assert_allclose(cl.bary, b, rtol=0, atol=1e-8)
    np.testing.assert_allclose(np.einsum("nk,nkd->nd", cl.bary, V[F[cl.face_id]]), c, rtol=0, atol=TOL.f64)


def test_closest_points_in_morton_order_equal_the_input_order_query():
    """The Morton-ordered query returns libigl's input-order answer bit for bit (each query
    is answered on its own), on points near, on and far from the mesh, with ties."""
    V, F = _sphere()
    rng = np.random.default_rng(3)
    p = np.concatenate(
        [rng.normal(0.0, 0.12, (2000, 3)), V[:50], np.zeros((5, 3)), rng.normal(0, 2.0, (50, 3))]
    )
    cl = closest_on_mesh(p, V, F)
    sq, fid, C = igl.point_mesh_squared_distance(p, V, F)
    np.testing.assert_array_equal(cl.face_id, fid)
    np.testing.assert_array_equal(cl.points, C)
    np.testing.assert_array_equal(cl.dist, np.sqrt(np.maximum(sq, 0.0)))
    one = closest_on_mesh(p[:1], V, F)
    np.testing.assert_array_equal(one.face_id, fid[:1])


def _regions(F, excluded=None, lips=None):
    n = len(F)
    z = np.zeros(n, dtype=bool)
    return FlameRegions(
        F,
        z if excluded is None else excluded,
        z if lips is None else lips,
        np.ones(n, dtype=bool),
        np.zeros(0, dtype=np.int64),
        np.arange(F.max() + 1),
    )


def test_gates_drop_far_flipped_excluded_and_cropped_points():
    V, F = _sphere()
    fn = triangle_normals(V, F)
    c = V[F].mean(1)
    d = np.full(len(F), 0.002)
    d[:10] = 0.03  # beyond the distance gate
    p = c + d[:, None] * fn
    nrm = fn.copy()
    nrm[10:20] = -fn[10:20]  # normal test
    tilt = np.cross(fn[20:30], [0.0, 0.0, 1.0])
    tilt /= np.linalg.norm(tilt, axis=1, keepdims=True)
    nrm[20:30] = np.cos(np.radians(50)) * fn[20:30] + np.sin(np.radians(50)) * tilt  # 50 deg: kept
    excluded = np.zeros(len(F), dtype=bool)
    excluded[30:40] = True
    lips = np.zeros(len(F), dtype=bool)
    lips[20:25] = True  # 50 deg fails the 45 deg lips gate
    cloud = ScanCloud(p, nrm, cKDTree(p))
    cl = closest_on_mesh(p, V, F)
    gate = S2MGate(0.01, 60.0, 45.0, np.zeros(3), 1.0, 0.0)
    keep = gate_s2m(cloud, cl, fn, _regions(F, excluded, lips), None, gate)
    assert not keep[:10].any() and not keep[10:20].any() and not keep[30:40].any()
    assert not keep[20:25].any() and keep[25:30].all()
    assert keep[40:].all()
    # crop sphere and neck plane, on top of the distance / normal gates
    base = gate_s2m(cloud, cl, fn, _regions(F), None, gate)
    small = S2MGate(0.01, 60.0, 45.0, np.array([0.1, 0.0, 0.0]), 0.08, 0.0)
    keep = gate_s2m(cloud, cl, fn, _regions(F), None, small)
    far = np.linalg.norm(p - [0.1, 0.0, 0.0], axis=1) > 0.08
    assert not keep[far].any() and keep[~far & base].all()
    plane = (np.zeros(3), np.array([0.0, 1.0, 0.0]))
    keep = gate_s2m(cloud, cl, fn, _regions(F), plane, S2MGate(0.01, 60, 45, np.zeros(3), 1.0, 0.01))
    assert not keep[p[:, 1] < 0.01].any() and keep[(p[:, 1] >= 0.01) & base].all()


def test_neck_plane_points_to_the_head():
    ring = np.stack([np.cos(np.linspace(0, 6, 12)), np.full(12, -0.15), np.sin(np.linspace(0, 6, 12))], 1)
    origin, normal = neck_plane(ring, np.arange(12), np.zeros(3))
    np.testing.assert_allclose(normal, [0.0, 1.0, 0.0], rtol=0, atol=TOL.f64)
    np.testing.assert_allclose(origin[1], -0.15, rtol=0, atol=TOL.f64)


def test_m2s_pairs_only_where_the_scan_covers_the_model():
    V, F = _sphere()
    Vn = V / np.linalg.norm(V, axis=1, keepdims=True)
    upper = V[:, 1] > 0  # the "scan" covers the upper half only
    pts = V[upper] * 1.01
    cloud = ScanCloud(pts, Vn[upper], cKDTree(pts))
    pairs = pairs_m2s(cloud, V, Vn, np.arange(len(V)), 0.005, 60.0)
    assert set(pairs.vertex.tolist()) == set(np.flatnonzero(upper).tolist())


def test_sample_scan_is_area_uniform_inside_the_crop_and_seeded():
    m = trimesh.creation.box(extents=[1.0, 1.0, 1.0]).subdivide().subdivide()
    V, F = np.asarray(m.vertices) * 1000.0, np.asarray(m.faces, dtype=np.int64)
    T = np.diag([1e-3, 1e-3, 1e-3, 1.0])  # mm -> m
    a = sample_scan(V, F, T, np.zeros(3), 10.0, None, 0.0, 6000, np.random.default_rng(0))
    b = sample_scan(V, F, T, np.zeros(3), 10.0, None, 0.0, 6000, np.random.default_rng(0))
    np.testing.assert_array_equal(a.points, b.points)
    top = np.isclose(a.points[:, 1], 0.5)
    assert abs(top.mean() - 1 / 6) < 0.02  # one face of six, by area
    np.testing.assert_allclose(np.linalg.norm(a.normals, axis=1), 1.0, rtol=0, atol=TOL.f64)
    assert (a.normals[top, 1] > 0.0).all()  # interpolated vertex normals, tilted near the box edges
    plane = (np.zeros(3), np.array([0.0, 1.0, 0.0]))
    c = sample_scan(V, F, T, np.zeros(3), 10.0, plane, 0.1, 3000, np.random.default_rng(0))
    assert c.points[:, 1].min() >= -0.1 - 0.25  # faces whose centroid lies above y = -0.1
