"""clean in the pipeline: a demo scan with debris, duplicated vertices, a non-manifold fan and
a 2 cm hole fits FLAME within 0.3 mm (median over the FLAME face) of the clean scan's fit; a
file with two heads fails the clean stage with E641 in the run summary; stage commands clean
first; an untouched scan gives every later stage the bytes it gets with clean switched off."""

from pathlib import Path

import numpy as np
import pytest
from clean_cases import add_debris, add_fan, add_unreferenced, duplicate_vertices, punch_hole, second_head

from headprep.cache import Cache, load_output
from headprep.demo.build import write_textured_obj
from headprep.pipeline.config import load_config
from headprep.pipeline.executors import InProcess
from headprep.pipeline.runner import run_pipeline, select_rows, stage_keys
from headprep.scan.load import read_scan
from headprep.scan.manifest import read_manifest
from headprep.stages import fit_flame, get_spec

MAX_FACE_MEDIAN_MM = 0.3
DEMO_TOML = Path(__file__).resolve().parents[2] / "pipelines" / "demo.toml"
ROW = "{sid},subject000,mouth_open,scans/{sid}/{sid}.obj,scans/{sid}/{sid}.png,mm,train,,demo,+y,+z"


def _write(scan, root, sid, png: bytes):
    d = root / "scans" / sid
    d.mkdir(parents=True)
    write_textured_obj(d / f"{sid}.obj", scan.vertices, scan.faces, scan.uv, png)


@pytest.fixture(scope="module")
def dirty_demo(tmp_path_factory):
    """The demo scan, its corrupted copy and a two-head file in one manifest."""
    from headprep.demo.build import build_demo

    root = tmp_path_factory.mktemp("clean_demo")
    build_demo(root, n_scans=1, seed=0)
    m = read_manifest(root / "manifest.csv")
    row = m.sorted_rows()[0]
    scan = read_scan(m.resolve(row), scan_id=row.scan_id, unit="mm", texture_path=m.resolve(row, "texture"))
    png = m.resolve(row, "texture").read_bytes()
    truth = np.load(root / "ground_truth" / f"{row.scan_id}.npz")["landmarks3d"]
    V = scan.vertices
    forehead = 0.5 * (truth[19] + truth[24]) + np.array([0.0, 30.0, 0.0])  # above the brows
    forehead = V[np.argmin(np.linalg.norm(V - forehead, axis=1))]
    dirty = punch_hole(scan, forehead, 10.0)  # 2 cm across
    dirty = add_debris(dirty, np.array([[150.0, 60, 40], [-140, 20, 60], [0, 150, 80], [90, -60, 120]]), 2.0)
    dirty, n_dup = duplicate_vertices(dirty, 300, np.random.default_rng(0))
    dirty = add_unreferenced(dirty, 7)
    dirty, _ = add_fan(dirty, V[np.argmin(V[:, 2])])  # at the back of the head
    _write(dirty, root, "dirty", png)
    _write(second_head(scan, np.array([450.0, 0.0, 0.0])), root, "twoheads", png)
    text = (root / "manifest.csv").read_text().rstrip("\n")
    rows = [ROW.format(sid=s) for s in ("dirty", "twoheads")]
    (root / "manifest.csv").write_text("\n".join([text, *rows]) + "\n")
    return root, row.scan_id, n_dup


@pytest.fixture(scope="module")
def fitted(dirty_demo, tmp_path_factory):
    root, sid, _ = dirty_demo
    cache = tmp_path_factory.mktemp("clean_cache")
    cfg = load_config(DEMO_TOML)
    m = read_manifest(root / "manifest.csv")
    rows = [r for r in select_rows(m) if r.scan_id in (sid, "dirty")]
    stages = ["render", "landmarks", "fit-flame"]  # clean comes first by itself
    summ = run_pipeline(stages, cfg, m, cache, executor=InProcess(), rows=rows)
    return cfg, m, cache, {s.stage: s for s in summ}


def _output(cfg, m, cache, stage, sid):
    row = next(r for r in m.rows if r.scan_id == sid)
    key = stage_keys(stage, row, cfg, m.root)[stage]
    return load_output(Cache(cache).require(stage, sid, key), get_spec(stage).output_cls)


