"""skin-targets: exact nearest points (vs brute force), gathered FLAME attributes, the stage."""

from dataclasses import fields

import numpy as np
import pytest

from headprep.errors import StageError
from headprep.geometry.closest import closest_points, triangle_barycentrics
from headprep.geometry.frames import apply
from headprep.stages import skin_targets as skin
from headprep.tolerances import STORE

GATHER_TOL = 1e-6


def closest_on_triangles(p, a, b, c):
    """Brute-force closest point of p (3,) on each triangle (a, b, c) (T, 3) (Ericson 5.1.5)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(1), (ac * ap).sum(1)
    bp = p - b
    d3, d4 = (ab * bp).sum(1), (ac * bp).sum(1)
    cp = p - c
    d5, d6 = (ab * cp).sum(1), (ac * cp).sum(1)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    denom = va + vb + vc
    v = vb / np.where(denom == 0, 1.0, denom)
    w = vc / np.where(denom == 0, 1.0, denom)
    out = a + ab * v[:, None] + ac * w[:, None]  # interior
    safe = lambda x: np.where(x == 0, 1.0, x)  # noqa: E731
    # Ericson tests the regions in order 1..6 and returns at the first match; np.where makes
    # later entries win, so they are listed from 6 down to 1.
    regions = [
        (
            (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0),  # 6: edge bc
            b + (c - b) * ((d4 - d3) / safe((d4 - d3) + (d5 - d6)))[:, None],
        ),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + ac * (d2 / safe(d2 - d6))[:, None]),  # 5: edge ac
        ((d6 >= 0) & (d5 <= d6), c),  # 4: vertex c
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + ab * (d1 / safe(d1 - d3))[:, None]),  # 3: edge ab
        ((d3 >= 0) & (d4 <= d3), b),  # 2: vertex b
        ((d1 <= 0) & (d2 <= 0), a),  # 1: vertex a
    ]
    for cond, q in regions:
        out = np.where(cond[:, None], q, out)
    return out


def brute_force(points, V, F):
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    dist, near = np.zeros(len(points)), np.zeros((len(points), 3))
    for i, p in enumerate(points):
        q = closest_on_triangles(p, a, b, c)
        d = np.linalg.norm(q - p, axis=1)
        j = int(np.argmin(d))
        dist[i], near[i] = d[j], q[j]
    return dist, near


@pytest.fixture(scope="module")
def posed_train(case, small_sample, toy_flame):
    return apply(small_sample.T_flame_to_train, case.fit.vertices), np.asarray(toy_flame.faces)


def test_skin_closest_points_match_brute_force(posed_train):
    V, F = posed_train
    rng = np.random.default_rng(0)
    pts = np.concatenate(
        [V[rng.integers(0, len(V), 500)] + 0.03 * rng.standard_normal((500, 3)), rng.uniform(-1, 1, (500, 3))]
    )
    res = closest_points(pts, V, F)
    d_bf, q_bf = brute_force(pts, V, F)
    print(f"1k points vs brute force: max |d - d_bf| = {np.abs(res.dist - d_bf).max():.2e}")
    np.testing.assert_allclose(res.dist, d_bf, rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.points, q_bf, rtol=0, atol=1e-7)
    # the barycentrics reconstruct the closest point on the reported face
    recon = np.einsum("nk,nkd->nd", res.bary, V[F[res.face_id]])
    np.testing.assert_allclose(recon, q_bf, rtol=0, atol=1e-7)
    assert res.bary.min() >= 0 and np.abs(res.bary.sum(1) - 1).max() < 1e-12


def test_skin_triangle_barycentrics_handle_degenerate_faces():
    a = np.array([[0.0, 0, 0], [0, 0, 0]])
    b = np.array([[1.0, 0, 0], [0, 0, 0]])
    c = np.array([[0.0, 1, 0], [0, 0, 0]])  # second triangle collapsed to a point
    p = np.array([[0.25, 0.5, 0.0], [0.0, 0.0, 0.0]])
    bary = triangle_barycentrics(p, a, b, c)
    np.testing.assert_allclose(bary, [[0.25, 0.25, 0.5], [1.0, 0, 0]], rtol=0, atol=1e-12)


def test_skin_gather_on_the_flame_surface_equals_barycentric_interpolation(posed_train, toy_flame):
    V, F = posed_train
    rng = np.random.default_rng(1)
    fid = rng.integers(0, len(F), 2000)
    bary = 0.05 + 0.85 * rng.dirichlet(np.ones(3), 2000)  # away from edges: the face is unique
    bary /= bary.sum(1, keepdims=True)
    pts = np.einsum("nk,nkd->nd", bary, V[F[fid]])
    res = closest_points(pts, V, F)
    assert np.array_equal(res.face_id, fid) and res.dist.max() < 1e-12
    tg = skin.PointTargets(
        res.face_id.astype(np.int32), res.bary.astype(np.float32), res.dist.astype(np.float32)
    )
    got = skin.gather(tg, toy_flame, dtype=np.float64)
    tri = F[fid]
    expect_w = np.einsum("nk,nkj->nj", bary, toy_flame.weights[tri])
    expect_p = 6 * np.einsum("nk,nkdq->nqd", bary, toy_flame.posedirs[tri])
    expect_e = 6 * np.einsum("nk,nkdq->nqd", bary, toy_flame.exprdirs[tri][..., :50])
    assert got["weights"].shape == (2000, 5) and got["posedirs"].shape == (2000, 36, 3)
    assert got["exprdirs"].shape == (2000, 50, 3)
    for key, exp in (("weights", expect_w), ("posedirs", expect_p), ("exprdirs", expect_e)):
        print(f"gather {key}: max error {np.abs(got[key] - exp).max():.2e}")
        np.testing.assert_allclose(got[key], exp, rtol=0, atol=GATHER_TOL)


@pytest.fixture(scope="module")
def targets(case, small_sample, toy_flame):
    return skin.run(
        skin.Config(),
        {"sample": small_sample, "fit-flame": case.fit},
        case.scan,
        rng=np.random.default_rng(0),
        flame=toy_flame,
    )


def test_skin_stage_weights_sum_to_one_and_are_non_negative(targets, small_sample, toy_flame, posed_train):
    assert len(targets.occ_face_ids) == len(small_sample.occ_points)
    assert len(targets.surf_face_ids) == len(small_sample.surf_points)
    for points in ("occupancy", "surface"):
        g = skin.gather(targets, toy_flame, points=points)
        assert g["weights"].dtype == np.float32 and g["weights"].min() >= 0
        np.testing.assert_allclose(g["weights"].sum(1), 1.0, rtol=0, atol=GATHER_TOL)
    # stored distances are the distances to the stored points
    V, F = posed_train
    q = np.einsum("nk,nkd->nd", targets.occ_bary.astype(np.float64), V[F[targets.occ_face_ids]])
    d = np.linalg.norm(q - small_sample.occ_points.astype(np.float64), axis=1)
    np.testing.assert_allclose(targets.occ_dist, d, rtol=0, atol=1e-5)


def test_skin_gather_subset_and_topology_check(targets, toy_flame):
    idx = np.array([5, 0, 17, 17, 999])
    full, part = skin.gather(targets, toy_flame), skin.gather(targets, toy_flame, idx)
    for k in full:
        assert np.array_equal(full[k][idx], part[k])
    other = type(toy_flame)(**{**toy_flame.__dict__, "faces": toy_flame.faces[:, [0, 2, 1]], "name": "other"})
    with pytest.raises(StageError) as e:
        skin.gather(targets, other)
    assert e.value.code == "E672"


def test_skin_stage_round_trip_and_determinism(targets, case, small_sample, toy_flame, tmp_path):
    (tmp_path / "a").mkdir()
    targets.save(tmp_path / "a")
    loaded = skin.Output.load(tmp_path / "a")
    for f in fields(targets):
        x, y = getattr(targets, f.name), getattr(loaded, f.name)
        if f.name.endswith("_bary"):  # on a 1/65535 grid (module docstring, "Storage")
            assert x.dtype == y.dtype and np.abs(x.astype(np.float64) - y).max() <= STORE.bary_abs
            assert y.min() >= 0 and np.abs(y.astype(np.float64).sum(1) - 1).max() < 1e-6
        elif f.name.endswith("_dist"):  # float16
            assert x.dtype == y.dtype
            np.testing.assert_allclose(y, x, rtol=STORE.dist_rel, atol=STORE.dist_abs)
        elif isinstance(x, np.ndarray):
            assert np.array_equal(x, y) and x.dtype == y.dtype, f.name
        else:
            assert x == y, f.name
    again = skin.run(
        skin.Config(),
        {"sample": small_sample, "fit-flame": case.fit},
        case.scan,
        rng=np.random.default_rng(9),
        flame=toy_flame,
    )
    (tmp_path / "b").mkdir()
    again.save(tmp_path / "b")
    assert (tmp_path / "a" / "artifact.npz").read_bytes() == (tmp_path / "b" / "artifact.npz").read_bytes()
    with pytest.raises(StageError) as e:
        skin.run(
            skin.Config(),
            {"sample": small_sample, "fit-flame": case.fit},
            case.scan,
            rng=np.random.default_rng(0),
            flame=None,
        )
    assert e.value.code == "E671"
