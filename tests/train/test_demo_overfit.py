"""Stage 1 (tiny config, CPU) overfits 4 DEMO scans: held-out posed IoU and learned skinning (issue item).

The module fixture builds a 4-scan demo set (:func:`headprep.demo.build.build_demo`) and runs the
pipeline to ``skin-targets`` through the CLI (``pipelines/demo.toml``). The cache adapter
(:func:`headprep.train.data_sources.cache_dataset`) loads each scan's sample-stage occupancy
points; a seeded 20 % of every scan's points is held out and training sees only the rest.

Measured in posed space on the held-out points of each scan, split as the sample stage
draws them:

- **volumetric IoU** (the Occupancy Networks definition: points uniform in the sample box,
  here the held-out half of the sample's uniform points) — the issue's ">= 0.9";
- **near-surface IoU** (the held-out points drawn N(0, 0.01^2) = 1.7 mm around the surface):
  a far stricter figure (a surface 0.5 mm off flips ~25 % of these points; the scans' own
  0.2 mm noise alone flips an estimated ~4 %), recorded and checked against a floor, not against 0.9;
- **skinning** = L1 over the 5 joints of C at the canonical zero-shape FLAME6 vertices vs
  FLAME's weights, median over the vertices — the issue's "<= 0.1".

Schedule: 800 steps at lr 3e-3, 256 + 64 points per scan, batch 2, constant for the first
half, then a cosine decay to 1.5e-4 (``train.lr_final_frac = 0.05``, ``train.lr_decay_start
= 0.5``). The earlier schedule (600 steps at a constant 3e-3) was a coin toss: on the AMD EPYC
(Zen 2) dev machine its near-surface IoU ranged 0.51-0.74 and its volumetric IoU 0.906-0.954
over 5 training seeds, i.e. it failed this test's own floors on some seeds and CPU kinds
(0.544 / 0.906 at the default seed 42 with the native AVX2 kernels, the failure issue 15
reported), while the skinning L1 ranged 0.024-0.078. A cosine decay over the whole run
steadied the IoU (near 0.72-0.79) but left C less time at the high rate (skinning up to
0.112 on one seed); holding the rate for the first half keeps both.

Spread of this schedule, 5 training seeds (42, 1, 2, 3, 4) x {native AVX2 kernels,
``ATEN_CPU_CAPABILITY=default``} on the AMD EPYC machine (at initialisation the
geometric-init ball gives volumetric IoU 0.14-0.16, near-surface 0.59-0.60, skinning L1
1.60); figures in benchmarks/RESULTS.md ("Demo overfit: spread over seeds and CPU kinds"):

- volumetric IoU, worst scan of each run: 0.950-0.958 native, 0.951-0.960 portable (bar 0.9);
- near-surface IoU, worst scan of each run: 0.750-0.764 native, 0.753-0.769 portable
  (floor 0.70);
- skinning L1 median: 0.028-0.053 native, 0.027-0.056 portable (bar 0.1).

The issue asks for IoU >= 0.9 and a median L1 <= 0.1: the test asserts both (volumetric
IoU of every scan, median L1), plus a near-surface floor (set below the worst case measured
above) and the gain over the initialisation on all held-out points. Training time is
printed, not asserted (speed belongs to benchmarks/: about 210 s of one core natively,
290 s with the portable kernels).
"""

import dataclasses
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from headprep.demo.build import build_demo
from headprep.flame.model import FlameParams
from headprep.flame.source import get_flame
from headprep.model.ganhead import GANHead
from headprep.train.data_sources import cache_dataset
from headprep.train.dataset import Stage1Dataset
from headprep.train.run_config import Stage1RunConfig
from headprep.train.stage1 import train_stage1

REPO = Path(__file__).resolve().parents[2]
N_SCANS = 4
HOLD_OUT = 0.2  # fraction of each scan's occupancy points kept out of training
STEPS, LR = 800, 3e-3
LR_FINAL_FRAC, LR_DECAY_START = 0.05, 0.5  # constant for the first half, then cosine to lr x 0.05
IOU_GOAL, SKIN_GOAL = 0.9, 0.1  # the targets: volumetric IoU of every scan, median L1
NEAR_IOU_MIN = 0.70  # near-surface IoU of every scan: 0.59-0.60 at init, worst of 10 runs 0.75 (above)


