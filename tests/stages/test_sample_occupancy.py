"""Occupancy labels: winding number vs an independent inside test, and robustness to holes."""

import numpy as np
import trimesh
from trimesh.ray.ray_pyembree import RayMeshIntersector

from headprep.geometry.frames import apply
from headprep.geometry.winding import inside_labels, orientation_sign

RAY_DIRECTION = np.array([0.4395064455, 0.617598629942, 0.652231566745])  # fixed, not axis-aligned


def ray_parity(vertices, faces, points):
    """Single-ray parity inside test (what kaolin's check_sign does): odd hit count = inside."""
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    directions = np.tile(RAY_DIRECTION / np.linalg.norm(RAY_DIRECTION), (len(points), 1))
    _, ray_idx, _ = RayMeshIntersector(mesh).intersects_location(points, directions, multiple_hits=True)
    return np.bincount(ray_idx, minlength=len(points)) % 2 == 1


def _train_mesh(case, small_sample):
    return apply(small_sample.T_scan_to_train, case.scan.vertices), case.scan.faces


def test_sample_labels_agree_with_embree_contains_on_watertight_mesh(case, small_sample):
    V, F = _train_mesh(case, small_sample)
    mesh = trimesh.Trimesh(V, F, process=False)
    assert mesh.is_watertight
    assert isinstance(mesh.ray, RayMeshIntersector)  # embree engine
    truth = mesh.contains(small_sample.occ_points.astype(np.float64))
    agree = float(np.mean(truth == small_sample.occ_labels.astype(bool)))
    n_near = small_sample.n_near_face + small_sample.n_near_rest
    agree_near = float(np.mean(truth[:n_near] == small_sample.occ_labels[:n_near].astype(bool)))
    print(
        f"winding vs embree contains (watertight): all {100 * agree:.3f} %, "
        f"near-surface {100 * agree_near:.3f} %"
    )
    assert agree >= 0.999
    assert 0.2 < truth[:n_near].mean() < 0.8  # the near-surface set straddles the surface


def test_sample_winding_survives_holes_while_ray_parity_fails(case, small_sample):
    V, F = _train_mesh(case, small_sample)
    n_near = small_sample.n_near_face + small_sample.n_near_rest
    pts = small_sample.occ_points[:n_near].astype(np.float64)
    truth = trimesh.Trimesh(V, F, process=False).contains(pts)
    rng = np.random.default_rng(5)
    keep = np.sort(rng.choice(len(F), size=int(round(0.95 * len(F))), replace=False))
    holed = F[keep]
    assert not trimesh.Trimesh(V, holed, process=False).is_watertight
    wn, _, _ = inside_labels(V, holed, pts)
    parity = ray_parity(V, holed, pts)
    contains = trimesh.Trimesh(V, holed, process=False).contains(pts)
    a_wn, a_par, a_con = (float(np.mean(x == truth)) for x in (wn, parity, contains))
    print(
        f"5 % faces removed, near-surface points: winding {100 * a_wn:.2f} %, single-ray parity "
        f"{100 * a_par:.2f} %, trimesh contains (two-way parity) {100 * a_con:.2f} %"
    )
    assert a_wn >= 0.99
    assert a_par < 0.99
    # on the watertight mesh the single-ray parity is right: the failure is the holes
    assert np.mean(ray_parity(V, F, pts) == truth) >= 0.999


def test_sample_orientation_sign_corrects_inverted_meshes(case, small_sample):
    V, F = _train_mesh(case, small_sample)
    flipped = F[:, ::-1]
    assert orientation_sign(V, F) == 1.0 and orientation_sign(V, flipped) == -1.0
    pts = small_sample.occ_points[:2000].astype(np.float64)
    a, _, _ = inside_labels(V, F, pts)
    b, w, sign = inside_labels(V, flipped, pts)
    assert sign == -1.0 and np.array_equal(a, b) and w.max() > 0.5
