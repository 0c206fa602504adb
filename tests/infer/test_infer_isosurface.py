"""Multi-resolution occupancy search + marching cubes on analytic fields and the trained model.

Tolerances: marching cubes interpolates the field linearly along grid edges; for the signed
distance of a sphere of radius r that puts vertices within h^2 / (8 r) of the sphere (h the
cell size); RADIUS_ATOL allows twice that. The multi-resolution grid must give exactly the
dense grid's mesh (same vertices to float32 rounding, same faces) wherever the coarse grid
sees the surface.
"""

import numpy as np
import pytest
import torch
import trimesh

from headprep.geometry.isosurface import (
    cube_box,
    extract_isosurface,
    final_resolution,
    keep_large_components,
    marching_cubes,
    multires_grid,
)
from headprep.model.canonical_mesh import canonical_box, logit_fn

CENTRE = np.array([0.05, -0.02, 0.01])
R = 0.5
RES = 64
MESH_ATOL = 1e-6  # multi-resolution vs dense vertices (float32 grid values)
# the network's float32 logits change at the 1e-6 level with the batch a point is evaluated
# in (the two searches batch different points); vertex positions then move by ~1e-5
MODEL_MESH_ATOL = 1e-4


def sphere(points, centre=CENTRE, r=R):
    return r - np.linalg.norm(points - centre, axis=1)


def test_sphere_radius_volume_and_orientation():
    origin, side = np.array([-1.0, -1.0, -1.0]), 2.0
    verts, faces, grid = extract_isosurface(sphere, origin, side, RES, coarse=RES)
    h = side / RES
    radius_atol = 2 * h**2 / (8 * R)
    r = np.linalg.norm(verts - CENTRE, axis=1)
    np.testing.assert_allclose(r, R, rtol=0, atol=radius_atol)
    mesh = trimesh.Trimesh(verts, faces, process=False)
    assert mesh.is_watertight
    assert abs(mesh.volume / (4 / 3 * np.pi * R**3) - 1) < 0.01
    # outward: every face normal points away from the centre
    assert (np.einsum("ij,ij->i", mesh.face_normals, mesh.triangles_center - CENTRE) > 0).all()
    assert grid.n_evaluated == grid.n_dense == (RES + 1) ** 3


@pytest.mark.parametrize("coarse", [8, 16])
def test_multires_equals_dense_on_analytic_fields(coarse):
    def field(p):  # two spheres and a thin-walled bump: several components, curvature
        a = sphere(p)
        b = sphere(p, np.array([-0.6, 0.6, 0.5]), 0.18)
        return np.maximum(a, b)

    origin, side = np.array([-1.0, -1.0, -1.0]), 2.0
    dv, df, dg = extract_isosurface(field, origin, side, RES, coarse=RES)
    mv, mf, mg = extract_isosurface(field, origin, side, RES, coarse=coarse)
    assert mv.shape == dv.shape and np.array_equal(mf, df)
    np.testing.assert_allclose(mv, dv, rtol=0, atol=MESH_ATOL)
    assert mg.n_evaluated < 0.35 * dg.n_dense  # the point of the search
    # the sign of every grid value agrees with the dense grid (far cells are interpolated)
    assert np.array_equal(mg.values > 0, dg.values > 0)


def test_resolution_rounding_components_and_capping():
    assert final_resolution(256, 32) == 256 and final_resolution(100, 32) == 128
    assert final_resolution(16, 32) == 32
    origin, side = cube_box(np.array([-0.5, -0.5, -0.5]), np.array([0.5, 0.5, 0.5]), padding=0.5)
    np.testing.assert_allclose(origin, -1.0, rtol=0, atol=1e-12)
    assert side == 2.0

    def two(p):
        return np.maximum(sphere(p), sphere(p, np.array([-0.7, 0.7, 0.7]), 0.12))

    v, f, _ = extract_isosurface(two, origin, side, 32, coarse=32)
    kv, kf = keep_large_components(v, f, 0.5)
    assert len(kf) < len(f) and trimesh.Trimesh(kv, kf).is_watertight
    assert np.linalg.norm(kv - CENTRE, axis=1).max() < R + 0.05  # the small sphere is gone

    def cylinder(p):  # leaves the box at y = -1 and y = 1: capped by default, open otherwise
        return 0.3 - np.linalg.norm(p[:, [0, 2]], axis=1)

    g = multires_grid(cylinder, origin, side, 32, coarse=32)
    assert trimesh.Trimesh(*marching_cubes(g, close=True)).is_watertight
    assert not trimesh.Trimesh(*marching_cubes(g, close=False)).is_watertight
    assert marching_cubes(multires_grid(lambda p: -np.ones(len(p)), origin, side, 8, coarse=8))[1].shape == (
        0,
        3,
    )


def test_multires_equals_dense_on_the_trained_model(trained):
    from headprep.infer.avatars import load_model

    lm = load_model(trained.ckpt1, flame=trained.flame, device="cpu")
    model = lm.model.coarse
    betas = torch.as_tensor(trained.data2.scan(0).flame["betas"], dtype=torch.float32)[None]
    with torch.no_grad():
        vol = model.occupancy.volume(model.z_shape.weight[:1])
    fn = logit_fn(model, vol, betas)
    origin, side = canonical_box(model, betas, 0.15)
    dv, df, dg = extract_isosurface(fn, origin, side, RES, coarse=RES)
    mv, mf, mg = extract_isosurface(fn, origin, side, RES, coarse=16)
    assert len(df) > 1000
    assert mv.shape == dv.shape and np.array_equal(mf, df)
    np.testing.assert_allclose(mv, dv, rtol=0, atol=MODEL_MESH_ATOL)
    print(f"model field: {mg.n_evaluated} of {dg.n_dense} grid points evaluated")
