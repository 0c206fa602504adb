"""``headprep import ganhead-fits`` and ``evaluate --compare-fits`` (headprep.export.import_fits).

The world: three demo scans (mm, textured OBJ) whose *own* fit-flame entries are their
true FLAME parameters, written under the config's own keys (no render / landmarks / fit
run), then the ``sample`` stage and ``headprep export ganhead``. The exporter's pkls (with
the ``<id>.obj`` copy beside them) are imported back and compared with the own fits.
"""

import dataclasses
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from headprep.cache import Cache, load_output
from headprep.cli import app
from headprep.export.import_fits import import_ganhead_fits, is_imported, with_import
from headprep.fit.ganhead_params import load_ganhead_pkl, save_ganhead_pkl, to_ganhead
from headprep.flame.source import get_flame
from headprep.infer.compare_fits import compare_fits
from headprep.pipeline.config import load_config
from headprep.pipeline.executors import make_executor
from headprep.pipeline.runner import _load_row, run_pipeline, select_rows, stage_keys
from headprep.scan.manifest import read_manifest
from headprep.stages.fit_flame import Output

ROUND_TRIP_MM = 1e-5  # the round-trip bound, millimetres (FLAME frame of the own fit)
PRESET = Path(__file__).resolve().parents[2] / "pipelines" / "demo.toml"
SMALL = """
[sample]
n_near_face = 1500
n_near_rest = 500
n_uniform = 1000
n_surface = 2000
n_views = 2
view_size = 16
qa_slice_size = 8
"""


@dataclasses.dataclass
class World:
    root: Path
    manifest: object
    rows: list
    cache: Path
    toml: Path
    cfg: object
    flame: object
    export: Path


def true_fit(flame, truth_path: Path) -> Output:
    """A fit-flame Output holding a demo scan's true parameters."""
    gt = np.load(truth_path)
    names = ("global_orient", "neck_pose", "jaw_pose", "leye_pose", "reye_pose")
    T = np.linalg.inv(gt["T_flame_to_scan"])
    kw = dict(
        betas=gt["betas"], expression=gt["expression"], **{n: gt[n] for n in names}, transl=gt["transl"]
    )
    stub = Output(
        **kw,
        scale=float(np.cbrt(np.linalg.det(T[:3, :3]))),
        T_scan_to_flame=T,
        vertices=np.zeros((flame.n_vertices, 3)),
        faces=np.asarray(flame.faces, np.int64),
        lmk_residual_mm=np.zeros(68),
        lmk_rms_mm=0.0,
        s2m_median_mm=0.0,
        s2m_p90_mm=0.0,
        face_coverage=1.0,
        iterations=(1,),
        unit_source="declared",
        flags=(),
        plausible=True,
    )
    import torch

    with torch.no_grad():
        verts = flame.layer()(stub.params())["vertices"][0].numpy()
    return dataclasses.replace(stub, vertices=verts)


@pytest.fixture(scope="module")
def world(demo_data, tmp_path_factory) -> World:
    from headprep.export.run import export_ganhead

    base = tmp_path_factory.mktemp("import")
    toml = base / "small.toml"
    toml.write_text(PRESET.read_text() + SMALL)
    cfg = load_config(toml)
    manifest = read_manifest(demo_data / "manifest.csv")
    rows = select_rows(manifest)
    flame = get_flame(cfg.flame)
    cache_root = base / "cache"
    cache = Cache(cache_root)
    for row in rows:
        key = stage_keys("fit-flame", row, cfg, manifest.root)["fit-flame"]
        out = true_fit(flame, demo_data / "ground_truth" / f"{row.scan_id}.npz")
        cache.write(
            "fit-flame", row.scan_id, key, out.save, {"inputs": {}, "stage_version": 1, "warnings": []}
        )
    with make_executor("local", 1) as ex:
        sums = run_pipeline(["sample"], cfg, manifest, cache_root, executor=ex, rows=rows)
    assert all(s.ok for s in sums), [s.failed for s in sums]
    export = base / "export"
    res = export_ganhead(
        cfg, manifest, cache_root, rows, export, splits=("train", "test"), allow_standin=True
    )
    assert len(res.done) == len(rows) and not res.failed
    return World(demo_data, manifest, rows, cache_root, toml, cfg, flame, export)


