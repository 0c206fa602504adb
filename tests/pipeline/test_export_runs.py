"""``headprep export ganhead`` on a real cache: every file of the reference layout, and the
scan comes out upright and facing +z whatever its own orientation (the GANHead-oriented
copy + its pkl cancel the reference's y/z flip)."""

import json
import pickle

import numpy as np
import pytest
from PIL import Image
from robust_helpers import run_cli

pytestmark = pytest.mark.slow


def test_export_ganhead_layout_and_upright(demo2, reference_cache, tmp_path):
    from headprep.fit.ganhead_params import ganhead_vertices
    from headprep.flame.source import get_flame
    from headprep.pipeline.config import load_config

    out = tmp_path / "ganhead"
    res = run_cli(
        "export",
        "ganhead",
        "--config",
        "pipelines/demo.toml",
        "--manifest",
        str(demo2 / "manifest.csv"),
        "--cache",
        str(reference_cache),
        "--out",
        str(out),
        "--allow-standin",
    )
    assert res.returncode == 0, res.stdout + res.stderr
    assert (out / "faceverse.csv").read_text().splitlines() == [
        "id,dataset,flame_source,flame_model",
        "demo000,faceverse,standin,standin-seed0",
        "demo001,faceverse,standin,standin-seed0",
    ]
    flame = get_flame(load_config("pipelines/demo.toml").flame)
    for sid in ("demo000", "demo001"):
        d = out / sid
        with np.load(d / "occupancy.npz") as f:
            assert f["pts_d"].shape == (200000, 3) and f["occ_gt"].shape == (200000, 1)
            assert str(f["scan_name"]) == sid and f["flame_params"].shape == (169,)
        for k in range(9):
            assert Image.open(d / "multi_view_256" / f"{k:04d}_rgb.png").size == (256, 256)
        with open(d / f"{sid}_flame.pkl", "rb") as fh:
            params = pickle.load(fh)
        assert params["flame"] == {
            "source": "standin",
            "name": "standin-seed0",
        }  # stamped, beside the 4 arrays
        v = ganhead_vertices(params, flame)  # the reference's frame (metres)
        lmk = np.einsum("lk,lkd->ld", flame.lmk_bary, v[flame.faces[flame.lmk_faces]])
        assert lmk[36, 1] > lmk[8, 1] + 0.05  # eye corner well above the chin: upright
        assert lmk[30, 2] > lmk[36, 2]  # nose tip in front of the eye corner: facing +z
        assert (d / f"{sid}.obj").is_file()


def _flag_fit(cache, sid: str) -> None:
    """Rewrite ``sid``'s cached fit as implausible (same key, so the sample entry stays valid)."""
    import dataclasses

    from headprep.cache import Cache, load_output
    from headprep.stages import fit_flame

    c = Cache(cache)
    (entry_dir,) = [p for p in (cache / "fit-flame" / sid).iterdir() if p.is_dir() and p.name[0] != "."]
    entry = c.lookup("fit-flame", sid, json.loads((entry_dir / "meta.json").read_text())["key"])
    meta = {
        k: v
        for k, v in c.read_meta(entry).items()
        if k in ("inputs", "stage_version", "warnings", "computed_on", "flame")
    }
    fit = dataclasses.replace(load_output(entry, fit_flame.Output), plausible=False, flags=("lmk_rms_high",))
    c.write("fit-flame", sid, entry.key, fit.save, meta, replace=True)


def test_export_leaves_out_flagged_and_other_splits_and_refuses_the_standin(demo2, reference_cache, tmp_path):
    """The issue's 'Must show': one flagged train scan, one test-split scan, one clean train
    scan: only the clean one is exported, and the console says why the others are not."""
    import shutil

    cache = tmp_path / "cache"
    for stage in ("fit-flame", "sample"):  # all an export reads; the shared cache stays untouched
        shutil.copytree(reference_cache / stage, cache / stage)
    _flag_fit(cache, "demo001")
    lines = (demo2 / "manifest.csv").read_text().splitlines()
    demo000 = next(ln for ln in lines[1:] if ln.startswith("demo000,"))
    held_out = "demo009," + demo000.split(",", 1)[1].replace(",train,", ",test,")  # the same mesh, split test
    assert ",test," in held_out
    manifest = tmp_path / "m.csv"
    manifest.write_text("\n".join([f"#root={demo2}", *lines, held_out]) + "\n")
    args = ["export", "ganhead", "--config", "pipelines/demo.toml", "--manifest", str(manifest),
            "--root", str(demo2), "--cache", str(cache)]  # fmt: skip

    out = tmp_path / "refused"
    res = run_cli(*args, "--out", str(out))
    assert res.returncode == 1 and "[E684]" in res.stderr and "--allow-standin" in res.stderr, res.stderr
    assert not out.exists()  # refused before anything was written

    out = tmp_path / "ganhead"
    res = run_cli(*args, "--out", str(out), "--allow-standin")
    assert res.returncode == 0, res.stdout + res.stderr
    assert res.stderr.count("stand-in") == 1  # the one notice line
    said = " ".join(res.stdout.split())
    assert "exported 1 scans" in said
    assert (
        "left out 1 flagged (--include-flagged exports them): demo001 (flagged: implausible, lmk_rms_high)"
        in said
    )
    assert "left out 1 of split 'test' (--split test exports them): demo009" in said
    assert (out / "faceverse.csv").read_text().splitlines() == [
        "id,dataset,flame_source,flame_model",
        "demo000,faceverse,standin,standin-seed0",
    ]
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == ["demo000"]
    info = json.loads((out / "export_info.json").read_text())
    assert info["csvs"] == {"faceverse.csv": ["demo000"]}
    assert {d["scan_id"]: d["kind"] for d in info["left_out"]} == {"demo001": "flagged", "demo009": "split"}

    # asked for: the flagged fit too, and a val csv (empty: no val scan); the test scan stays out
    res = run_cli(*args, "--out", str(out), "--allow-standin", "--include-flagged", "--split", "train",
                  "--split", "val")  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    assert [ln.split(",")[0] for ln in (out / "faceverse.csv").read_text().splitlines()] == [
        "id", "demo000", "demo001"]  # fmt: skip
    assert (out / "faceverse_val.csv").read_text().splitlines() == ["id,dataset,flame_source,flame_model"]
    assert "left out 1 of split 'test'" in res.stdout and "left out 1 flagged" not in res.stdout
    # and back to the default: the val csv and the flagged scan's folder go again
    res = run_cli(*args, "--out", str(out), "--allow-standin")
    assert res.returncode == 0, res.stdout + res.stderr
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == [
        "demo000", "export_info.json", "faceverse.csv"]  # fmt: skip
