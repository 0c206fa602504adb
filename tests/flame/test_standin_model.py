"""The seeded FLAME-format stand-in: shapes, rig invariants, bases, landmarks, masks."""

import time

import numpy as np
import pytest
import torch
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from trimesh.grouping import group_rows

from headprep.flame.model import FLAME_PARENTS, FlameParams
from headprep.flame.standin import make_standin, standin_uv
from headprep.tolerances import TOL

MASKS = (
    "face",
    "scalp",
    "left_eyeball",
    "right_eyeball",
    "boundary",
    "neck",
    "lips",
    "nose",
    "forehead",
    "eye_region",
    "left_ear",
    "right_ear",
)
ROW_SUM_TOL = 1e-12  # rows of weights / J_regressor sum to one


@pytest.fixture(scope="module")
def model():
    return make_standin(0)


def _pose(model, **kw):
    layer = model.layer()
    p = FlameParams.zeros(1)
    for k, v in kw.items():
        getattr(p, k)[0] = torch.as_tensor(v, dtype=torch.float64)
    with torch.no_grad():
        out = layer(p)
    return {k: v[0].numpy() for k, v in out.items()}


def _skin_mesh(model):
    eyes = model.region_vertices("left_eyeball", "right_eyeball")
    keep = ~np.isin(model.faces, eyes).any(axis=1)
    return trimesh.Trimesh(model.v_template, model.faces[keep], process=False)


def _boundary_loops(mesh):
    edges = mesh.edges_sorted[group_rows(mesh.edges_sorted, require_count=1)]
    nodes, local = np.unique(edges, return_inverse=True)
    local = local.reshape(-1, 2)
    graph = coo_matrix((np.ones(len(local)), (local[:, 0], local[:, 1])), shape=(len(nodes), len(nodes)))
    _, label = connected_components(graph, directed=False)
    return [nodes[label == k] for k in range(label.max() + 1)]


def test_shapes_and_types(model):
    V = model.n_vertices
    assert 3000 <= V <= 6000
    assert model.shapedirs.shape == (V, 3, 300)
    assert model.exprdirs.shape == (V, 3, 100)
    assert model.posedirs.shape == (V, 3, 36)
    assert model.J_regressor.shape == (5, V) and model.weights.shape == (V, 5)
    assert model.faces.dtype == np.int64 and model.faces.min() == 0 and model.faces.max() == V - 1
    np.testing.assert_array_equal(model.parents, FLAME_PARENTS)
    assert model.lmk_faces.shape == (68,) and model.lmk_bary.shape == (68, 3)
    assert model.name == "standin-seed0"
    for name in MASKS:
        ids = model.masks[name]
        assert ids.dtype == np.int64 and len(ids) > 0 and ids.max() < V, name


def test_template_is_flame_sized(model):
    lo, hi = model.v_template.min(0), model.v_template.max(0)
    np.testing.assert_allclose(lo, [-0.1, -0.19, -0.15], rtol=0, atol=0.02)
    np.testing.assert_allclose(hi, [0.1, 0.13, 0.08], rtol=0, atol=0.02)


def test_weights_and_regressor_rows_sum_to_one(model):
    for a in (model.weights, model.J_regressor):
        assert a.min() >= 0.0
        np.testing.assert_allclose(a.sum(axis=1), 1.0, rtol=0, atol=ROW_SUM_TOL)


def test_joints_at_anatomical_places(model):
    J = model.J_regressor @ model.v_template * 1000.0  # mm
    eyes = [model.v_template[model.masks[n]].mean(0) * 1000.0 for n in ("left_eyeball", "right_eyeball")]
    np.testing.assert_allclose(J[3], eyes[0], rtol=0, atol=TOL.f64 * 1e3)
    np.testing.assert_allclose(J[4], eyes[1], rtol=0, atol=TOL.f64 * 1e3)
    assert J[3, 0] > 0 > J[4, 0]  # left eye at +x
    lmk = _pose(model)["landmarks"] * 1000.0
    neck_cut_y = model.v_template[model.masks["boundary"], 1].mean() * 1000.0
    assert neck_cut_y < J[0, 1] < J[1, 1] < J[2, 1]  # root in the neck, below the neck joint
    ears = [model.v_template[model.masks[n]].mean(0) * 1000.0 for n in ("left_ear", "right_ear")]
    assert J[2, 1] < min(e[1] for e in ears)  # jaw joint below the ears ...
    assert J[2, 2] < lmk[62, 2] - 30.0  # ... and well behind the mouth
    np.testing.assert_allclose(J[:3, 0], 0.0, rtol=0, atol=1e-6)


