"""CUDA paths of stage 2 and inference (skipped without a GPU): same numbers as on the CPU.

LOSS_ATOL: fp32 CUDA vs CPU kernels after 3 stage-2 steps. Meshes: the same marching-cubes
topology up to a few cells where a logit sits within float32 noise of 0 (FACE_RTOL).
"""

from pathlib import Path

import pytest

from headprep.infer.avatars import load_model, training_avatar
from headprep.infer.meshes import canonical_avatar
from headprep.model.config import MeshConfig
from headprep.train.run_config import load_train_config
from headprep.train.stage2 import train_stage2

PIPELINES = Path(__file__).resolve().parents[2] / "pipelines"
LOSS_ATOL = 1e-3
FACE_RTOL = 0.01


@pytest.mark.gpu
def test_stage2_and_generate_on_cuda_match_cpu(trained, tmp_path):
    def run(device):
        cfg = load_train_config(
            PIPELINES / "train_tiny.toml",
            [*trained.overrides, f"runs_dir={tmp_path / device}", "train.stage=2", "stage2.max_steps=3",
             f"train.device={device}", f"stage2.precompute_dir={tmp_path / 'pre'}"],
        )  # fmt: skip
        return train_stage2(cfg, trained.data2, trained.flame, checkpoint=trained.ckpt1)

    cpu, gpu = run("cpu"), run("cuda")
    assert next(gpu.model.parameters()).is_cuda
    assert abs(cpu.metrics["loss"] - gpu.metrics["loss"]) < LOSS_ATOL
    lm_c = load_model(cpu.last_checkpoint, flame=trained.flame, device="cpu")
    lm_g = load_model(cpu.last_checkpoint, flame=trained.flame, device="cuda")
    av = training_avatar(lm_c, "synth000")
    mesh = MeshConfig(resolution=64, coarse_resolution=16)
    (_, a), (_, b) = canonical_avatar(lm_c, av, mesh), canonical_avatar(lm_g, av, mesh)
    assert abs(len(a.faces) - len(b.faces)) <= FACE_RTOL * len(a.faces)
