"""Inference timings on the CPU: mesh extraction, precompute, generate, animate, fit-scan.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_infer.py [--checkpoint CKPT] [--reference]

Without ``--checkpoint`` a tiny model is trained first (stage 1: 40 steps, stage 2: 20
steps, on two synthetic scans of the small random FLAME-format model, 3 views of 64 px),
in a temporary folder. Figures (seconds, wall clock):

- canonical mesh extraction at several resolutions, multi-resolution search (coarse 32)
  and, up to 128, the dense grid, with the number of network evaluations;
- precompute of one scan (3 views);
- ``generate`` of one avatar (mesh at 128, 8 turntable views of 256 px);
- one ``animate`` frame (skinning + colours + normals + render) of a 128 mesh;
- ``fit-scan`` (100 steps, 4000 + 1000 occupancy and 2000 surface points).

``--reference`` also times extraction with the reference-size networks (untrained, the
geometric initialisation's ball) on the FLAME stand-in.
"""

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from headprep.flame.toy import random_flame_model
from headprep.infer.animate import animate_meshes
from headprep.infer.avatars import load_model, training_avatar
from headprep.infer.fit_scan import FitSettings, fit_codes
from headprep.infer.generate import GenerateSettings, write_avatar
from headprep.infer.meshes import canonical_avatar, pose_avatar, render_views
from headprep.model.canonical_mesh import extract_canonical
from headprep.model.config import MeshConfig
from headprep.train.data_sources import build_dataset
from headprep.train.precompute import compute_correspondences
from headprep.train.run_config import load_train_config
from headprep.train.stage1 import train_stage1
from headprep.train.stage2 import train_stage2

TINY = Path(__file__).resolve().parents[1] / "pipelines" / "train_tiny.toml"


def timed(fn, *a, **kw):
    t0 = time.perf_counter()
    out = fn(*a, **kw)
    return out, time.perf_counter() - t0


def train_tiny(flame, runs: Path):
    ov = [f"runs_dir={runs}", "train.max_steps=40", "train.progress=false", "stage2.max_steps=20"]
    cfg1 = load_train_config(TINY, ov)
    r1 = train_stage1(cfg1, build_dataset(cfg1, flame), flame)
    cfg2 = load_train_config(TINY, [*ov, "train.stage=2"])
    data2 = build_dataset(cfg2, flame)
    r2 = train_stage2(cfg2, data2, flame, checkpoint=r1.last_checkpoint)
    return r2.last_checkpoint, data2, cfg2


def bench_extraction(model, z, betas, label: str, resolutions, dense_up_to: int) -> None:
    for res in resolutions:
        for coarse in (32, res) if res <= dense_up_to else (32,):
            mesh, s = timed(
                extract_canonical, model, z, betas, MeshConfig(resolution=res, coarse_resolution=coarse)
            )
            kind = "dense" if coarse == res else "multires"
            print(
                f"  {label} extraction {res:4d}^3 {kind:8s}: {s:7.3f} s, {mesh.grid.n_evaluated:9d} of "
                f"{mesh.grid.n_dense:9d} points evaluated, {len(mesh.faces)} faces"
            )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", default=None, help="a stage-2 checkpoint (random FLAME model seed 3)")
    ap.add_argument("--reference", action="store_true", help="also time the reference-size networks")
    args = ap.parse_args()
    torch.set_num_threads(1)
    flame = random_flame_model(3)
    with tempfile.TemporaryDirectory() as tmp:
        if args.checkpoint is None:
            (ckpt, data2, cfg2), s = timed(train_tiny, flame, Path(tmp) / "runs")
            print(f"trained the tiny model in {s:.1f} s")
        else:
            ckpt = Path(args.checkpoint)
            cfg2 = load_train_config(TINY, ["train.stage=2"])
            data2 = build_dataset(cfg2, flame)
        lm = load_model(ckpt, flame=flame, device="cpu")
        av = training_avatar(lm, lm.scan_ids[0])
        t = av.tensors("cpu")
        print("tiny model (CPU, 1 thread):")
        bench_extraction(lm.model.coarse, t["z_shape"], t["betas"], "tiny", (64, 128, 256), 128)
        scan = data2.scan(0)
        _, s = timed(compute_correspondences, lm.model.coarse, 0, scan, cfg2.stage2.precompute)
        print(f"  precompute of one scan (3 views of 64 px, mesh 64^3): {s:.3f} s")
        gs = GenerateSettings(mesh=MeshConfig(resolution=128), views=8, size=256)
        _, s = timed(write_avatar, lm, av, Path(tmp) / "gen", gs)
        print(f"  generate one avatar (mesh 128^3, PLY, 8 views of 256 px): {s:.3f} s")
        mesh, _ = canonical_avatar(lm, av, MeshConfig(resolution=128))
        values = {"jaw_pose": np.array([0.3, 0, 0]), "expression": np.r_[1.0, np.zeros(49)]}
        posed, s_pose = timed(pose_avatar, lm, av, mesh, values)
        _, s_render = timed(render_views, posed, np.zeros(1), 256)
        print(
            f"  animate one frame ({len(mesh.vertices)} vertices): pose + colours + normals {s_pose:.3f} s, "
            f"render {s_render:.3f} s"
        )
        _, s = timed(animate_meshes, lm, av, [values] * 4, MeshConfig(resolution=128))
        print(f"  animate 4 frames incl. one extraction: {s:.3f} s")
        (_, rec), s = timed(fit_codes, lm, scan, FitSettings(steps=100))
        iou = f"{rec['iou_start']:.3f} -> {rec['iou_end']:.3f}"
        print(f"  fit-scan, 100 steps: {s:.3f} s (IoU on the fit points {iou})")
    if args.reference:
        from headprep.flame.standin import make_standin
        from headprep.model.config import ModelConfig
        from headprep.model.ganhead import GANHead

        torch.manual_seed(0)
        ref = GANHead(ModelConfig(), make_standin(0), 1).eval()
        print("reference-size networks (untrained; CPU, 1 thread):")
        z, b = torch.zeros(1, 256), torch.zeros(1, 100)
        bench_extraction(ref, z, b, "reference", (128, 256), 64)


if __name__ == "__main__":
    main()