def test_jaw_rotation_opens_the_mouth(model):
    rest = _pose(model)["landmarks"] * 1000.0
    opened = _pose(model, jaw_pose=[0.3, 0.0, 0.0])["landmarks"] * 1000.0
    gap_rest = np.linalg.norm(rest[62] - rest[66])
    gap_open = np.linalg.norm(opened[62] - opened[66])
    assert gap_open - gap_rest > 5.0
    assert opened[66, 1] < rest[66, 1] - 5.0  # the lower lip goes down
    np.testing.assert_allclose(opened[27:36], rest[27:36], rtol=0, atol=1e-9)  # the nose stays


def test_eyeballs_rigid_under_jaw_identity_and_expression(model):
    eyes = model.region_vertices("left_eyeball", "right_eyeball")
    rest = _pose(model)["vertices"][eyes]
    jaw = _pose(model, jaw_pose=[0.3, 0.05, 0.0])["vertices"][eyes]
    np.testing.assert_allclose(jaw, rest, rtol=0, atol=TOL.f64)
    np.testing.assert_allclose(model.exprdirs[eyes], 0.0, rtol=0, atol=0.0)
    np.testing.assert_allclose(model.posedirs[eyes], 0.0, rtol=0, atol=0.0)
    rng = np.random.default_rng(1)
    betas = rng.standard_normal(100) * 2.0
    shaped = model.v_template + np.einsum("vdk,k->vd", model.shapedirs[:, :, :100], betas)
    for name in ("left_eyeball", "right_eyeball"):
        ids = model.masks[name]
        d0 = np.linalg.norm(model.v_template[ids, None] - model.v_template[None, ids], axis=2)
        d1 = np.linalg.norm(shaped[ids, None] - shaped[None, ids], axis=2)
        np.testing.assert_allclose(d1, d0, rtol=0, atol=TOL.f64)


def test_eyeballs_are_separate_components(model):
    mesh = trimesh.Trimesh(model.v_template, model.faces, process=False)
    comps = trimesh.graph.connected_components(mesh.edges, nodes=np.arange(model.n_vertices))
    as_sets = sorted((np.sort(c) for c in comps), key=len)
    assert len(as_sets) == 3
    np.testing.assert_array_equal(as_sets[0], np.sort(model.masks["left_eyeball"]))
    np.testing.assert_array_equal(as_sets[1], np.sort(model.masks["right_eyeball"]))


def test_skin_has_a_mouth_opening_and_an_open_neck_cut(model):
    skin = _skin_mesh(model)
    assert skin.is_winding_consistent
    loops = sorted(_boundary_loops(skin), key=len)
    assert len(loops) == 2
    mouth, neck = loops
    assert np.isin(mouth, model.masks["lips"]).all()
    assert np.isin(neck, model.masks["boundary"]).all()
    assert model.v_template[neck, 1].max() < model.v_template[model.masks["face"], 1].min()


def test_landmarks_at_anatomical_places(model):
    L = _pose(model)["landmarks"] * 1000.0
    assert L[36, 0] < 0 < L[45, 0]  # right eye (subject's right) at -x
    assert L[0, 0] < L[8, 0] < L[16, 0]  # the jaw line runs from the right ear to the left
    assert np.argmax(L[:, 2]) == 30  # nose tip the most forward
    assert np.argmin(L[:, 1]) == 8  # chin the lowest
    assert 80.0 < np.linalg.norm(L[36] - L[45]) < 100.0
    assert L[17:27, 1].min() > L[36:48, 1].max()  # brows above the eyes
    assert L[48:68, 1].max() < L[31:36, 1].min()  # mouth below the nose base
    # On the skin, not on the eyeballs.
    eyes = model.region_vertices("left_eyeball", "right_eyeball")
    assert not np.isin(model.faces[model.lmk_faces], eyes).any()
    np.testing.assert_allclose(model.lmk_bary.sum(axis=1), 1.0, rtol=0, atol=TOL.f64)
    assert model.lmk_bary.min() >= 0.0


