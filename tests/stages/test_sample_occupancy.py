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


def test_banded_winding_labels_equal_the_default_evaluation(demo_data):
    """for_labels: the cheap walk plus the default one near 0.5 gives the default's labels
    exactly, and numbers within the measured error of the cheap walk elsewhere (a demo
    scan: open at the neck, holes, hair shell, mouth interior)."""
    from headprep.geometry.winding import LABEL_BAND, WindingTree
    from headprep.scan.load import read_scan

    path = sorted((demo_data / "scans").glob("*/*.obj"))[0]
    scan = read_scan(path, scan_id=path.stem, unit="mm")
    V, F = scan.vertices, scan.faces
    rng = np.random.default_rng(0)
    lo, hi = V.min(0), V.max(0)
    c, h = 0.5 * (lo + hi), 0.75 * float((hi - lo).max())
    near = V[rng.integers(0, len(V), 20000)] + rng.normal(scale=0.01 * h, size=(20000, 3))
    Q = np.concatenate([rng.uniform(c - h, c + h, (20000, 3)), near])
    tree = WindingTree(V, F)
    ref, fast = tree(Q), tree.for_labels(Q)
    assert np.array_equal(ref > 0.5, fast > 0.5)
    band = np.abs(np.abs(fast) - 0.5) < LABEL_BAND
    assert band.any() and np.array_equal(fast[band], ref[band])  # re-evaluated: the default's numbers
    np.testing.assert_allclose(fast, ref, rtol=0, atol=0.05)  # the cheap walk: <= 0.021 measured
    # the inward-facing copy: same labels under the orientation sign
    Fi = F[:, ::-1].copy()
    ti = WindingTree(V, Fi)
    assert np.array_equal(ti(Q) < -0.5, ti.for_labels(Q) < -0.5)
