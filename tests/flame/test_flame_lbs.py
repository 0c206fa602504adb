"""headprep's pure-torch LBS / FlameLayer against smplx and against analytic identities."""

import importlib.util

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from headprep.flame.lbs import batch_rodrigues, lbs
from headprep.flame.model import FlameParams
from headprep.tolerances import TOL

smplx_lbs = pytest.importorskip("smplx.lbs")
STANDIN_MISSING = importlib.util.find_spec("headprep.flame.standin") is None


def random_params(seed: int, batch: int = 3, sigma: float = 0.3) -> FlameParams:
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g, dtype=torch.float64)  # noqa: E731
    return FlameParams(
        betas=r(batch, 100),
        expression=r(batch, 50),
        global_orient=sigma * r(batch, 3),
        neck_pose=sigma * r(batch, 3),
        jaw_pose=sigma * r(batch, 3),
        leye_pose=sigma * r(batch, 3),
        reye_pose=sigma * r(batch, 3),
        transl=0.05 * r(batch, 3),
    )


def smplx_forward(model, p: FlameParams, n_shape: int = 100, n_expr: int = 50):
    """smplx.lbs.lbs on the same arrays (identity columns, then expression columns) + transl."""
    t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float64)  # noqa: E731
    dirs = np.concatenate([model.shapedirs[..., :n_shape], model.exprdirs[..., :n_expr]], axis=2)
    V = model.n_vertices
    coeffs = torch.cat([p.betas, p.expression], dim=1)
    verts, joints = smplx_lbs.lbs(
        coeffs,
        p.full_pose,
        t(model.v_template),
        t(dirs),
        t(model.posedirs.reshape(V * 3, 36).T),
        t(model.J_regressor),
        torch.as_tensor(model.parents, dtype=torch.long),
        t(model.weights),
    )
    verts, joints = verts + p.transl[:, None], joints + p.transl[:, None]
    B = verts.shape[0]
    lmks = smplx_lbs.vertices2landmarks(
        verts,
        torch.as_tensor(model.faces, dtype=torch.long),
        torch.as_tensor(model.lmk_faces, dtype=torch.long)[None].repeat(B, 1),
        t(model.lmk_bary)[None].repeat(B, 1, 1),
    )
    return verts, joints, lmks


@pytest.fixture(scope="module")
def flame(make_random_flame):
    return make_random_flame(seed=0)


def test_lbs_function_matches_smplx_all_400_blendshapes(flame):
    # FLAME-shaped: V = 5023, 400 blendshapes, parents [-1, 0, 1, 1, 1], float64, pose sigma 0.3.
    g = torch.Generator().manual_seed(1)
    coeffs = torch.randn(4, 400, generator=g, dtype=torch.float64)
    pose = 0.3 * torch.randn(4, 15, generator=g, dtype=torch.float64)
    t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float64)  # noqa: E731
    dirs = t(np.concatenate([flame.shapedirs, flame.exprdirs], axis=2))
    posedirs = t(flame.posedirs.reshape(-1, 36).T)
    parents = torch.as_tensor(flame.parents, dtype=torch.long)
    args = (t(flame.v_template), dirs, posedirs, t(flame.J_regressor), parents, t(flame.weights))
    v_ours, j_ours, _ = lbs(coeffs, pose, *args)
    v_ref, j_ref = smplx_lbs.lbs(coeffs, pose, *args)
    np.testing.assert_allclose(v_ours.numpy(), v_ref.numpy(), rtol=0, atol=TOL.lbs64)
    np.testing.assert_allclose(j_ours.numpy(), j_ref.numpy(), rtol=0, atol=TOL.lbs64)


def _check_layer_against_smplx(model):
    p = random_params(seed=2)
    out = model.layer()(p)
    v_ref, j_ref, l_ref = smplx_forward(model, p)
    np.testing.assert_allclose(out["vertices"].numpy(), v_ref.numpy(), rtol=0, atol=TOL.lbs64)
    np.testing.assert_allclose(out["joints"].numpy(), j_ref.numpy(), rtol=0, atol=TOL.lbs64)
    np.testing.assert_allclose(out["landmarks"].numpy(), l_ref.numpy(), rtol=0, atol=TOL.lbs64)


