"""``headprep fit-scan``: fitting the codes to a training scan recovers its occupancy about as
well as the code learned in training; the CLI reads the scan from the stage cache.

IoU is over every occupancy sample of the scan (posed space, sign of the max-logit
converged candidate vs the winding-number label). Threshold: the fitted code's IoU is at
least the training code's minus IOU_SLACK (the fit sees 2500 of the 4500 points and runs
80 Adam steps; the training code had 50 steps on every point).
"""

import numpy as np
import torch
from typer.testing import CliRunner

import headprep.flame.source as source
from headprep.cli import app
from headprep.infer.avatars import Avatar, training_avatar
from headprep.infer.fit_scan import FitSettings, fit_codes, occupancy_iou
from headprep.model.ganhead import OutputKey
from headprep.stages import sample

IOU_SLACK = 0.05
SETTINGS = FitSettings(steps=80, points_near=2000, points_uniform=500, surface_points=500, seed=1)


@torch.no_grad()
def scan_iou(lm, av: Avatar, scan) -> float:
    m = lm.model.coarse
    p = {k: torch.as_tensor(np.asarray(v)[None], dtype=torch.float32) for k, v in scan.flame.items()}
    from headprep.flame.model import FlameParams

    cond = m.flame6.skin_cond(FlameParams(**p))
    vol = m.occupancy.volume(torch.as_tensor(av.z_shape)[None])
    x = torch.as_tensor(scan.occ_points)[None]
    logits = torch.cat(
        [m.get_outputs(x[:, s : s + 2048], cond, vol)[OutputKey.LOGITS] for s in range(0, x.shape[1], 2048)],
        1,
    )
    return occupancy_iou(logits, torch.as_tensor(scan.occ_labels)[None])


def test_fit_recovers_the_training_code_iou(lm2, trained):
    scan = trained.data2.scan(1)
    train_av = training_avatar(lm2, scan.scan_id)
    fitted, record = fit_codes(lm2, scan, SETTINGS)
    iou_train, iou_fit = scan_iou(lm2, train_av, scan), scan_iou(lm2, fitted, scan)
    fit_pts = f"{record['iou_start']:.3f} -> {record['iou_end']:.3f}"
    print(f"IoU training code {iou_train:.3f}, fitted {iou_fit:.3f} (fit points {fit_pts})")
    assert iou_fit >= iou_train - IOU_SLACK
    assert record["iou_end"] > record["iou_start"]
    assert record["fitted"] == ["z_shape", "z_detail", "z_color"]
    h = record["history"]
    assert h[-1]["loss"] < h[0]["loss"]
    assert np.array_equal(fitted.betas, np.asarray(scan.flame["betas"], np.float32))


def test_fit_scan_cli_reads_the_cache(trained, sample_cache, tmp_path, monkeypatch):
    monkeypatch.setattr(source, "get_flame", lambda cfg: trained.flame)
    cache = sample_cache
    base = ["fit-scan", "-k", str(trained.ckpt2), "--cache", str(cache.root), "--resolution", "32"]
    res = CliRunner().invoke(
        app, [*base, "--scan", "unseen01", "--steps", "5", "--out", str(tmp_path / "fit")]
    )
    assert res.exit_code == 0, res.output
    d = tmp_path / "fit" / "unseen01"
    assert {"avatar.npz", "canonical.ply", "posed.ply", "recon.npz", "posed_front.png", "fit.json"} <= {
        p.name for p in d.iterdir()
    }
    from headprep.artifacts import load_npz

    recon = load_npz(d / "recon.npz")
    assert recon["points"].shape == recon["colors"].shape == (100_000, 3)
    # the posed reconstruction overlays the scan's surface samples (same training frame)
    surf = sample.Output.load(cache.latest("sample", "unseen01").path).surf_points
    from scipy.spatial import cKDTree

    dist = cKDTree(recon["points"]).query(surf)[0]
    print(f"scan-to-reconstruction median {np.median(dist):.4f} training units")
    assert np.median(dist) < 0.05  # 8 mm: a 50-step model of the same shape
    res = CliRunner().invoke(app, [*base, "--scan", "nope", "--out", str(tmp_path / "x")])
    assert res.exit_code == 1 and "[E719]" in res.output
    res = CliRunner().invoke(app, base)
    assert res.exit_code == 2 and "[E902]" in res.output


def test_stage1_checkpoint_fits_the_shape_code_only(lm1, trained):
    scan = trained.data2.scan(0)
    s = FitSettings(steps=3, points_near=300, points_uniform=100, surface_points=100)
    av, record = fit_codes(lm1, scan, s)
    assert record["fitted"] == ["z_shape"] and len(record["history"]) == 2
    start = np.mean([training_avatar(lm1, sid).z_shape for sid in lm1.scan_ids], axis=0)
    assert np.abs(av.z_shape - start).max() > 1e-4  # moved from the tables' mean
    assert (av.z_detail == 0).all() and (av.z_color == 0).all()  # the untrained tables' means
