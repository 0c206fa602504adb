"""CUDA paths (skipped without a GPU): fp32 on CUDA matches CPU; bf16 autocast trains."""

import pytest
import torch

from headprep.train.dataset import Stage1Dataset
from headprep.train.run_config import Stage1RunConfig
from headprep.train.stage1 import train_stage1
from headprep.train.synthetic import synthetic_scans

LOSS_ATOL = 1e-3  # fp32 CPU vs CUDA after a few steps (different kernels / reduction order)


def _cfg(device, precision, steps):
    cfg = Stage1RunConfig.tiny()
    tc = cfg.train.model_copy(
        update={
            "device": device,
            "precision": precision,
            "max_steps": steps,
            "progress": False,
            "log_every": 1,
        }
    )
    return cfg.model_copy(update={"train": tc})


@pytest.mark.gpu
def test_cuda_fp32_matches_cpu_and_bf16_trains(rflame):
    scans = synthetic_scans(rflame, 2, seed=3, n_near=2000, n_uniform=1000)
    ds = lambda: Stage1Dataset.from_scans(scans, 256, 64)  # noqa: E731
    cpu = train_stage1(_cfg("cpu", "fp32", 3), ds(), rflame, write_run=False)
    gpu = train_stage1(_cfg("cuda", "fp32", 3), ds(), rflame, write_run=False)
    assert next(gpu.model.parameters()).is_cuda
    assert abs(cpu.metrics["loss"] - gpu.metrics["loss"]) < LOSS_ATOL
    bf16 = train_stage1(_cfg("cuda", "bf16", 30), ds(), rflame, write_run=False)
    assert torch.isfinite(torch.tensor(bf16.metrics["loss"]))
    assert bf16.metrics["occ"] < 0.69  # below chance after 30 steps
