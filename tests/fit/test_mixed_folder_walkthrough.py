"""Issue 12: the README's "Using it on your scans" walkthrough on a folder of mixed formats
and units, without any --unit: an OBJ in mm (texture), a PLY in cm (vertex colours) and a
GLB in metres whose node carries a rotation (so its axes are probed and its vertices are
read in the frame viewers show). `manifest glob` -> `run --until fit-flame` -> `status
--check`: every unit is found (snapped to the true one) and every fit is plausible."""

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from headprep.cli import app

pytestmark = pytest.mark.slow


def _load_demo(demo_data, sid):
    return trimesh.load(demo_data / "scans" / sid / f"{sid}.obj", process=False)


@pytest.fixture(scope="module")
def mixed(demo_data, tmp_path_factory):
    root = tmp_path_factory.mktemp("mixed")
    (root / "a").mkdir()
    src = demo_data / "scans" / "demo000"
    for p in src.iterdir():  # the OBJ as it comes (mm, MTL + PNG)
        (root / "a" / p.name).write_bytes(p.read_bytes())
    m = _load_demo(demo_data, "demo001")
    ply = trimesh.Trimesh(
        m.vertices * 0.1, m.faces, vertex_colors=m.visual.to_color().vertex_colors, process=False
    )
    (root / "b").mkdir()
    (root / "b" / "head_b.ply").write_bytes(trimesh.exchange.ply.export_ply(ply, encoding="binary"))
    g = _load_demo(demo_data, "demo002")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("x", -90, degrees=True).as_matrix()  # the file lies on its back
    raw = g.copy()
    raw.apply_scale(0.001)
    raw.apply_transform(np.linalg.inv(T))  # stored so that the node's T stands it up again
    scene = trimesh.Scene()
    scene.add_geometry(raw, node_name="head", transform=T)
    (root / "c.glb").write_bytes(scene.export(file_type="glb"))
    return root


def test_walkthrough_on_mixed_formats_without_unit(mixed, tmp_path):
    cli = CliRunner()
    man = tmp_path / "scans.csv"
    res = cli.invoke(app, ["manifest", "glob", str(mixed), "--out", str(man)])
    assert res.exit_code == 0, res.output
    text = man.read_text()
    assert "auto" in text and text.count("\n") >= 4
    cache = tmp_path / "cache"
    res = cli.invoke(
        app,
        [
            "run",
            "-m",
            str(man),
            "--root",
            str(mixed),
            "--cache",
            str(cache),
            "--until",
            "fit-flame",
            "-j",
            "2",
        ],
    )
    assert res.exit_code == 0, res.output
    from headprep.cache import Cache
    from headprep.stages import fit_flame, landmarks

    c = Cache(cache)
    want = {"a__demo000": "mm", "b__head_b": "cm", "c": "m"}
    for sid, unit in want.items():
        lm = landmarks.Output.load(c.latest("landmarks", sid).path)
        fit = fit_flame.Output.load(c.latest("fit-flame", sid).path)
        print(sid, lm.unit_choice.describe(), fit.flags, f"s2m {fit.s2m_median_mm:.2f} mm")
        assert lm.unit == unit and lm.unit_source == "snapped"
        assert fit.plausible and fit.s2m_median_mm < 1.5
    res = cli.invoke(app, ["status", "-m", str(man), "--root", str(mixed), "--cache", str(cache), "--check"])
    assert res.exit_code == 0, res.output
