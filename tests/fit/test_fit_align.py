"""Umeyama similarity and its trimmed, outlier-rejecting variant."""

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from headprep.fit.align import robust_similarity, umeyama
from headprep.tolerances import TOL


def _pair(seed: int, n: int = 51, noise: float = 0.0):
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(n, 3)) * 0.04
    R = Rotation.random(random_state=seed).as_matrix()
    s, t = 1000.0 * rng.uniform(0.8, 1.2), rng.normal(size=3) * 100
    dst = s * src @ R.T + t + rng.normal(size=(n, 3)) * noise
    return src, dst, s, R, t


def test_umeyama_recovers_exact_similarity():
    src, dst, s, R, t = _pair(0)
    s2, R2, t2 = umeyama(src, dst)
    np.testing.assert_allclose(s2, s, rtol=0, atol=1e-9 * s)
    np.testing.assert_allclose(R2, R, rtol=0, atol=TOL.f64)
    np.testing.assert_allclose(t2, t, rtol=0, atol=1e-8)
    assert np.linalg.det(R2) > 0


def test_umeyama_matches_trimesh_procrustes_weighted():
    """Same rotation as trimesh; trimesh's scale is the spread ratio, ours the least-squares
    optimum, so ours has the lower weighted cost (and both agree without noise)."""
    src, dst, *_ = _pair(1, noise=2.0)
    w = np.random.default_rng(1).uniform(0.2, 1.0, len(src))
    s2, R2, t2 = umeyama(src, dst, w)
    M, _, cost_tm = trimesh.registration.procrustes(src, dst, weights=w, reflection=False, scale=True)
    s_tm = np.cbrt(np.linalg.det(M[:3, :3]))
    np.testing.assert_allclose(R2, M[:3, :3] / s_tm, rtol=0, atol=1e-10)
    ours = (w / w.sum()) @ ((s2 * src @ R2.T + t2 - dst) ** 2).sum(1)
    assert ours <= cost_tm
    src, dst, s, *_ = _pair(1)
    M, _, _ = trimesh.registration.procrustes(src, dst, weights=w, reflection=False, scale=True)
    s2, R2, t2 = umeyama(src, dst, w)
    np.testing.assert_allclose(s2 * R2, M[:3, :3], rtol=0, atol=1e-9 * s)
    np.testing.assert_allclose(t2, M[:3, 3], rtol=0, atol=1e-8)


def test_umeyama_fixed_scale_keeps_scale_and_rotation():
    src, dst, s, R, t = _pair(2)
    s2, R2, t2 = umeyama(src, dst, scale=s)
    assert s2 == s
    np.testing.assert_allclose(R2, R, rtol=0, atol=TOL.f64)
    np.testing.assert_allclose(t2, t, rtol=0, atol=1e-8)


def test_umeyama_refuses_reflection():
    src, dst, *_ = _pair(3)
    _, R2, _ = umeyama(src, dst * np.array([-1.0, 1.0, 1.0]))
    assert np.linalg.det(R2) > 0


def test_trimming_rejects_a_third_of_gross_outliers():
    src, dst, s, R, t = _pair(4, noise=1.0)
    rng = np.random.default_rng(4)
    bad = rng.choice(len(src), size=len(src) // 3, replace=False)
    moved = dst.copy()
    dirs = rng.normal(size=(len(bad), 3))
    moved[bad] += 40.0 * dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    sim = robust_similarity(src, moved)
    assert not sim.inliers[bad].any()
    assert sim.inliers.sum() >= len(src) - len(bad) - 2
    np.testing.assert_allclose(sim.s, s, rtol=0, atol=0.01 * s)
    angle = np.degrees(Rotation.from_matrix(sim.R @ R.T).magnitude())
    assert angle < 1.0
    plain = umeyama(src, moved)
    assert abs(plain[0] - s) > abs(sim.s - s)
