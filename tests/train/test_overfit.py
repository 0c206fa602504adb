"""Stage-1 training overfits one synthetic scan: posed-space occupancy IoU rises above 0.8.

IoU is volumetric: 4000 uniform points in the posed scan's bounding box (padded 5 % per
side), ground truth by generalised winding number, prediction = sign of the posed logit
found through the Broyden inverse. 0.30-0.31 at initialisation; after 100 steps, over 5
training seeds (42, 1, 2, 3, 4) on the AMD EPYC dev machine, 0.84-0.92 with either kernel
set (benchmarks/RESULTS.md, "Demo overfit: spread over seeds and CPU kinds"); the bound 0.8
lies below the worst case.
Training time (16-30 s of one core) is printed, not asserted.
"""

import time

import igl
import numpy as np
import pytest
import torch

from headprep.flame.model import FlameParams
from headprep.geometry.frames import apply, flame_to_train
from headprep.model.ganhead import GANHead
from headprep.train.dataset import Stage1Dataset
from headprep.train.run_config import Stage1RunConfig
from headprep.train.stage1 import train_stage1
from headprep.train.synthetic import posed_mesh, synthetic_scans

IOU_MIN = 0.8
HAIR = 0.006


def posed_iou(model: GANHead, flame, scan, index: int, n: int = 4000, seed: int = 100) -> float:
    verts = apply(flame_to_train(flame.v_template), posed_mesh(flame, scan.flame, HAIR))
    lo, hi = verts.min(0), verts.max(0)
    pad = 0.05 * (hi - lo)
    q = np.random.default_rng(seed).uniform(lo - pad, hi + pad, size=(n, 3))
    gt = igl.fast_winding_number(verts, flame.faces, q) > 0.5
    fp = FlameParams.from_numpy({k: np.asarray(v)[None] for k, v in scan.flame.items()}, dtype=torch.float32)
    pred = (
        model.eval()
        .posed_logits(torch.from_numpy(q).float()[None], fp, torch.tensor([index]))[0]
        .cpu()
        .numpy()
        > 0
    )
    return float((pred & gt).sum() / (pred | gt).sum())


@pytest.mark.slow
def test_overfit_one_scan_posed_iou(rflame, tmp_path):
    scans = synthetic_scans(rflame, 1, seed=0, n_near=4000, n_uniform=2000, hair=HAIR, with_nn=False)
    cfg = Stage1RunConfig.tiny()
    cfg = cfg.model_copy(
        update={
            "runs_dir": str(tmp_path),
            "train": cfg.train.model_copy(
                update={
                    "max_steps": 100,
                    "batch_size": 1,
                    "progress": False,
                    "log_every": 20,
                    "checkpoint_every": 1000,
                }
            ),
        }
    )
    ds = Stage1Dataset.from_scans(scans, cfg.train.points_near, cfg.train.points_uniform)
    torch.manual_seed(cfg.train.seed)
    iou0 = posed_iou(GANHead(cfg.model, rflame, 1, cfg.train), rflame, scans[0], 0)
    t0 = time.process_time()
    res = train_stage1(cfg, ds, rflame)
    cpu = time.process_time() - t0
    iou = posed_iou(res.model, rflame, scans[0], 0)
    print(f"posed IoU {iou0:.3f} at init -> {iou:.3f} after {res.step} steps, {cpu:.1f} s CPU")
    assert iou >= IOU_MIN, f"posed IoU {iou:.3f} (at init {iou0:.3f})"
    assert iou0 < 0.6
    # the run folder: config, dataset key, metrics with the loss falling, checkpoint
    rows = (res.run_dir / "metrics.csv").read_text().splitlines()
    header = rows[0].split(",")
    assert {"step", "loss", "occ", "flame", "disp", "reg", "steps_per_s"} <= set(header)
    first, last = (dict(zip(header, r.split(","))) for r in (rows[1], rows[-1]))
    # the total and the FLAME term fall by far (1.15 -> 0.71, 0.56 -> 0.09 on AMD EPYC); the
    # occupancy BCE of one logged batch is too noisy to compare two rows (0.55-0.62 here while
    # the posed IoU climbs 0.30 -> 0.885): the IoU bound above is the occupancy check
    assert float(last["loss"]) < 0.9 * float(first["loss"]) and float(last["flame"]) < 0.5 * float(
        first["flame"]
    )
    assert (res.run_dir / "config.toml").is_file() and (res.run_dir / "checkpoints" / "last.pt").is_file()
