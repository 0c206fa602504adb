"""Crash safety, concurrency, determinism and executors on real stages (issue: scale out)."""

import json
import os
import random
import signal
import subprocess
import time

import pytest
from robust_helpers import cache_files, headprep_cmd, run_args, run_cli

pytestmark = pytest.mark.slow


def test_reference_run_is_complete_and_rerun_is_all_cached(demo2, reference_cache):
    files = cache_files(reference_cache)
    for stage in ("clean", "render", "landmarks", "fit-flame", "sample", "skin-targets"):
        for sid in ("demo000", "demo001"):
            assert any(k.startswith(f"{stage}/{sid}/") and k.endswith("meta.json") for k in files), (
                stage,
                sid,
            )
    res = run_cli(*run_args(demo2, reference_cache))
    assert res.returncode == 0
    assert "computed 0" in res.stdout and "nothing changed" in res.stdout


def test_sigkill_at_random_points_then_rerun_equals_uninterrupted(demo2, reference_cache, tmp_path):
    """Kill ``headprep run`` with SIGKILL at 10 random moments; after a final rerun the cache
    has exactly the keys and bytes of an uninterrupted run."""
    cache = tmp_path / "cache"
    rnd = random.Random(1234)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYOPENGL_PLATFORM": "osmesa"}
    kills = 0
    for _ in range(10):
        proc = subprocess.Popen(
            headprep_cmd(*run_args(demo2, cache)),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env=env,
            start_new_session=True,
        )
        time.sleep(rnd.uniform(1.0, 6.0))
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            kills += 1
        proc.wait()
    assert kills >= 8  # most attempts must really interrupt the run
    res = run_cli(*run_args(demo2, cache))
    assert res.returncode == 0, res.stderr
    assert cache_files(cache) == cache_files(reference_cache)


def test_two_concurrent_runs_on_one_cache_both_finish_and_agree(demo2, reference_cache, tmp_path):
    cache = tmp_path / "cache"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYOPENGL_PLATFORM": "osmesa"}
    procs = [
        subprocess.Popen(
            headprep_cmd(*run_args(demo2, cache)),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        for _ in range(2)
    ]
    outs = [p.communicate(timeout=900) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    assert cache_files(cache) == cache_files(reference_cache)


def test_workers_1_and_2_give_byte_identical_artifacts(demo2, reference_cache, tmp_path):
    cache = tmp_path / "cache"
    res = run_cli(*run_args(demo2, cache, "--workers", "2"))
    assert res.returncode == 0, res.stderr
    assert cache_files(cache) == cache_files(reference_cache)


def test_ray_executor_same_cache_and_summary(demo2, reference_cache, tmp_path):
    pytest.importorskip("ray")
    cache = tmp_path / "cache"
    args = [
        "run",
        "--manifest",
        str(demo2 / "manifest.csv"),
        "--cache",
        str(cache),
        "--config",
        "pipelines/demo.toml",
        "--until",
        "landmarks",
    ]
    res = run_cli(*args, "--executor", "ray", "--workers", "2")
    assert res.returncode == 0, res.stdout + res.stderr
    ref = {
        k: v
        for k, v in cache_files(reference_cache).items()
        if k.split("/")[0] in ("clean", "render", "landmarks")
    }
    assert cache_files(cache) == ref
    summary = json.loads(sorted((cache / "runs").glob("*.json"))[-1].read_text())
    assert [(s["stage"], s["computed"], s["cached"], s["failed"]) for s in summary["stages"]] == [
        ("clean", 2, 0, []),
        ("render", 2, 0, []),
        ("landmarks", 2, 0, []),
    ]