def own_entry(w: World, row):
    key = stage_keys("fit-flame", row, w.cfg, w.manifest.root)["fit-flame"]
    return Cache(w.cache).lookup("fit-flame", row.scan_id, key)


def test_round_trip_through_the_exporter(world):
    """export ganhead -> import ganhead-fits: every vertex within 1e-5 mm of the own fit."""
    w = world
    res = import_ganhead_fits(w.cfg, w.manifest, w.cache, w.rows, w.export)
    assert not res.failed and not res.missing and not res.unmatched
    assert [r["scan_frame"] for r in res.done] == ["beside"] * len(w.rows)
    cmp = compare_fits(with_import(w.cfg, w.export), w.manifest, w.cache, w.rows, flame=w.flame)
    assert [r.scan_id for r in cmp.rows] == [r.scan_id for r in w.rows] and not cmp.skipped
    for r in cmp.rows:
        assert r.max_mm <= ROUND_TRIP_MM, (r.scan_id, r.max_mm)
        np.testing.assert_allclose(r.scale_ratio, 1.0, rtol=0, atol=1e-9)
    # the parameters come back exactly (the export's copy makes the pkl's pose the fit's own)
    cache = Cache(w.cache)
    for row, done in zip(w.rows, res.done, strict=True):
        imp = load_output(cache.lookup("fit-flame", row.scan_id, done["key"]), Output)
        own = load_output(own_entry(w, row), Output)
        for name in (
            "betas",
            "expression",
            "global_orient",
            "neck_pose",
            "jaw_pose",
            "leye_pose",
            "reye_pose",
        ):
            np.testing.assert_allclose(getattr(imp, name), getattr(own, name), rtol=0, atol=1e-12)
        assert imp.unit_source == "imported" and imp.plausible and imp.flags == ()
        assert np.isnan(imp.lmk_rms_mm) and imp.s2m_median_mm < 1.0  # truth: on the scan
        assert is_imported(cache.lookup("fit-flame", row.scan_id, done["key"]).path)
        assert not is_imported(own_entry(w, row).path)
    # a second import finds them all
    again = import_ganhead_fits(w.cfg, w.manifest, w.cache, w.rows, w.export)
    assert [r["status"] for r in again.done] == ["cached"] * len(w.rows)


def test_manifest_frame_reads_raw_numbers(world, tmp_path):
    """An authors'-style pkl of the manifest's own mm scan (raw numbers: scale ~ 1000 absorbs
    the unit), no mesh beside it: the 'auto' frame reads it against the manifest scan."""
    w = world
    row = w.rows[0]
    own = load_output(own_entry(w, row), Output)
    scan = _load_row(row, w.manifest.root)
    d = to_ganhead(own, w.flame, dataclasses.replace(scan, unit="m"))  # u = 1: raw numbers
    assert d["scale"][0] > 500
    save_ganhead_pkl(tmp_path / f"{row.scan_id}_flame.pkl", d)
    cache = tmp_path / "cache"
    shutil.copytree(w.cache, cache)
    res = import_ganhead_fits(w.cfg, w.manifest, cache, [row], tmp_path)
    assert [r["scan_frame"] for r in res.done] == ["manifest"] and not res.failed
    cmp = compare_fits(with_import(w.cfg, tmp_path), w.manifest, cache, [row], flame=w.flame)
    assert cmp.rows[0].max_mm <= ROUND_TRIP_MM


