"""Helpers of the scale-out / robustness tests."""

import os
import subprocess
import sys
from pathlib import Path

STAGES_UNTIL = "skin-targets"


def run_args(demo_dir: Path, cache: Path, *extra: str) -> list[str]:
    """``headprep run`` on a demo folder's manifest, demo preset, every stage."""
    return [
        "run",
        "--manifest",
        str(demo_dir / "manifest.csv"),
        "--cache",
        str(cache),
        "--config",
        "pipelines/demo.toml",
        "--until",
        STAGES_UNTIL,
        *extra,
    ]


def headprep_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "headprep", *args]


def run_cli(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYOPENGL_PLATFORM": "osmesa"}
    return subprocess.run(headprep_cmd(*args), capture_output=True, text=True, timeout=timeout, env=env)


def cache_files(root: Path) -> dict[str, bytes]:
    """Every committed artifact file (relative path -> bytes); leaves out run summaries,
    failure records and temporary folders."""
    out = {}
    for p in sorted(Path(root).rglob("*")):
        rel = p.relative_to(root)
        if not p.is_file() or rel.parts[0] == "runs" or p.name == "failure.json":
            continue
        if any(part.startswith(".") for part in rel.parts):
            continue
        out[str(rel)] = p.read_bytes()
    return out
