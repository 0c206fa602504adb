import pytest

from headprep.errors import InputError
from headprep.scan.manifest import faceverse_manifest, glob_manifest, read_manifest, write_manifest


def _faceverse_tree(root, subjects, expressions):
    for s in subjects:
        for e in expressions:
            sid = f"{s:03d}_{e:02d}"
            d = root / sid
            d.mkdir(parents=True)
            (d / f"{sid}.obj").write_text("v 0 0 0\n")
            (d / f"{sid}.jpg").write_bytes(b"jpg")


def test_faceverse_excludes_subject_101(tmp_path):
    # GANHead: 110 subjects x 21 expressions = 2,310 scans, 2,289 without subject 101.
    _faceverse_tree(tmp_path, range(1, 111), range(1, 22))
    m = faceverse_manifest(tmp_path)
    assert len(m.rows) == 2310
    train = [r for r in m.rows if r.split == "train"]
    assert len(train) == 2289
    assert not any(r.subject == "101" for r in train)
    r = next(r for r in m.rows if r.scan_id == "007_13")
    assert (r.subject, r.expression, r.mesh, r.texture) == (
        "007",
        "13",
        "007_13/007_13.obj",
        "007_13/007_13.jpg",
    )


def test_manifest_round_trip_with_root_line(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    (data / "a.obj").write_text("v 0 0 0\n")
    m = glob_manifest(data, "*.obj", unit="mm")
    above = tmp_path / "m.csv"  # the root lies inside the manifest's folder: the line narrows it
    write_manifest(m.rows, above, data)
    back = read_manifest(above)
    assert back.rows == m.rows
    assert back.root.resolve() == data.resolve()
    assert back.resolve(back.rows[0]).resolve() == (data / "a.obj").resolve()
    out = tmp_path / "elsewhere" / "m.csv"  # outside the root: --root must confirm the line
    write_manifest(m.rows, out, data)
    back = read_manifest(out, data)
    assert back.rows == m.rows and back.root.resolve() == data.resolve()


@pytest.mark.parametrize("bad", ["../outside.obj", "/etc/passwd", "link/x.obj"])
def test_paths_escaping_root_are_refused(tmp_path, bad):
    root = tmp_path / "root"
    root.mkdir()
    (tmp_path / "outside").mkdir()
    (root / "link").symlink_to(tmp_path / "outside")
    (tmp_path / "m.csv").write_text(f"scan_id,mesh,unit\ns1,{bad},mm\n")
    m = read_manifest(tmp_path / "m.csv", root)
    with pytest.raises(InputError) as e:
        m.resolve(m.rows[0])
    assert e.value.code == "E111" and "s1" in e.value.message


def test_malformed_manifests(tmp_path):
    p = tmp_path / "m.csv"
    p.write_text("scan_id,mesh,unit\ns1,a.obj,furlong\n")
    with pytest.raises(InputError) as e:
        read_manifest(p)
    assert e.value.code == "E112"
    p.write_text("scan_id,mesh\ns1,a.obj\ns1,b.obj\n")
    with pytest.raises(InputError, match="duplicate"):
        read_manifest(p)
    p.write_text("mesh\na.obj\n")
    with pytest.raises(InputError, match="missing column"):
        read_manifest(p)