def test_imported_entries_feed_sample_skin_targets_and_train(world, tmp_path):
    """With fit_import.source = 'imported' the downstream keys follow the import's key,
    the runner never fits, and training's dataset reads the imported entries."""
    from types import SimpleNamespace

    from headprep.train.data_sources import cache_dataset

    w = world
    import_ganhead_fits(w.cfg, w.manifest, w.cache, w.rows, w.export)
    cfg = with_import(w.cfg, w.export)
    row = w.rows[0]
    keys = stage_keys("skin-targets", row, cfg, w.manifest.root)
    own = stage_keys("skin-targets", row, w.cfg, w.manifest.root)
    assert not {"render", "landmarks"} & set(keys)  # the import's key holds no landmarks
    assert keys["fit-flame"] != own["fit-flame"] and keys["sample"] != own["sample"]
    with make_executor("local", 1) as ex:
        sums = run_pipeline(
            ["fit-flame", "sample", "skin-targets"], cfg, w.manifest, w.cache, executor=ex, rows=w.rows
        )
    got = {s.stage: (s.computed, s.cached, len(s.failed)) for s in sums}  # (+ implicit stages)
    assert [got[s] for s in ("fit-flame", "sample", "skin-targets")] == [(0, 3, 0), (3, 0, 0), (3, 0, 0)], got
    cache = Cache(w.cache)
    meta = cache.read_meta(cache.lookup("sample", row.scan_id, keys["sample"]))
    assert meta["inputs"] == {"fit-flame": keys["fit-flame"]}
    toml = tmp_path / "imported.toml"
    toml.write_text(w.toml.read_text() + f'\n[fit_import]\nsource = "imported"\ndir = "{w.export}"\n')
    data = SimpleNamespace(
        manifest=str(w.root / "manifest.csv"),
        root=None,
        splits=("train",),
        cache_dir=str(w.cache),
        pipeline=str(toml),
        max_cached_scans=1,
    )
    ds = cache_dataset(
        SimpleNamespace(data=data, train=SimpleNamespace(points_near=8, points_uniform=8)), w.flame, True
    )
    train_rows = [r for r in w.rows if r.split == "train"]
    for r, k in zip(train_rows, ds.source_keys, strict=True):
        want = stage_keys("skin-targets", r, cfg, w.manifest.root)
        assert f"fit-flame:{want['fit-flame']}" in k and f"sample:{want['sample']}" in k


def test_key_depends_on_pkl_bytes_not_landmarks(world, tmp_path):
    w = world
    row = w.rows[0]
    folder = tmp_path / "fits"
    shutil.copytree(w.export / row.scan_id, folder / row.scan_id)
    cfg = with_import(w.cfg, folder)
    k0 = stage_keys("fit-flame", row, cfg, w.manifest.root)["fit-flame"]
    assert k0 == stage_keys("fit-flame", row, with_import(w.cfg, w.export), w.manifest.root)["fit-flame"]
    other = load_config(w.toml, ["landmarks.upsample=0", "fit_flame.w_shape=1e-6"])
    assert stage_keys("fit-flame", row, with_import(other, folder), w.manifest.root)["fit-flame"] == k0
    assert stage_keys("fit-flame", row, other, w.manifest.root)["fit-flame"] != own_entry(w, row).key
    pkl = folder / row.scan_id / f"{row.scan_id}_flame.pkl"
    d = load_ganhead_pkl(pkl)
    pkl.write_bytes(pickle.dumps(d, protocol=2))  # same values, other bytes
    assert stage_keys("fit-flame", row, cfg, w.manifest.root)["fit-flame"] != k0
    manifest_frame = load_config(w.toml, ["fit_import.scan_frame=manifest"])
    assert (
        stage_keys("fit-flame", row, with_import(manifest_frame, w.export), w.manifest.root)["fit-flame"]
        != k0
    )


def _fail_code(w, folder, rows=None, cfg=None, cache=None):
    res = import_ganhead_fits(cfg or w.cfg, w.manifest, cache or w.cache, rows or w.rows[:1], folder)
    assert len(res.failed) == 1, res
    return res.failed[0]


def _copy_one(w, tmp_path, name="fits"):
    row = w.rows[0]
    folder = tmp_path / name
    shutil.copytree(w.export / row.scan_id, folder / row.scan_id)
    return row, folder, folder / row.scan_id / f"{row.scan_id}_flame.pkl"


def test_unsafe_pickle_is_refused_naming_the_file(world, tmp_path):
    w = world
    row, folder, pkl = _copy_one(w, tmp_path)
    marker = tmp_path / "ran"

    class Evil:
        def __reduce__(self):
            return (Path.touch, (marker,))

    pkl.write_bytes(pickle.dumps({"scale": Evil()}))
    f = _fail_code(w, folder, cache=tmp_path / "c")
    assert f["code"] == "E632" and str(pkl) in f["message"] and "refusing" in f["message"]
    assert not marker.exists()


