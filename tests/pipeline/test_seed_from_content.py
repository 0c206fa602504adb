"""The per-scan random stream comes from the scan's content, not its id (issue 15, class 3).

The same mesh listed under two scan ids must get the same samples and the same fit: before,
the seed was derived from the id and three ids of one mesh gave fits up to 4.5 mm apart.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from headprep.artifacts import load_npz
from headprep.demo.build import build_demo
from headprep.pipeline.runner import scan_seed

REPO = Path(__file__).resolve().parents[2]


def test_scan_seed_depends_on_content_and_stage_not_on_anything_else():
    a = scan_seed(0, "abc", "fit-flame").integers(0, 2**62, 4)
    assert np.array_equal(a, scan_seed(0, "abc", "fit-flame").integers(0, 2**62, 4))
    assert not np.array_equal(a, scan_seed(0, "abd", "fit-flame").integers(0, 2**62, 4))
    assert not np.array_equal(a, scan_seed(0, "abc", "sample").integers(0, 2**62, 4))
    assert not np.array_equal(a, scan_seed(1, "abc", "fit-flame").integers(0, 2**62, 4))


def _strip_ids(obj):
    if isinstance(obj, dict):
        return {k: _strip_ids(v) for k, v in obj.items() if k != "scan_id"}
    if isinstance(obj, list):
        return [_strip_ids(v) for v in obj]
    return obj


def _entry(cache: Path, stage: str, sid: str) -> Path:
    (entry,) = [p for p in (cache / stage / sid).iterdir() if not p.name.startswith(".") and p.is_dir()]
    return entry


@pytest.mark.slow
def test_same_mesh_under_two_ids_gets_identical_samples_and_fit(tmp_path):
    out = tmp_path / "demo"
    manifest = build_demo(out, n_scans=1, seed=3)
    lines = manifest.read_text().splitlines()
    header, row = lines[0], lines[1]
    twin = "twin_" + row.split(",", 1)[0] + "," + row.split(",", 1)[1]
    manifest.write_text("\n".join([header, row, twin]) + "\n")
    cache = tmp_path / "cache"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYOPENGL_PLATFORM": "osmesa"}
    cmd = [sys.executable, "-m", "headprep", "run", "--manifest", str(manifest), "--cache", str(cache)]
    cmd += ["--config", "pipelines/demo.toml", "--until", "sample"]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    for stage in ("clean", "render", "landmarks", "fit-flame", "sample"):
        a, b = _entry(cache, stage, "demo000"), _entry(cache, stage, "twin_demo000")
        assert a.name == b.name  # the same key: the id is not an input of any stage
        for f in sorted(a.iterdir()):
            if f.name == "meta.json":
                continue
            g = b / f.name
            if f.suffix == ".npz":
                fa, fb = load_npz(f), load_npz(g)
                assert fa.keys() == fb.keys()
                for k in fa:
                    np.testing.assert_array_equal(fa[k], fb[k], err_msg=f"{stage}/{f.name}:{k}")
            elif f.suffix == ".json":
                assert _strip_ids(json.loads(f.read_text())) == _strip_ids(json.loads(g.read_text()))
            elif f.suffix == ".ply":
                assert f.read_bytes() == g.read_bytes(), f"{stage}/{f.name}"