def test_cleaned_dirty_scan_fits_like_the_clean_scan(dirty_demo, fitted):
    root, sid, n_dup = dirty_demo
    cfg, m, cache, summ = fitted
    assert list(summ) == ["clean", "render", "landmarks", "fit-flame"]
    assert all(s.ok and s.computed == 2 for s in summ.values())
    before, after = (_output(cfg, m, cache, "clean", s) for s in (sid, "dirty"))
    c, c0 = after.counts, before.counts
    assert c["components_removed"] >= c0["components_removed"] + 4  # the four balls
    assert c["duplicate_vertices"] == n_dup and c["non_manifold_faces"] >= 1
    assert c["holes_closed"] >= c0["holes_closed"] + 1  # the 2 cm hole (the demo's own small holes too)
    assert "dirty" in summ["clean"].qa and "holes closed" in summ["clean"].qa["dirty"]
    from headprep.pipeline.runner import _flame

    flame = _flame(cfg.flame.model_dump_json())
    face = np.asarray(flame.masks["face"])
    a, b = (_output(cfg, m, cache, "fit-flame", s) for s in (sid, "dirty"))
    assert isinstance(a, fit_flame.Output)
    d_mm = 1000.0 * np.linalg.norm(a.vertices[face] - b.vertices[face], axis=1)
    print(
        f"fit of the cleaned dirty scan vs the clean scan, FLAME face: median {np.median(d_mm):.3f} mm, "
        f"p90 {np.percentile(d_mm, 90):.3f} mm, max {d_mm.max():.3f} mm; clean counts {c}"
    )
    assert np.median(d_mm) <= MAX_FACE_MEDIAN_MM


def test_two_heads_fail_the_clean_stage_with_both_named(dirty_demo, tmp_path):
    root, _, _ = dirty_demo
    m = read_manifest(root / "manifest.csv")
    rows = [r for r in select_rows(m) if r.scan_id == "twoheads"]
    (summ,) = run_pipeline(
        ["clean"], load_config(None), m, tmp_path / "cache", executor=InProcess(), rows=rows
    )
    (f,) = summ.failed
    assert f["code"] == "E641" and f["scan_id"] == "twoheads" and "twoheads.obj" in f["message"]
    assert f["message"].count("component ") == 2 and "split the file" in f["hint"]


def test_an_untouched_scan_gives_the_later_stages_the_same_bytes(tmp_path):
    """The synthetic head needs no repair: with clean on, render and landmarks write exactly
    what they write with clean off (only their keys differ, through clean's)."""
    from headprep.demo.synthetic_head import astronaut_head

    scan, _ = astronaut_head(20_000)
    data = tmp_path / "data"
    (data / "scans" / "head").mkdir(parents=True)
    from headprep.demo.build import png_bytes

    write_textured_obj(
        data / "scans" / "head" / "head.obj", scan.vertices, scan.faces, scan.uv, png_bytes(scan.texture)
    )
    (data / "manifest.csv").write_text(
        "scan_id,mesh,texture,unit,up,forward\nhead,scans/head/head.obj,scans/head/head.png,mm,+y,+z\n"
    )
    m = read_manifest(data / "manifest.csv")
    files = {}
    for on in (True, False):
        cfg = load_config(None, [f"clean.enabled={str(on).lower()}", "render.backend=embree"])
        cache = tmp_path / f"cache-{on}"
        run_pipeline(["render", "landmarks"], cfg, m, cache, executor=InProcess(), rows=select_rows(m))
        clean_out = _output(cfg, m, cache, "clean", "head")
        assert not clean_out.changed
        for stage in ("render", "landmarks"):
            row = m.rows[0]
            entry = Cache(cache).require(stage, "head", stage_keys(stage, row, cfg, m.root)[stage])
            files[on, stage] = {p.name: p.read_bytes() for p in entry.path.iterdir() if p.name != "meta.json"}
    for stage in ("render", "landmarks"):
        assert files[True, stage] == files[False, stage], stage