def test_flame_layer_matches_smplx(flame):
    _check_layer_against_smplx(flame)


@pytest.mark.skipif(
    STANDIN_MISSING, reason="headprep/flame/standin.py (the stand-in helper's module) does not exist yet"
)
def test_flame_layer_matches_smplx_on_standin():
    from headprep.flame.standin import make_standin

    _check_layer_against_smplx(make_standin(0))


def test_float32_layer_close_to_float64(flame):
    p = random_params(seed=3)
    v64 = flame.layer()(p)["vertices"]
    p32 = FlameParams(**{k: v.float() for k, v in vars(p).items()})
    v32 = flame.layer(dtype=torch.float32)(p32)["vertices"]
    assert v32.dtype == torch.float32
    np.testing.assert_allclose(v32.double().numpy(), v64.numpy(), rtol=0, atol=TOL.f32)


def test_zero_pose_gives_shaped_template(flame):
    p = random_params(seed=4)
    for name in ("global_orient", "neck_pose", "jaw_pose", "leye_pose", "reye_pose", "transl"):
        getattr(p, name).zero_()
    out = flame.layer()(p)
    b, e = p.betas.numpy(), p.expression.numpy()
    shaped = (
        flame.v_template[None]
        + np.einsum("bk,vdk->bvd", b, flame.shapedirs[..., :100])
        + np.einsum("bk,vdk->bvd", e, flame.exprdirs[..., :50])
    )
    np.testing.assert_allclose(out["vertices"].numpy(), shaped, rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        out["joints"].numpy(), np.einsum("jv,bvd->bjd", flame.J_regressor, shaped), rtol=0, atol=1e-12
    )
    np.testing.assert_allclose(
        flame.layer().rest_joints(p.betas, p.expression).numpy(), out["joints"].numpy(), rtol=0, atol=1e-12
    )
    zero = flame.layer()(FlameParams.zeros(batch=1))
    np.testing.assert_allclose(zero["vertices"][0].numpy(), flame.v_template, rtol=0, atol=1e-12)


def test_global_rotation_about_root_commutes_with_skinning(flame):
    layer = flame.layer()
    p = random_params(seed=5)
    out = layer(p)
    g = torch.Generator().manual_seed(6)
    c = 0.7 * torch.randn(p.betas.shape[0], 3, generator=g, dtype=torch.float64)
    R_c = batch_rodrigues(c)
    composed = Rotation.from_matrix((R_c @ batch_rodrigues(p.global_orient)).numpy()).as_rotvec()
    p2 = FlameParams(**{**vars(p), "global_orient": torch.as_tensor(composed)})
    out2 = layer(p2)
    J0 = layer.rest_joints(p.betas, p.expression)[:, :1] + p.transl[:, None]  # posed root = rest root
    for key in ("vertices", "joints", "landmarks"):
        rotated = torch.einsum("bij,bvj->bvi", R_c, out[key] - J0) + J0
        np.testing.assert_allclose(out2[key].numpy(), rotated.numpy(), rtol=0, atol=TOL.lbs64)


def test_translation_is_a_pure_shift(flame):
    layer = flame.layer()
    p = random_params(seed=7)
    p0 = FlameParams(**{**vars(p), "transl": torch.zeros_like(p.transl)})
    out, out0 = layer(p), layer(p0)
    for key in ("vertices", "joints", "landmarks"):
        np.testing.assert_allclose(
            (out[key] - out0[key]).numpy(), p.transl[:, None].expand_as(out[key]).numpy(), rtol=0, atol=1e-12
        )


def test_landmarks_are_barycentric_interpolation(flame):
    out = flame.layer()(random_params(seed=8))
    v = out["vertices"].numpy()
    corners = v[:, flame.faces[flame.lmk_faces]]  # (B, 68, 3 corners, 3)
    expected = np.einsum("blkd,lk->bld", corners, flame.lmk_bary)
    np.testing.assert_allclose(out["landmarks"].numpy(), expected, rtol=0, atol=1e-12)