@pytest.mark.parametrize(
    "change, words",
    [
        (lambda d: d.pop("betas"), "no 'betas'"),
        (lambda d: d.update(pose=np.zeros(12)), "'pose' has 12 values, expected 15"),
        (lambda d: d.update(scale=np.zeros(1)), "scale 0 is not positive"),
        (lambda d: d.update(transl=np.full((1, 3), np.nan)), "NaN"),
        (lambda d: d.update(betas="x"), "not numeric"),
    ],
)
def test_malformed_pkl_is_e633(world, tmp_path, change, words):
    w = world
    row, folder, pkl = _copy_one(w, tmp_path)
    d = load_ganhead_pkl(pkl)
    change(d)
    pkl.write_bytes(pickle.dumps(d))
    f = _fail_code(w, folder, cache=tmp_path / "c")
    assert f["code"] == "E633" and str(pkl) in f["message"] and words in f["message"], f


def test_wrong_frame_and_wrong_mesh(world, tmp_path):
    w = world
    row, folder, pkl = _copy_one(w, tmp_path)
    f = _fail_code(
        w, folder, cfg=load_config(w.toml, ["fit_import.scan_frame=manifest"]), cache=tmp_path / "c"
    )
    assert f["code"] == "E634" and "scan_frame" in f["hint"]
    other = w.rows[1].scan_id  # another scan's exported copy beside this pkl
    shutil.copy(w.export / other / f"{other}.obj", folder / row.scan_id / f"{row.scan_id}.obj")
    f = _fail_code(w, folder, cache=tmp_path / "c2")
    assert f["code"] == "E635" and f"{row.scan_id}.obj" in f["message"]


def test_missing_pkl_and_not_imported(world, tmp_path):
    w = world
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(Exception) as exc:
        import_ganhead_fits(w.cfg, w.manifest, w.cache, w.rows, empty)
    assert getattr(exc.value, "code", None) == "E631"
    row, folder, _ = _copy_one(w, tmp_path)
    cfg = with_import(w.cfg, folder)
    with pytest.raises(Exception) as exc:
        stage_keys("sample", w.rows[1], cfg, w.manifest.root)
    assert exc.value.code == "E631" and f"{w.rows[1].scan_id}_flame.pkl" in exc.value.message
    with pytest.raises(Exception) as exc:
        stage_keys("sample", row, with_import(w.cfg), w.manifest.root)  # no dir
    assert exc.value.code == "E402"
    with make_executor("local", 1) as ex:  # not imported into this cache: E636, never a fit
        sums = run_pipeline(["fit-flame"], cfg, w.manifest, tmp_path / "c", executor=ex, rows=[row])
    (s,) = [s for s in sums if s.stage == "fit-flame"]  # (after any implicit stage)
    assert s.failed[0]["code"] == "E636" and "headprep import ganhead-fits" in s.failed[0]["hint"]


def test_cli_import_and_compare_fits(world, tmp_path):
    w = world
    runner = CliRunner()
    cache = tmp_path / "cache"
    shutil.copytree(w.cache, cache)
    common = ["-c", str(w.toml), "-m", str(w.root / "manifest.csv"), "--cache", str(cache)]
    r = runner.invoke(app, ["import", "ganhead-fits", str(w.export), *common])
    assert r.exit_code == 0, r.output
    assert "fit_import.source=imported" in r.output and "(beside)" in r.output
    r = runner.invoke(app, ["evaluate", *common, "--compare-fits", "--out", str(tmp_path / "ev")])
    assert r.exit_code == 0, r.output
    assert "Imported vs own FLAME fits" in r.output and (tmp_path / "ev" / "compare_fits.csv").is_file()
    r = runner.invoke(app, ["import", "ganhead-fits", str(tmp_path / "nowhere"), *common])
    assert r.exit_code == 1 and "[E631]" in r.output


def test_pkl_with_torch_tensors_reads_without_torch_globals(tmp_path):
    """The reference's own loaders pass the values to torch.Tensor: a pkl holding torch
    tensors (and (1, 1) / (1, 150) shapes) reads through the restricted unpickler."""
    import torch

    from headprep.fit.ganhead_params import check_params

    d = {
        "scale": torch.full((1, 1), 2.0),
        "transl": torch.zeros(1, 3),
        "pose": torch.arange(15, dtype=torch.float32),
        "betas": torch.ones(1, 150, dtype=torch.float64),
    }
    path = tmp_path / "s_flame.pkl"
    path.write_bytes(pickle.dumps(d))
    got = check_params(load_ganhead_pkl(path), path)
    assert got["scale"].tolist() == [2.0] and got["pose"].tolist() == list(range(15))
    assert got["betas"].shape == (150,) and got["transl"].shape == (3,)
