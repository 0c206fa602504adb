"""``headprep cache du``: the footprint per stage (entries, scans, MB, MB per scan from each
scan's newest entry), leftovers apart, and with --manifest what its keys reference and what
all its scans would need."""

import os
import time

import pytest
import trimesh
from typer.testing import CliRunner

from headprep.cache import Cache
from headprep.cli import app
from headprep.pipeline.cache_du import disk_usage

RUNNER = CliRunner()


def _entry(cache: Cache, stage: str, sid: str, key: str, nbytes: int, age_s: float = 0.0):
    e = cache.write(
        stage, sid, key, lambda d: (d / "artifact.npz").write_bytes(b"x" * nbytes), {"inputs": {}}
    )
    t = time.time() - age_s
    os.utime(e.path / "meta.json", (t, t))
    return e


@pytest.fixture
def tiny_manifest(tmp_path):
    from headprep.scan.manifest import glob_manifest, write_manifest

    data = tmp_path / "data"
    data.mkdir()
    for name in ("a", "b"):
        trimesh.creation.icosphere(subdivisions=1).export(data / f"{name}.obj")
    m = glob_manifest(data, "*.obj", "m", False, "", "")
    write_manifest(m.rows, tmp_path / "m.csv", data)
    return tmp_path / "m.csv"


def test_footprint_per_stage_and_scan(tmp_cache):
    c = Cache(tmp_cache)
    _entry(c, "render", "a", "ab" * 32, 1_000_000, age_s=100)  # an old key of scan a
    _entry(c, "render", "a", "cd" * 32, 2_000_000)  # its newest
    _entry(c, "render", "b", "cd" * 32, 4_000_000)
    _entry(c, "sample", "a", "ef" * 32, 500_000)
    (c.scan_dir("render", "a") / ".tmp-x-1-aa").mkdir()
    (c.scan_dir("render", "a") / ".tmp-x-1-aa" / "artifact.npz").write_bytes(b"y" * 300)
    u = disk_usage(tmp_cache)
    by = {s.stage: s for s in u.stages}
    assert list(by)[:2] == ["clean", "render"] and by["clean"].entries == 0 and by["clean"].per_scan is None
    r = by["render"]
    assert r.entries == 3 and len(r.newest) == 2
    assert abs(r.bytes - 7_000_000) < 5000  # + meta.json
    assert abs(r.per_scan - 3_000_000) < 5000  # newest of a (2 MB) and b (4 MB)
    assert u.leftovers == 1 and u.leftover_bytes == 300
    res = RUNNER.invoke(app, ["cache", "du", "--cache", str(tmp_cache)])
    assert res.exit_code == 0, res.output
    line = next(x for x in res.output.splitlines() if "render" in x)
    assert "3" in line and "7.00" in line and "3.00" in line
    assert "leftovers (.tmp-/.trash-/.corrupt-): 1" in res.output


def test_with_a_manifest_referenced_entries_and_the_projection(tmp_cache, tiny_manifest):
    from headprep.pipeline.config import load_config
    from headprep.pipeline.runner import stage_keys
    from headprep.scan.manifest import read_manifest

    m = read_manifest(tiny_manifest)
    cfg = load_config(None)
    c = Cache(tmp_cache)
    for row, size in zip(m.sorted_rows(), (1_000_000, 3_000_000)):
        key = stage_keys("render", row, cfg, m.root)["render"]
        _entry(c, "render", row.scan_id, key, size)
    _entry(c, "render", "a", "ab" * 32, 9_000_000)  # not referenced (another config's key)
    u = disk_usage(tmp_cache, cfg, m)
    r = next(s for s in u.stages if s.stage == "render")
    assert u.manifest_rows == 2 and len(r.referenced) == 2
    assert abs(r.per_scan - 2_000_000) < 5000  # the referenced entries, not the newest
    res = RUNNER.invoke(app, ["cache", "du", "--cache", str(tmp_cache), "--manifest", str(tiny_manifest)])
    assert res.exit_code == 0, res.output
    assert "need for 2 scans" in res.output and "(estimate)" in res.output  # stages not run yet
    assert "not referenced by this manifest + config: 9.00 MB" in res.output


def test_no_cache_folder_is_e902(tmp_path):
    res = RUNNER.invoke(app, ["cache", "du", "--cache", str(tmp_path / "nope")])
    assert res.exit_code == 2 and "E902" in res.output
