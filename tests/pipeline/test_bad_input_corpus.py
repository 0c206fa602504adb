"""The bad-input corpus (tests/data/make_bad.py) through the CLI: each case gets its coded
error or its documented graceful result, the batch carries on under --keep-going, and
nothing invalid enters the cache."""

import importlib.util
import json
import time
from pathlib import Path

import pytest
from robust_helpers import run_cli

pytestmark = pytest.mark.slow


def _make_bad():
    path = Path(__file__).resolve().parents[1] / "data" / "make_bad.py"
    spec = importlib.util.spec_from_file_location("make_bad", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    out = tmp_path_factory.mktemp("bad")
    expected = _make_bad().make_corpus(out)
    return out, expected


def test_bad_corpus_coded_errors_batch_goes_on_cache_clean(corpus, tmp_path):
    out, expected = corpus
    cache = tmp_path / "cache"
    res = run_cli(
        "run",
        "--manifest",
        str(out / "data" / "manifest.csv"),
        "--cache",
        str(cache),
        "--until",
        "landmarks",
        "--keep-going",
    )
    assert res.returncode == 1, res.stdout + res.stderr  # failures -> exit 1 even with --keep-going
    summary = json.loads(sorted((cache / "runs").glob("*.json"))[-1].read_text())
    by_stage = {s["stage"]: s for s in summary["stages"]}
    assert list(by_stage) == ["clean", "render", "landmarks"]  # the batch went on to the next stage
    for sid, exp in expected.items():
        stage = by_stage[exp["stage"]]
        fails = {f["scan_id"]: f for f in stage["failed"]}
        if "code" in exp:
            assert sid in fails, (sid, exp)
            assert fails[sid]["code"] == exp["code"], (sid, fails[sid])
            assert sid in fails[sid]["message"] and fails[sid]["hint"]
            # no committed artifact for a failed scan in that stage
            d = cache / exp["stage"] / sid
            committed = (
                [p for p in d.iterdir() if p.is_dir() and (p / "meta.json").is_file()] if d.is_dir() else []
            )
            assert committed == [], (sid, committed)
        else:
            assert sid not in fails
            warnings = stage["warnings"].get(sid, [])
            assert any(exp["ok"] in w for w in warnings), (sid, warnings)
    # the scans that failed in clean (their file cannot be loaded) or render are blocked (not
    # retried) in the later stages
    clean_failed = {f["scan_id"] for f in by_stage["clean"]["failed"]}
    render_failed = {f["scan_id"] for f in by_stage["render"]["failed"]}
    assert clean_failed <= set(by_stage["render"]["blocked"]) & set(by_stage["landmarks"]["blocked"])
    assert render_failed <= set(by_stage["landmarks"]["blocked"])
    # the secret file outside the root was never hashed into any key nor copied
    for p in cache.rglob("*"):
        if p.is_file():
            assert b"outside the root" not in p.read_bytes()


def test_flame_pickle_that_runs_code_is_refused(corpus, tmp_path):
    from headprep.errors import FlameFileError
    from headprep.flame.config import FlameConfig
    from headprep.flame.source import get_flame

    out, _ = corpus
    marker = out / "flame_evil" / "PWNED"
    with pytest.raises(FlameFileError) as e:
        get_flame(FlameConfig(source="files", dir=str(out / "flame_evil")))
    assert e.value.code == "E502" and "generic_model.pkl" in e.value.message
    assert not marker.exists()


def test_five_million_faces_load_and_render(tmp_path):
    import trimesh

    from headprep.pipeline.runner import _load_row
    from headprep.scan.manifest import ScanRow
    from headprep.stages import render

    s = trimesh.creation.icosphere(subdivisions=9, radius=0.1)  # 5,242,880 faces
    s.export(tmp_path / "big.ply")
    t0 = time.perf_counter()
    scan = _load_row(ScanRow("big", "big.ply", unit="m", up="+y", forward="+z"), tmp_path)
    t_load = time.perf_counter() - t0
    out = render.run(render.Config(yaws_deg=(0.0,), pitches_deg=()), {}, scan, rng=None, flame=None)
    t_render = time.perf_counter() - t0 - t_load
    print(f"5M faces: load {t_load:.1f} s, one view {t_render:.1f} s")
    assert len(scan.faces) == 5_242_880 and out.mask.any()
