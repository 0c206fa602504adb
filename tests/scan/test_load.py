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


@pytest.mark.parametrize(
    "faces,ok",
    [
        ("f 1 2 3\nf 3 2 4\n", True),
        ("f 1/1/1 2/2/2 3/3/3\nf -1 -2 -3\n", True),
        ("f 1//7 2//7 4//7\nusemtl m\nf 1 2 3 \r\n", True),  # a non-face line among the faces
        ("f 1 2 3\n\n", True),
        ("f 1 2 5\n", False),  # past the 4 vertices
        ("f 1 2 0\n", False),
        ("f 1 2 -0\n", False),
        ("f 1 2 -5\n", False),
        ("f 1 2 /3\n", False),  # no vertex index
        ("f 1 2 x\n", False),
        ("f 1 2 3-\n", False),
        ("f 1 2 --1\n", False),  # int() refuses it: a coded E103, not a ValueError
        ("f 1 2 1-2\n", False),
        ("f 1 2 -\n", False),
        ("f 1 2 +3\n", False),
        ("f 1 2 3 # a comment\n", False),
        ("f 1 2 3\n  f 1 2 9\n", False),  # indented: the line check reads it
        ("f 1 2 3\nv 0 0 1\nf 5 1 2\n", False),  # a vertex after a face: per-line counts
    ],
)
def test_obj_precheck_fast_path_agrees_with_the_line_check(tmp_path, faces, ok):
    """The vectorised check vouches for a file only where the line-by-line check finds
    nothing; where it does not vouch, that check runs and names the fault."""
    from headprep.scan import load

    data = ("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\n" + faces).encode()
    assert load._obj_refs_ok(data) is ok
    p = tmp_path / "s.obj"
    p.write_bytes(data)
    try:
        load._precheck_obj_lines(data, p, "s")
        line_ok = True
    except InputError as e:
        line_ok = False
        assert e.code in ("E103", "E105") and "s.obj" in e.message
    # The one file here that the line check accepts and the fast pass leaves to it: a
    # vertex after a face (vertex 5 exists when its face comes).
    assert line_ok == (ok or faces.startswith("f 1 2 3\nv"))


def test_obj_precheck_fast_path_on_a_large_file_in_chunks(tmp_path, monkeypatch):
    """Face indices split into several chunks give the same verdict as one pass."""
    from headprep.scan import load

    rng = np.random.default_rng(0)
    n_v, n_f = 500, 4000
    lines = [f"v {x:.3f} {y:.3f} {z:.3f}" for x, y, z in rng.random((n_v, 3))]
    faces = rng.integers(1, n_v + 1, (n_f, 3))
    lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in faces]
    data = ("\n".join(lines) + "\n").encode()
    monkeypatch.setattr(load, "_CHUNK", 1000)
    assert load._obj_refs_ok(data)
    bad = data.replace(f"f {faces[-7, 0]}/".encode(), f"f {n_v + 1}/".encode())
    assert not load._obj_refs_ok(bad)


def test_obj_precheck_fast_path_never_vouches_for_a_file_the_line_check_refuses(tmp_path):
    """Seeded fuzz over face tokens and line layouts: whenever the vectorised pass says
    the references are fine, the line-by-line check finds nothing either."""
    from headprep.scan import load

    rng = np.random.default_rng(0)
    tokens = ["1", "2", "3", "4", "-1", "-4", "5", "0", "-0", "-5", "2/3", "3//1", "4/4/4", "/2", "x", "3-"]
    tokens += ["+2", "#", "1-2", "--1", "007", "\t2", "2\r"]
    layouts = ["", "  ", "\t", "\n", "# c\n", "usemtl m\n", "v 0 0 2\n"]
    vouched = 0
    for case in range(400):
        lines = ["v 0 0 0", "v 1 0 0", "v 0 1 0", "v 1 1 0"]
        for _ in range(int(rng.integers(1, 6))):
            pre = layouts[int(rng.integers(len(layouts)))] if rng.random() < 0.3 else ""
            picks = rng.integers(len(tokens), size=int(rng.integers(2, 5)))
            lines.append(pre + "f " + " ".join(tokens[i] for i in picks))
        data = ("\n".join(lines) + ("\n" if rng.random() < 0.5 else "")).encode()
        p = tmp_path / f"f{case}.obj"
        p.write_bytes(data)
        if load._obj_refs_ok(data):
            vouched += 1
            load._precheck_obj_lines(data, p, "s")  # must not raise
    assert vouched >= 10  # the pass does vouch for the plain ones (16 of the 400 here)