def test_identity_basis_has_decaying_smooth_components(model):
    S = model.shapedirs * 1000.0  # mm per unit coefficient
    norms = np.linalg.norm(S, axis=(0, 1))
    assert (norms[:100] > 0).all() and (np.diff(norms) <= 0).all()
    assert norms[0] > 10 * norms[99] > 0
    peak = np.linalg.norm(S[:, :, 0], axis=1).max()
    assert 2.0 < peak < 15.0  # a few mm per standard deviation
    # Orthogonal (PCA) components.
    G = np.einsum("vdk,vdl->kl", S[:, :, :20], S[:, :, :20])
    np.testing.assert_allclose(G - np.diag(np.diag(G)), 0.0, rtol=0, atol=1e-6 * G[0, 0])
    # Smooth: displacement differences along edges are small relative to edge length.
    mesh = trimesh.Trimesh(model.v_template, model.faces, process=False)
    e = mesh.edges_unique
    length = np.linalg.norm(model.v_template[e[:, 0]] - model.v_template[e[:, 1]], axis=1) * 1000.0
    for k in (0, 5, 50):
        strain = np.linalg.norm(S[e[:, 0], :, k] - S[e[:, 1], :, k], axis=1) / length
        assert strain.max() < 0.15, k


def test_expression_basis_is_localised_and_decaying(model):
    E = model.exprdirs * 1000.0
    norms = np.linalg.norm(E, axis=(0, 1))
    assert (norms > 0).all() and (np.diff(norms) < 0).all()
    peaks = np.linalg.norm(E, axis=1).max(axis=0)
    assert (peaks[:50] > 0.5).all()
    face = np.zeros(model.n_vertices, dtype=bool)
    face[model.region_vertices("face", "lips", "eye_region", "nose", "forehead")] = True
    share = (E[face] ** 2).sum(axis=(0, 1)) / norms**2
    assert share[:50].min() > 0.9
    # Upper and lower lips move differently (the lips are separate rows).
    assert np.abs(E[model.faces[model.lmk_faces[62]]] - E[model.faces[model.lmk_faces[66]]]).max() > 0.5


def test_pose_correctives_small(model):
    assert 0.0 < np.abs(model.posedirs).max() < 0.005


def test_same_seed_identical_other_seed_different():
    a, b, c = make_standin(3), make_standin(3), make_standin(4)
    for name in ("v_template", "shapedirs", "exprdirs", "posedirs", "J_regressor", "weights", "lmk_bary"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.content_hash() == b.content_hash() != c.content_hash()
    for name in ("shapedirs", "exprdirs", "posedirs"):
        assert np.abs(getattr(a, name) - getattr(c, name)).max() > 1e-4, name
    np.testing.assert_array_equal(a.v_template, c.v_template)  # the template is seed-free
    a.shapedirs[0, 0, 0] += 1.0  # callers get copies
    np.testing.assert_array_equal(make_standin(3).shapedirs, b.shapedirs)


def test_fast_and_memoised():
    t0 = time.perf_counter()
    make_standin(123)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    make_standin(123)
    again = time.perf_counter() - t0
    assert first < 3.0  # < 2 s on an idle core; headroom for a shared machine
    assert again < 0.5


def test_uv_frontal_cylindrical(model):
    uv = standin_uv(model)
    assert uv.shape == (model.n_vertices, 2) and uv.min() >= 0.0 and uv.max() <= 1.0
    lmk_uv = np.einsum("lk,lkd->ld", model.lmk_bary, uv[model.faces[model.lmk_faces]])
    np.testing.assert_allclose(lmk_uv[[8, 27, 30, 33, 51, 57, 62, 66], 0], 0.5, rtol=0, atol=1e-9)
    assert lmk_uv[36, 0] < lmk_uv[39, 0] < 0.5 < lmk_uv[42, 0] < lmk_uv[45, 0]
    assert lmk_uv[8, 1] < lmk_uv[57, 1] < lmk_uv[33, 1] < lmk_uv[27, 1]  # v up
