"""Precomputed 2D-3D correspondences: every stored canonical point skins forward onto its
pixel's ray, at the depth of the first hit; the cache is keyed by the stage-1 weights and
the scan's data and reused.

Tolerances: Broyden stops at |forward(x) - x_d| < cvg_tol = 1e-5 (training units) and the
hit point is exact on the float64 posed mesh, so the skinned points lie within RAY_ATOL of
the pixel ray (x, y) and of the hit depth (z); float32 networks add ~1e-6.
"""

import numpy as np
import torch

from headprep.flame.model import FlameParams
from headprep.geometry.raycast import MeshRaycaster
from headprep.imaging.ortho import pixel_centres, yaw_rotation
from headprep.model.canonical_mesh import extract_canonical
from headprep.model.ganhead_full import coarse_state_hash, with_orient
from headprep.train.precompute import (
    cached_correspondences,
    compute_correspondences,
    precompute_key,
    skin_vertices,
)
from headprep.train.synthetic import synthetic_color

RAY_ATOL = 1e-4
# median |colour - view RGB| at the model's surface point: the 50-step model's surface lies
# within ~0.03 units of the scan and the colour field changes by <= 1.5 per unit, plus the
# 1/255 quantisation
COLOR_ATOL = 0.05
MIN_VALID = 0.95  # share of hit pixels whose root converged on the rendered branch


def test_correspondences_land_on_their_pixel_rays(lm1, trained):
    model = lm1.model.coarse
    cfg = trained.cfg2.stage2.precompute
    scan = trained.data2.scan(1)
    corr = compute_correspondences(model, 1, scan, cfg)
    assert len(corr.pixel_index) >= MIN_VALID * corr.n_hit > 0
    S = corr.size
    xs, ys = pixel_centres(S, corr.extent)
    p = FlameParams.from_numpy({k: np.asarray(v)[None] for k, v in scan.flame.items()}, dtype=torch.float32)
    mesh = extract_canonical(model, model.z_shape.weight[1:2], p.betas, cfg.mesh)
    overlap = []
    for k in range(corr.n_views):
        pix, pts = corr.view(k)
        cond = model.flame6.skin_cond(
            with_orient(p, torch.tensor(np.array(scan.view_global_orient[k]))[None])
        )
        with torch.no_grad():
            posed = skin_vertices(model.deformer, torch.as_tensor(pts), cond, 4096).double().numpy()
        rows, cols = pix // S, pix % S
        np.testing.assert_allclose(posed[:, 0], xs[cols], rtol=0, atol=RAY_ATOL)
        np.testing.assert_allclose(posed[:, 1], ys[rows], rtol=0, atol=RAY_ATOL)
        # depth: the first hit of the same ray on the skinned canonical mesh
        with torch.no_grad():
            mv = skin_vertices(
                model.deformer, torch.as_tensor(mesh.vertices, dtype=torch.float32), cond, 4096
            )
        mv = mv.double().numpy()
        z0 = mv[:, 2].max() + 1.0
        origins = np.stack([xs[cols], ys[rows], np.full(len(pix), z0)], 1)
        hits = MeshRaycaster(mv, mesh.faces).cast(origins, np.broadcast_to([0.0, 0.0, -1.0], origins.shape))
        assert hits.hit.all()
        np.testing.assert_allclose(posed[:, 2], hits.points[:, 2], rtol=0, atol=RAY_ATOL)
        dense_pts, mask = corr.dense(k)
        assert mask.sum() == len(pix) and np.array_equal(dense_pts[mask], pts)
        overlap.append((mask & scan.view_mask[k]).sum() / (mask | scan.view_mask[k]).sum())
    print(f"{len(corr.pixel_index)} / {corr.n_hit} hits valid; silhouette IoU {np.round(overlap, 3)}")
    assert min(overlap) > 0.5  # the stage-1 model roughly covers the scan in every view


