"""torchrun DDP on CPU: 2 processes x batch 1 give the loss curve of 1 process x batch 2 (issue item).

Both runs go through the real entry point (``python -m torch.distributed.run --standalone
--nproc_per_node=2 -m headprep.train`` vs ``python -m headprep.train``) on synthetic scans,
20 steps, a metrics row every step (10 steps with the first-epoch bone losses, 10 without).
They are equivalent by construction: the step sampler gives rank r the slice
``[r b, (r + 1) b)`` of the global batch with item seeds keyed by the slot in the GLOBAL
batch (so the points drawn do not depend on the world size), the bone-point jitter is drawn
per scan from the item seeds, the masked loss means are per scan and then averaged over the
scans (so the mean over ranks of the rank losses is the loss of the whole batch), DDP
averages the gradients, and clipping / Adam then act on the same averaged gradient.
Measured: largest loss difference over the 20 steps 1.0e-6 (the metrics CSV keeps 6 significant
digits; loss 2.95 -> 0.66), 74 s for both runs on this shared machine.
"""

import csv
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

STEPS = 20
LOSS_ATOL = 1e-4  # the bar on the loss curve
COMMON = [
    "--config",
    "pipelines/train_tiny.toml",
    "--set",
    f"train.max_steps={STEPS}",
    "--set",
    "train.log_every=1",
    "--set",
    "train.device=cpu",
    "--set",
    "train.progress=false",
    "--set",
    "train.points_near=64",
    "--set",
    "train.points_uniform=16",
    "--set",
    "data.n_scans=2",
    "--set",
    "data.n_near=600",
    "--set",
    "data.n_uniform=400",
]
REPO = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run(launcher: list[str], batch: int, runs_dir: Path) -> dict[str, np.ndarray]:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(k, None)
    cmd = [sys.executable, *launcher, "headprep.train", *COMMON]
    cmd += ["--set", f"train.batch_size={batch}", "--set", f"runs_dir={runs_dir}"]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (metrics,) = runs_dir.glob("*/metrics.csv")
    rows = list(csv.DictReader(metrics.open()))
    return {k: np.array([float(r[k]) for r in rows]) for k in ("step", "loss", "occ", "flame", "disp")}


@pytest.mark.slow
def test_torchrun_two_processes_match_one_process_with_twice_the_batch(tmp_path):
    ddp = _run(
        ["-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m"], 1, tmp_path / "ddp"
    )
    one = _run(["-m"], 2, tmp_path / "one")
    np.testing.assert_array_equal(ddp["step"], np.arange(1, STEPS + 1))
    np.testing.assert_array_equal(one["step"], ddp["step"])
    diff = np.abs(ddp["loss"] - one["loss"])
    print(f"loss {one['loss'][0]:.4f} -> {one['loss'][-1]:.4f}; max |DDP - single| = {diff.max():.2e}")
    for k in ("loss", "occ", "flame", "disp"):
        np.testing.assert_allclose(ddp[k], one[k], rtol=0, atol=LOSS_ATOL, err_msg=k)
    assert one["loss"][-1] < one["loss"][0]  # it trained (the curve is not flat)
