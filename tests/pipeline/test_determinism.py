"""Same key, same bytes, whatever the executor (issue 15, class 3).

``--workers 1`` runs the scans in the CLI's own process, where numpy's OpenBLAS is loaded
before any task starts; the pool and Ray workers are fresh processes. Every executor pins
each task to one thread, so the runs here leave the thread variables *unset* (the machine's
default thread counts; the test suite itself runs with OMP_NUM_THREADS=1) and must still
write byte-identical caches.
"""

import importlib.util
import os
import subprocess

import pytest
from robust_helpers import cache_files, headprep_cmd, run_args

from headprep.pipeline.executors import THREAD_VARS

pytestmark = pytest.mark.slow


def run_with_default_threads(*args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in THREAD_VARS}
    env["PYOPENGL_PLATFORM"] = "osmesa"
    return subprocess.run(headprep_cmd(*args), capture_output=True, text=True, timeout=900, env=env)


def test_every_executor_writes_the_same_bytes_with_default_threads(demo2, tmp_path):
    runs = {"workers 1": ["--workers", "1"], "workers 2": ["--workers", "2"]}
    if importlib.util.find_spec("ray") is not None:
        runs["ray"] = ["--executor", "ray", "--workers", "2"]
    files = {}
    for name, extra in runs.items():
        cache = tmp_path / name.replace(" ", "")
        res = run_with_default_threads(*run_args(demo2, cache, *extra))
        assert res.returncode == 0, (name, res.stdout + res.stderr)
        files[name] = cache_files(cache)
    ref = files["workers 1"]
    stages = {k.split("/")[0] for k in ref}
    assert stages == {"clean", "render", "landmarks", "fit-flame", "sample", "skin-targets"}
    for name, got in files.items():
        differ = sorted(k for k in ref.keys() | got.keys() if ref.get(k) != got.get(k))
        assert differ == [], (name, differ)