def test_cache_is_reused_and_keyed_by_model_and_data(lm1, trained, tmp_path):
    model = lm1.model.coarse
    cfg = trained.cfg2.stage2.precompute
    scan = trained.data2.scan(0)
    h = coarse_state_hash(model)
    # the stage-2 run wrote scan 0's entry under the stage-1 run folder with the same key
    key = precompute_key(h, scan, cfg)
    shared = trained.run1 / "precompute" / scan.scan_id / key[:16] / "meta.json"
    assert shared.is_file()
    a = cached_correspondences(model, 0, scan, cfg, tmp_path, h)
    meta = tmp_path / scan.scan_id / key[:16] / "meta.json"
    stamp = meta.stat().st_mtime_ns
    b = cached_correspondences(model, 0, scan, cfg, tmp_path, h, compute=False)
    assert b is not None and meta.stat().st_mtime_ns == stamp
    assert np.array_equal(a.pixel_index, b.pixel_index) and np.array_equal(a.canonical, b.canonical)
    # other weights, other views or other settings: other keys
    sd = {k: v.clone() for k, v in model.state_dict().items()}
    sd["occupancy.mlp.layers.0.bias"] += 1e-3
    other = type(model)(model.cfg, trained.flame, model.z_shape.num_embeddings)
    other.load_state_dict(sd)
    assert coarse_state_hash(other) != h
    assert precompute_key(coarse_state_hash(other), scan, cfg) != key
    assert precompute_key(h, trained.data2.scan(1), cfg) != key
    assert precompute_key(h, scan, cfg.model_copy(update={"max_jump": 0.1})) != key
    assert precompute_key(h, scan, cfg.model_copy(update={"chunk": 7})) == key  # not semantic
    # a corrupt entry is recomputed, not trusted
    (meta.parent / "correspondences.npz").write_bytes(b"junk")
    c = cached_correspondences(model, 0, scan, cfg, tmp_path, h)
    assert np.array_equal(c.pixel_index, a.pixel_index)


def test_sample_stage_views_match_the_precompute_camera(lm1, trained, sample_cache):
    """The real sample stage's views (yaw 0, 120, 240 degrees about the fitted root joint)
    and the precompute's skinned, ray-cast model agree: training scan 0's model covers the
    scan's silhouettes, its normals match the views' normal maps, and the scan colour at
    each pixel's point turned back into the scan frame matches the view's RGB. The colour
    field is not symmetric, so a wrong yaw sign or a mirror fails the colour check (the
    blob-like head's silhouettes and normal maps would hardly notice)."""
    from headprep.stages import fit_flame, sample
    from headprep.train.data_sources import scan_from_outputs

    sid = "unseen01"
    s_out = sample.Output.load(sample_cache.latest("sample", sid).path)
    f_out = fit_flame.Output.load(sample_cache.latest("fit-flame", sid).path)
    scan = scan_from_outputs(sid, s_out, f_out, None, trained.flame, "k", with_views=True)
    assert scan.has_views and scan.view_rgb.shape == (3, 48, 48, 3)
    model = lm1.model.coarse
    corr = compute_correspondences(model, 0, scan, trained.cfg2.stage2.precompute)
    p = FlameParams.from_numpy({k: np.array(v)[None] for k, v in scan.flame.items()}, dtype=torch.float32)
    ious, cosines, color_err = [], [], []
    for k in range(3):
        mask = corr.dense(k)[1]
        ious.append((mask & scan.view_mask[k]).sum() / (mask | scan.view_mask[k]).sum())
        pix, pts = corr.view(k)
        keep = scan.view_mask[k].reshape(-1)[pix]
        cond = model.flame6.skin_cond(
            with_orient(p, torch.tensor(np.array(scan.view_global_orient[k]))[None])
        )
        x_c = torch.as_tensor(pts[keep])
        with torch.no_grad():  # the model's geometric normal: skinned gradient direction of G
            x_c.requires_grad_(True)
            with torch.enable_grad():
                x_n = model.deformer.shape_removal(x_c[None], p.betas[:, None])
                g = torch.autograd.grad(
                    model.neutral_logits(x_n, model.occupancy.volume(model.z_shape.weight[:1]))[0].sum(), x_c
                )[0]
            bidx = torch.zeros(len(x_c), dtype=torch.long)
            n = model.deformer.skin_normals(-g, x_c.detach(), cond, bidx).numpy()
        gt = 2.0 * scan.view_normal[k].reshape(-1, 3)[pix[keep]] / 255.0 - 1.0
        gt /= np.linalg.norm(gt, axis=1, keepdims=True)
        cosines.append(float(np.median((n * gt).sum(1))))
        with torch.no_grad():
            x_d = skin_vertices(model.deformer, x_c.detach(), cond, 4096).double().numpy()
        R, J0 = yaw_rotation(s_out.view_yaw[k]), s_out.root_joint
        x_scan = (x_d - J0) @ R + J0  # undo the view's turn: R^T (x - J0) + J0 in row form
        rgb = scan.view_rgb[k].reshape(-1, 3)[pix[keep]] / 255.0
        color_err.append(float(np.median(np.abs(synthetic_color(x_scan) - rgb))))
    r = lambda v: np.round(v, 3)  # noqa: E731
    print(f"views vs precompute: IoU {r(ious)}, normal cos {r(cosines)}, rgb error {r(color_err)}")
    assert min(ious) > 0.8 and min(cosines) > 0.8
    assert max(color_err) < COLOR_ATOL
