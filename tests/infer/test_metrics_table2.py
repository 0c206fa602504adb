"""Table 2 metrics (headprep.infer.metrics) against brute force and closed-form cases."""

import numpy as np
import pytest

from headprep.infer import metrics as M
from headprep.tolerances import TOL


def _brute(pred, gt, pc, gc, pm, gm, tau, scale, crop):
    """Dense pairwise-distance reference of region_metrics."""
    pi, gi = np.flatnonzero(pm), np.flatnonzero(gm)
    pt = pi if crop else np.arange(len(pred))
    gt_t = gi if crop else np.arange(len(gt))
    D = np.sqrt(((pred[:, None, :] - gt[None, :, :]) ** 2).sum(-1))  # (N, M)
    sub_pg = D[np.ix_(pi, gt_t)]
    sub_gp = D[np.ix_(pt, gi)].T
    d_pg, j_pg = sub_pg.min(1), gt_t[sub_pg.argmin(1)]
    d_gp, j_gp = sub_gp.min(1), pt[sub_gp.argmin(1)]
    prec, rec = 100 * (d_pg < tau).mean(), 100 * (d_gp < tau).mean()
    f = 2 * prec * rec / (prec + rec)
    col_a = np.linalg.norm(pc[pi] - gc[j_pg], axis=1).mean()
    col_b = np.linalg.norm(gc[gi] - pc[j_gp], axis=1).mean()
    return dict(
        chamfer=(d_pg.mean() + d_gp.mean()) / 2,
        accuracy=d_pg.mean(),
        completeness=d_gp.mean(),
        fscore=f,
        precision=prec,
        recall=rec,
        color=scale * (col_a + col_b) / 2,
    )


@pytest.mark.parametrize("crop", [False, True])
def test_metrics_equal_brute_force(crop):
    rng = np.random.default_rng(3)
    pred = rng.normal(size=(300, 3)) * 0.3
    gt = rng.normal(size=(240, 3)) * 0.3 + 0.02
    pc, gc = rng.random((300, 3)), rng.random((240, 3))
    pm, gm = pred[:, 2] > 0.0, gt[:, 2] > 0.0
    tau = 0.1
    got = M.region_metrics(
        pred,
        gt,
        pred_colors=pc,
        gt_colors=gc,
        pred_mask=pm,
        gt_mask=gm,
        threshold=tau,
        color_scale=255.0,
        crop_targets=crop,
    )
    want = _brute(pred, gt, pc, gc, pm, gm, tau, 255.0, crop)
    for k, v in want.items():
        np.testing.assert_allclose(getattr(got, k), v, rtol=0, atol=TOL.f64, err_msg=k)
    assert (got.n_pred, got.n_gt) == (pm.sum(), gm.sum())
    # the full-set wrappers agree with the same brute force on all points
    ones_p, ones_g = np.ones(300, bool), np.ones(240, bool)
    full = _brute(pred, gt, pc, gc, ones_p, ones_g, tau, 255.0, False)
    np.testing.assert_allclose(M.chamfer(pred, gt), full["chamfer"], rtol=0, atol=TOL.f64)
    np.testing.assert_allclose(M.fscore(pred, gt, tau), full["fscore"], rtol=0, atol=TOL.f64)
    np.testing.assert_allclose(M.color_distance(pred, pc, gt, gc), full["color"], rtol=0, atol=TOL.f64)


def test_identical_sets_give_zero_and_f_100():
    rng = np.random.default_rng(0)
    p = rng.random((500, 3))
    c = rng.random((500, 3))
    r = M.region_metrics(p, p.copy(), pred_colors=c, gt_colors=c.copy())
    assert r.chamfer == 0.0 and r.color == 0.0
    assert r.fscore == 100.0  # convention: percent, as Table 2


def test_shift_by_d_gives_chamfer_d():
    """Points at least 2.5 d apart: each shifted point's nearest neighbour is its original."""
    rng = np.random.default_rng(1)
    g = np.stack(np.meshgrid(*[np.arange(8) * 0.1] * 3, indexing="ij"), -1).reshape(-1, 3)
    g = g + rng.uniform(-0.01, 0.01, g.shape)  # spacing >= 0.08
    d = 0.02
    direction = np.array([1.0, 2.0, -2.0]) / 3.0
    r = M.region_metrics(g + d * direction, g)
    np.testing.assert_allclose(r.chamfer, d, rtol=0, atol=TOL.f64)
    np.testing.assert_allclose([r.accuracy, r.completeness], [d, d], rtol=0, atol=TOL.f64)
    # the shift sits exactly between thresholds: below d nothing matches, above all
    assert M.fscore(g + d * direction, g, threshold=0.99 * d) == 0.0
    assert M.fscore(g + d * direction, g, threshold=1.01 * d) == 100.0


def test_fscore_monotone_in_threshold():
    rng = np.random.default_rng(2)
    p, g = rng.random((400, 3)), rng.random((350, 3)) + 0.05
    taus = np.linspace(0.0, 0.5, 26)
    f = [M.fscore(p, g, t) for t in taus]
    assert np.all(np.diff(f) >= 0.0)
    assert f[0] == 0.0 and f[-1] == 100.0 and 0.0 < f[5] < 100.0


def test_colour_missing_is_nan_and_scale_is_linear():
    rng = np.random.default_rng(4)
    p, g = rng.random((100, 3)), rng.random((90, 3))
    pc, gc = rng.random((100, 3)), rng.random((90, 3))
    assert np.isnan(M.region_metrics(p, g, gt_colors=gc).color)
    c255 = M.color_distance(p, pc, g, gc, color_scale=255.0)
    c1 = M.color_distance(p, pc, g, gc, color_scale=1.0)
    np.testing.assert_allclose(c255, 255.0 * c1, rtol=0, atol=TOL.f64)


def test_face_region_masks_and_frame_units():
    verts = np.array([[0.0, 0, 1], [0, 0, -1], [0, 1, 0]])
    pts = np.array([[0.0, 0, 0.9], [0, 0.1, -0.8], [0.1, 0.8, 0.1]])
    np.testing.assert_array_equal(M.face_mask_from_mesh(pts, verts, [0, 2]), [True, False, True])
    np.testing.assert_array_equal(M.face_mask_z_half(pts, z_max=1.0), [True, False, False])
    fr = M.EvalFrame()
    np.testing.assert_allclose(fr.to_mm(M.DEFAULT_THRESHOLD), 50.0 / 6.0, rtol=0, atol=TOL.f64)
    np.testing.assert_allclose(fr.from_mm(fr.to_mm(0.123)), 0.123, rtol=0, atol=TOL.f64)
    # an empty region gives NaN metrics, not an exception
    r = M.region_metrics(pts, pts, pred_mask=np.zeros(3, bool), gt_mask=np.zeros(3, bool))
    assert np.isnan(r.chamfer) and np.isnan(r.fscore) and r.n_pred == 0
