"""``headprep generate``: meshes + turntables, determinism, interpolation endpoints, code sampling."""

import numpy as np
import trimesh
from typer.testing import CliRunner

import headprep.flame.source as source
from headprep.cli import app
from headprep.imaging.qa import read_png
from headprep.infer.avatars import Avatar, gaussian_rows, sample_avatars, training_avatar
from headprep.infer.generate import GenerateSettings, generate, write_avatar
from headprep.infer.meshes import GREY
from headprep.model.config import MeshConfig

MESH = MeshConfig(resolution=48, coarse_resolution=16)
SETTINGS = GenerateSettings(n=2, seed=7, mesh=MESH, views=2, size=64)
NORMAL_ATOL = 1e-5  # PLY normals are float32 unit vectors
STAT_ATOL = 0.05  # sample mean / covariance vs the table's, 20000 draws of O(1) values


def test_generate_writes_meshes_and_turntables(lm2, tmp_path):
    res = generate(lm2, SETTINGS, tmp_path)
    assert [a["name"] for a in res["avatars"]] == ["sample_000", "sample_001"]
    for a in res["avatars"]:
        d = tmp_path / a["name"]
        mesh = trimesh.load(d / "mesh.ply", process=False)
        assert len(mesh.vertices) == a["vertices"] > 500 and len(mesh.faces) == a["faces"]
        assert mesh.is_watertight
        np.testing.assert_allclose(np.linalg.norm(mesh.vertex_normals, axis=1), 1.0, rtol=0, atol=NORMAL_ATOL)
        colors = np.asarray(mesh.visual.vertex_colors)[:, :3]
        assert colors.std(0).min() > 5  # textured, not the grey fallback
        for k in range(2):
            img = read_png(d / f"turntable_{k:02d}.png")
            assert img.shape == (64, 128, 3)
            fg = (img < 250).any(-1)
            assert 0.1 < fg[:, :64].mean() < 0.9 and 0.1 < fg[:, 64:].mean() < 0.9  # a head, framed
        assert Avatar.load(d / "avatar.npz", lm2).name == "avatar"
    assert (tmp_path / "generate.json").is_file()


def test_same_seed_same_mesh_other_seed_other_mesh(lm2, tmp_path):
    generate(lm2, SETTINGS, tmp_path / "a")
    generate(lm2, SETTINGS, tmp_path / "b")
    other = GenerateSettings(n=1, seed=8, mesh=MESH, views=0)
    generate(lm2, other, tmp_path / "c")
    for f in ("mesh.ply", "avatar.npz"):
        a = (tmp_path / "a" / "sample_000" / f).read_bytes()
        assert a == (tmp_path / "b" / "sample_000" / f).read_bytes()
        assert a != (tmp_path / "c" / "sample_000" / f).read_bytes()


def test_interpolation_endpoints_are_the_training_scans(lm2, tmp_path):
    s = GenerateSettings(interpolate=("synth000", "synth001"), steps=3, mesh=MESH, views=0)
    res = generate(lm2, s, tmp_path / "interp")
    assert [a["name"] for a in res["avatars"]] == ["interp_000", "interp_001", "interp_002"]
    for name, scan in (("interp_000", "synth000"), ("interp_002", "synth001")):
        av = training_avatar(lm2, scan)
        write_avatar(lm2, av, tmp_path / scan, s)
        assert (tmp_path / "interp" / name / "mesh.ply").read_bytes() == (
            tmp_path / scan / "mesh.ply"
        ).read_bytes()
        got = Avatar.load(tmp_path / "interp" / name / "avatar.npz")
        for k in ("z_shape", "z_detail", "z_color", "betas"):
            assert np.array_equal(getattr(got, k), getattr(av, k)), k
    mid = (tmp_path / "interp" / "interp_001" / "mesh.ply").read_bytes()
    assert mid != (tmp_path / "synth000" / "mesh.ply").read_bytes()


def test_code_sampling_statistics(lm2):
    rng = np.random.default_rng(0)
    table = (
        rng.normal(size=(500, 4)) @ np.array([[1, 0.5, 0, 0], [0, 1, 0, 0], [0, 0, 2, 0], [0, 0, 0, 0.3]])
        + 1.0
    )
    draws = gaussian_rows(table, 20000, np.random.default_rng(1), 1.0, 2, 0.5)
    np.testing.assert_allclose(draws.mean(0), table.mean(0), rtol=0, atol=STAT_ATOL)
    np.testing.assert_allclose(np.cov(draws.T), np.cov(table.T), rtol=0, atol=4 * STAT_ATOL)
    few = gaussian_rows(table[:1], 20000, np.random.default_rng(1), 1.0, 2, 0.5)  # one row: N(0, sigma)
    np.testing.assert_allclose(few.std(0), 0.5, rtol=0, atol=STAT_ATOL)
    # two training scans: samples stay on the line through their codes
    avs = sample_avatars(lm2, 3, seed=0)
    a, b = (training_avatar(lm2, s) for s in ("synth000", "synth001"))
    d = (b.z_shape - a.z_shape) / np.linalg.norm(b.z_shape - a.z_shape)
    for av in avs:
        r = av.z_shape - a.z_shape
        np.testing.assert_allclose(r - (r @ d) * d, 0.0, rtol=0, atol=1e-5)


def test_stage1_checkpoint_gives_grey_geometry(lm1, tmp_path):
    res = generate(lm1, GenerateSettings(n=1, mesh=MESH, views=1, size=32), tmp_path)
    mesh = trimesh.load(tmp_path / "sample_000" / "mesh.ply", process=False)
    assert res["stage"] == 1 and len(mesh.faces) == res["avatars"][0]["faces"] > 0
    assert (np.asarray(mesh.visual.vertex_colors)[:, :3] == round(255 * GREY)).all()


def test_generate_cli(trained, tmp_path, monkeypatch):
    monkeypatch.setattr(source, "get_flame", lambda cfg: trained.flame)
    base = ["generate", "-k", str(trained.ckpt2), "--resolution", "32", "--views", "1", "--size", "32"]
    res = CliRunner().invoke(app, [*base, "--n", "1", "--out", str(tmp_path / "g"), "--device", "cpu"])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "g" / "sample_000" / "mesh.ply").is_file()
    res = CliRunner().invoke(app, [*base, "--interpolate", "synth000", "nope", "--out", str(tmp_path / "i")])
    assert res.exit_code == 1 and "[E718]" in res.output
    res = CliRunner().invoke(app, ["generate", "-k", str(tmp_path / "missing.pt")])
    assert res.exit_code == 1 and "[E712]" in res.output
