"""benchmarks/bench_train.py: the GPU recipe's benchmark (issue 17 item 3).

Without CUDA ``--device cuda`` skips with exit status 0; the fp32-vs-bf16 routine itself runs
here on the CPU at the tiny size (bf16 autocast is CUDA-only, so both runs are fp32 and agree
exactly); on a GPU (``-m gpu``) it runs at the reference sizes with a small batch.
"""

import argparse
import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "benchmarks" / "bench_train.py"


def _bench():
    spec = importlib.util.spec_from_file_location("bench_train", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _args(**kw):
    base = {"ref_batch": None, "scans": None, "steps": 2, "objective": "paper", "pretrain": False}
    return argparse.Namespace(**(base | kw))


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the no-CUDA skip")
def test_cuda_flag_skips_cleanly_without_cuda():
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--device", "cuda"], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert "no CUDA device is visible: skipped" in proc.stdout


@pytest.mark.parametrize("objective", ["paper", "reference-code"])
def test_precision_comparison_runs_on_cpu_at_tiny_size(rflame, objective, capsys):
    rep = _bench().bench_cuda(_args(objective=objective), rflame, torch.device("cpu"), preset="tiny")
    assert set(rep["runs"]) == {"fp32", "bf16"}
    for r in rep["runs"].values():
        assert len(r["s_per_step"]) == 2 and len(r["terms"]) == 3
        assert 0.0 < r["frac_root_mean"] <= 1.0
    assert rep["diff_first"]["loss"] == 0.0 and rep["diff_last"]["loss"] == 0.0  # CPU: both fp32
    out = capsys.readouterr().out
    assert "s/step" in out and "points with a root" in out and "|fp32 - bf16|" in out


@pytest.mark.gpu
def test_reference_size_on_cuda(rflame):
    rep = _bench().bench_cuda(_args(ref_batch=2, steps=2), rflame, torch.device("cuda"))
    assert rep["points"] == [2000, 250]
    for r in rep["runs"].values():
        assert r["peak_alloc_mib"] > 0 and all(torch.isfinite(torch.tensor(t["loss"])) for t in r["terms"])
    assert rep["diff_first"]["loss"] > 0.0  # bf16 rounds the generator and G
