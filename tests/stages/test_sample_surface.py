"""Surface samples: on the scan, unit outward normals, analytic texture colours; geometry helpers."""

import igl
import numpy as np
from sample_toys import analytic_color, make_case

from headprep.geometry.frames import apply
from headprep.geometry.mesh_sampling import face_areas_normals, random_barycentrics, sample_area
from headprep.stages import sample as sample_stage
from headprep.tolerances import TOL

ON_SURFACE_REL = 1e-6  # of the head size (bounding-box diagonal)


def test_sample_surface_points_lie_on_the_scan(case, small_sample):
    scan = case.scan
    T_t2s = np.linalg.inv(small_sample.T_scan_to_train)
    pts = apply(T_t2s, small_sample.surf_points.astype(np.float64))
    sq, _, _ = igl.point_mesh_squared_distance(pts, scan.vertices, scan.faces)
    rel = float(np.sqrt(sq.max()) / scan.extent)
    print(f"max surface-sample distance to the scan: {rel:.2e} of the head size")
    assert rel <= ON_SURFACE_REL
    # and on the face the sample came from (distance to that triangle alone)
    tri = scan.vertices[scan.faces[small_sample.surf_face_ids[:500]]]
    d = [
        igl.point_mesh_squared_distance(p[None], t, np.array([[0, 1, 2]]))[0][0]
        for p, t in zip(pts[:500], tri)
    ]
    assert np.sqrt(max(d)) / scan.extent <= ON_SURFACE_REL


def test_sample_surface_normals_are_unit_outward_face_normals(case, small_sample):
    n = small_sample.surf_normals.astype(np.float64)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, rtol=0, atol=TOL.f32)
    V = apply(small_sample.T_scan_to_train, case.scan.vertices)
    _, fn = face_areas_normals(V, case.scan.faces)
    np.testing.assert_allclose(n, fn[small_sample.surf_face_ids], rtol=0, atol=TOL.f32)
    # outward: a small step along the normal leaves the (convex-ish) head, a step against enters it
    p = small_sample.surf_points.astype(np.float64)
    from headprep.geometry.winding import winding_numbers

    F = case.scan.faces
    assert np.mean(winding_numbers(V, F, p + 1e-3 * n) < 0.5) > 0.999
    assert np.mean(winding_numbers(V, F, p - 1e-3 * n) > 0.5) > 0.999


def test_sample_surface_colors_equal_the_analytic_ramp(case, small_sample):
    T_t2s = np.linalg.inv(small_sample.T_scan_to_train)
    pts = apply(T_t2s, small_sample.surf_points.astype(np.float64))
    expected = analytic_color(case.uvmap(pts))
    got = small_sample.surf_colors
    assert got.dtype == np.float32 and got.min() >= 0 and got.max() <= 1
    err = np.abs(got - expected).max()
    print(f"max |colour - analytic ramp| = {err:.2e}")
    np.testing.assert_allclose(got, expected, rtol=0, atol=TOL.f32)
    assert small_sample.color_source == "texture"


def test_sample_vertex_colors_without_texture(toy_flame, small_cfg):
    c = make_case(toy_flame, seed=1, textured=False)
    out = sample_stage.run(
        small_cfg, {"fit-flame": c.fit}, c.scan, rng=np.random.default_rng(0), flame=toy_flame
    )
    assert out.color_source == "vertex"
    np.testing.assert_allclose(
        out.surf_colors, np.tile([0.2, 0.4, 0.6], (len(out.surf_colors), 1)), rtol=0, atol=TOL.f32
    )


def test_sample_area_sampling_is_area_uniform():
    # two triangles, areas 1 : 3 -> draws 1 : 3; barycentrics uniform (mean 1/3 each)
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [3, 0, 1], [6, 0, 1], [3, 2, 1.0]])
    F = np.array([[0, 1, 2], [3, 4, 5]])
    fid, bary = sample_area(V, F, 200000, np.random.default_rng(0))
    assert abs(np.mean(fid == 1) - 0.75) < 0.005
    np.testing.assert_allclose(bary.mean(axis=0), 1 / 3, rtol=0, atol=0.005)
    b = random_barycentrics(1000, np.random.default_rng(1))
    assert b.min() >= 0 and np.allclose(b.sum(axis=1), 1.0, rtol=0, atol=TOL.f64)
