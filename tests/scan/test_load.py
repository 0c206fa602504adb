import numpy as np
import pytest
import trimesh

from headprep.errors import InputError
from headprep.scan.load import read_scan, sample_texture


def _write_obj(path, mesh):
    mesh.export(path)
    return path


def test_load_good_obj(tmp_path, icosphere):
    p = _write_obj(tmp_path / "s.obj", icosphere)
    s = read_scan(p, scan_id="s", unit="mm")
    assert s.vertices.shape == icosphere.vertices.shape and s.unit_to_m == 0.001


@pytest.mark.parametrize(
    "case,code",
    [
        ("missing", "E101"),
        ("empty", "E102"),
        ("truncated", "E103"),
        ("garbage", "E103"),
        ("nan", "E104"),
        ("past", "E105"),
        ("zero_area", "E106"),
        ("format", "E108"),
    ],
)
def test_bad_scans_get_coded_errors(tmp_path, icosphere, case, code):
    p = tmp_path / "bad.obj"
    if case == "empty":
        p.write_bytes(b"")
    elif case == "truncated":
        text = icosphere.export(file_type="obj")
        p.write_text(text[: len(text) // 2].rsplit("\n", 1)[0] + "\nf 1 2")
    elif case == "garbage":
        p.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    elif case == "nan":
        p = tmp_path / "bad.ply"
        m = icosphere.copy()
        v = m.vertices.copy()
        v[3] = np.nan
        trimesh.Trimesh(v, m.faces, process=False).export(p)
    elif case == "past":
        p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    elif case == "zero_area":
        p.write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")
    elif case == "format":
        p = tmp_path / "bad.xyz"
        p.write_text("0 0 0\n")
    with pytest.raises(InputError) as e:
        read_scan(p, scan_id="scan_42")
    assert e.value.code == code
    assert "scan_42" in e.value.message and str(p) in e.value.message
    assert e.value.hint


def test_sample_texture_matches_analytic_ramp():
    h, w = 64, 128
    # red = u, green = 1 - v at texel centres (row 0 = top = v 1)
    u = (np.arange(w) + 0.5) / w
    v = 1 - (np.arange(h) + 0.5) / h
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = np.round(u[None, :] * 255)
    img[..., 1] = np.round((1 - v[:, None]) * 255)
    q = np.random.default_rng(0).uniform(0.05, 0.95, (100, 2))
    c = sample_texture(img, q)
    np.testing.assert_allclose(c[:, 0], q[:, 0], rtol=0, atol=1.0 / 255 + 1e-9)
    np.testing.assert_allclose(c[:, 1], 1 - q[:, 1], rtol=0, atol=1.0 / 255 + 1e-9)


def test_mtl_texture_outside_root_is_never_read(tmp_path, icosphere):
    root = tmp_path / "root"
    root.mkdir()
    secret = tmp_path / "secret.png"
    secret.write_bytes(b"not read")
    m = icosphere.copy()
    obj = "mtllib s.mtl\nusemtl m\n" + "".join(f"v {x} {y} {z}\n" for x, y, z in m.vertices)
    obj += "".join("vt 0.5 0.5\n" for _ in m.vertices)
    obj += "".join(f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}\n" for a, b, c in m.faces)
    (root / "s.obj").write_text(obj)
    (root / "s.mtl").write_text("newmtl m\nmap_Kd ../secret.png\n")
    s = read_scan(root / "s.obj", scan_id="s", allowed_root=root)
    assert s.texture is None
    assert any("outside the dataset root" in w for w in s.warnings)


def test_texture_that_is_not_an_image_loads_untextured(tmp_path, icosphere):
    icosphere.export(tmp_path / "s.obj")
    (tmp_path / "tex.png").write_bytes(b"this is not a png")
    s = read_scan(tmp_path / "s.obj", scan_id="s", texture_path=tmp_path / "tex.png")
    assert s.texture is None and any("not an image" in w for w in s.warnings)