@pytest.fixture(scope="module")
def demo_cache(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo4")
    manifest = build_demo(out, n_scans=N_SCANS, seed=0)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYOPENGL_PLATFORM": "osmesa"}
    cmd = [
        sys.executable,
        "-m",
        "headprep",
        "run",
        "--manifest",
        str(manifest),
        "--cache",
        str(out / "cache"),
    ]
    cmd += ["--config", "pipelines/demo.toml", "--until", "skin-targets"]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return manifest, out / "cache"


def _config(manifest: Path, cache: Path, runs_dir: Path) -> Stage1RunConfig:
    cfg = Stage1RunConfig.tiny()
    data = cfg.data.model_copy(
        update={
            "source": "cache",
            "manifest": str(manifest),
            "cache_dir": str(cache),
            "pipeline": str(REPO / "pipelines" / "demo.toml"),
        }
    )
    train = cfg.train.model_copy(
        update={
            "max_steps": STEPS,
            "lr": LR,
            "lr_final_frac": LR_FINAL_FRAC,
            "lr_decay_start": LR_DECAY_START,
            "progress": False,
            "log_every": 50,
            "checkpoint_every": 10**6,
        }
    )
    return cfg.model_copy(update={"data": data, "train": train, "runs_dir": str(runs_dir)})


def _split(ds: Stage1Dataset, seed: int = 0):
    """Training scans without the held-out points, and the held-out (points, labels, flame) per scan."""
    rng = np.random.default_rng(seed)
    train, held = [], []
    for i in range(len(ds)):
        s = ds.scan(i)
        n = len(s.occ_points)
        hold = np.zeros(n, bool)
        hold[rng.permutation(n)[: int(HOLD_OUT * n)]] = True
        keep = ~hold
        train.append(
            dataclasses.replace(
                s,
                occ_points=s.occ_points[keep],
                occ_labels=s.occ_labels[keep],
                occ_uniform=s.occ_uniform[keep],
            )
        )
        held.append((s.occ_points[hold], s.occ_labels[hold] > 0.5, s.occ_uniform[hold], s.flame))
    return train, held


def _iou(pred: np.ndarray, gt: np.ndarray) -> float:
    return float((pred & gt).sum() / (pred | gt).sum())


def _held_out_iou(model: GANHead, held) -> dict[str, list[float]]:
    """Per scan: IoU of the held-out uniform points ("volume"), near-surface points ("near"), all."""
    out = {"volume": [], "near": [], "all": []}
    for i, (pts, gt, uniform, flame) in enumerate(held):
        fp = FlameParams.from_numpy({k: np.asarray(v)[None] for k, v in flame.items()}, dtype=torch.float32)
        logits = model.eval().posed_logits(torch.from_numpy(pts).float()[None], fp, torch.tensor([i]))
        pred = logits[0].cpu().numpy() > 0
        out["volume"].append(_iou(pred[uniform], gt[uniform]))
        out["near"].append(_iou(pred[~uniform], gt[~uniform]))
        out["all"].append(_iou(pred, gt))
    return out


def _skinning_l1(model: GANHead) -> np.ndarray:
    """Per-vertex L1 between C at the canonical zero-shape FLAME6 vertices and FLAME's weights."""
    f6 = model.flame6
    with torch.no_grad():
        cano = f6.canonical(torch.zeros(1, 100, dtype=f6.dtype), zero_shape=True)["vertices"]
        w = model.deformer.skinning(cano.float())[0][0]
    return (w - f6.weights.float()).abs().sum(-1).numpy()


@pytest.mark.slow
def test_overfit_four_demo_scans(demo_cache, tmp_path):
    manifest, cache = demo_cache
    cfg = _config(manifest, cache, tmp_path)
    flame = get_flame(cfg.flame)
    full = cache_dataset(cfg, flame, with_nn=False)
    assert len(full) == N_SCANS
    train_scans, held = _split(full)
    assert all(uniform.sum() > 10_000 and (~uniform).sum() > 10_000 for _, _, uniform, _ in held)
    ds = Stage1Dataset.from_scans(train_scans, cfg.train.points_near, cfg.train.points_uniform)
    torch.manual_seed(cfg.train.seed)
    init = GANHead(cfg.model, flame, N_SCANS, cfg.train)
    iou0, skin0 = _held_out_iou(init, held), float(np.median(_skinning_l1(init)))
    t0 = time.process_time()
    res = train_stage1(cfg, ds, flame, write_run=False)
    cpu = time.process_time() - t0
    ious, l1 = _held_out_iou(res.model, held), _skinning_l1(res.model)
    skin = float(np.median(l1))
    r = lambda v: np.round(v, 3).tolist()  # noqa: E731
    print(
        f"held-out posed IoU after {res.step} steps ({cpu:.0f} s CPU): volumetric {r(iou0['volume'])} -> "
        f"{r(ious['volume'])}, near-surface {r(iou0['near'])} -> {r(ious['near'])}, all {r(ious['all'])}; "
        f"skinning L1 median {skin0:.3f} -> {skin:.3f} (p90 {np.quantile(l1, 0.9):.3f}); "
        f"goals IoU {IOU_GOAL}, L1 {SKIN_GOAL}"
    )
    assert min(ious["volume"]) >= IOU_GOAL, f"held-out volumetric IoU {ious['volume']} (at init {iou0})"
    assert skin <= SKIN_GOAL, f"skinning L1 median {skin:.3f} (at init {skin0:.3f})"
    assert min(ious["near"]) >= NEAR_IOU_MIN, ious
    assert min(ious["all"]) > max(iou0["all"]) + 0.2, (ious, iou0)
