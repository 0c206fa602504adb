"""``headprep export ganhead`` on a real cache: every file of the reference layout, and the
scan comes out upright and facing +z whatever its own orientation (the GANHead-oriented
copy + its pkl cancel the reference's y/z flip)."""

import pickle

import numpy as np
import pytest
from PIL import Image
from robust_helpers import run_cli

pytestmark = pytest.mark.slow


def test_export_ganhead_layout_and_upright(demo2, reference_cache, tmp_path):
    from headprep.config import load_config
    from headprep.fit.ganhead_params import ganhead_vertices
    from headprep.flame.source import get_flame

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
    )
    assert res.returncode == 0, res.stdout + res.stderr
    assert (out / "faceverse.csv").read_text().splitlines() == [
        "id,dataset",
        "demo000,faceverse",
        "demo001,faceverse",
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
        v = ganhead_vertices(params, flame)  # the reference's frame (metres)
        lmk = np.einsum("lk,lkd->ld", flame.lmk_bary, v[flame.faces[flame.lmk_faces]])
        assert lmk[36, 1] > lmk[8, 1] + 0.05  # eye corner well above the chin: upright
        assert lmk[30, 2] > lmk[36, 2]  # nose tip in front of the eye corner: facing +z
        assert (d / f"{sid}.obj").is_file()
