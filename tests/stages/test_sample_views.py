"""Training views: camera conventions, yaw about the root joint, per-view global orientation."""

import numpy as np
import torch
import trimesh
from sample_toys import flame_params

from headprep.geometry.frames import apply
from headprep.geometry.mesh_sampling import bary_points
from headprep.imaging.ortho import pixel_centres, render_yaw_views, yaw_rotation

NORMAL_TOL = 0.03  # tessellation of a subdivision-4 icosphere + uint8 quantisation


def test_sample_ortho_views_of_a_sphere_follow_the_camera_convention():
    r, c, p = 0.3, np.array([0.35, 0.2, 0.1]), np.array([0.0, -0.1, -0.05])
    ico = trimesh.creation.icosphere(subdivisions=4)
    V = np.asarray(ico.vertices) * r + c
    F = np.asarray(ico.faces, dtype=np.int64)
    vcol = 0.5 + 0.5 * np.asarray(ico.vertex_normals)  # colour = mesh-frame normal, encoded

    def color_fn(fid, bary):
        return np.einsum("nk,nkd->nd", bary, vcol[F[fid]])

    yaws = 2 * np.pi * np.arange(9) / 9
    size = 96
    views = render_yaw_views(V, F, color_fn, yaws, p, size=size)
    xs, ys = pixel_centres(size)
    X, Y = np.meshgrid(xs, ys)  # row i -> y, column j -> x
    px = 2.0 / size
    for k, yaw in enumerate(yaws):
        R = yaw_rotation(yaw)
        cc = R @ (c - p) + p
        d = np.hypot(X - cc[0], Y - cc[1])
        assert views.mask[k][d < r - 2 * px].all() and not views.mask[k][d > r + 2 * px].any()
        assert (views.rgb[k][~views.mask[k]] == 255).all() and (views.normal[k][~views.mask[k]] == 255).all()
        inner = d < 0.8 * r
        n_true = np.stack([X - cc[0], Y - cc[1], np.sqrt(np.maximum(r * r - d * d, 0))], axis=-1) / r
        n_img = views.normal[k].astype(np.float64) / 255 * 2 - 1
        assert np.abs(n_img[inner] - n_true[inner]).max() < NORMAL_TOL
        # the rgb encodes the mesh-frame normal: turning it by the yaw gives the view-frame one
        n_mesh = views.rgb[k].astype(np.float64) / 255 * 2 - 1
        assert np.abs(n_mesh[inner] @ R.T - n_true[inner]).max() < NORMAL_TOL
    # +x to the right, +y up: the sphere centre (x > 0, y > 0 of the pivot-free view 0)
    rows, cols = np.nonzero(views.mask[0])
    assert cols.mean() > size / 2 and rows.mean() < size / 2


def test_sample_ortho_view_colours_come_from_the_hit_point():
    # a single quad at z = 0 facing +z; colour = hit position -> each pixel sees its own centre
    V = np.array([[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [0.5, 0.5, 0.0], [-0.5, 0.5, 0.0]])
    F = np.array([[0, 1, 2], [0, 2, 3]])

    def color_fn(fid, bary):
        return np.clip(bary_points(V, F, fid, bary) + 0.5, 0, 1)

    v = render_yaw_views(V, F, color_fn, np.zeros(1), np.zeros(3), size=32)
    xs, ys = pixel_centres(32)
    X, Y = np.meshgrid(xs, ys)
    m = v.mask[0]
    np.testing.assert_allclose(v.rgb[0][m][:, 0] / 255, X[m] + 0.5, rtol=0, atol=0.6 / 255 + 1e-6)
    np.testing.assert_allclose(v.rgb[0][m][:, 1] / 255, Y[m] + 0.5, rtol=0, atol=0.6 / 255 + 1e-6)
    assert m.sum() == 16 * 16  # the quad covers exactly the central 16 x 16 pixels


def test_sample_view_global_orient_is_yaw_composed_with_the_fit(case, small_sample, toy_flame):
    """Re-posing FLAME with view_global_orient[k] equals turning the fitted mesh by the yaw about J0."""
    fitted = apply(small_sample.T_flame_to_train, case.fit.vertices)
    J0 = small_sample.root_joint
    for k, yaw in enumerate(small_sample.view_yaw):
        p = dict(case.params, global_orient=small_sample.view_global_orient[k])
        with torch.no_grad():
            v = toy_flame.layer()(flame_params(p))["vertices"][0].numpy()
        turned = (fitted - J0) @ yaw_rotation(yaw).T + J0
        np.testing.assert_allclose(apply(small_sample.T_flame_to_train, v), turned, rtol=0, atol=1e-6)
    np.testing.assert_allclose(small_sample.view_yaw, 2 * np.pi * np.arange(9) / 9, rtol=0, atol=1e-12)


def test_sample_views_format(small_sample, small_cfg):
    K, S = small_cfg.n_views, small_cfg.view_size
    assert small_sample.view_rgb.shape == (K, S, S, 3) and small_sample.view_rgb.dtype == np.uint8
    assert small_sample.view_normal.shape == (K, S, S, 3) and small_sample.view_normal.dtype == np.uint8
    assert small_sample.view_mask.any(axis=(1, 2)).all()
    assert (small_sample.view_rgb[~small_sample.view_mask] == 255).all()
