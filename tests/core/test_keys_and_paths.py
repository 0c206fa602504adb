"""Issue 15, classes 2 and 4: the scan key covers exactly the files the loader reads, the
manifest's sha256 is checked, scan ids are safe path components and ``#root=`` only narrows.

Small synthetic scans only (no stage runs)."""

import json

import numpy as np
import pytest
import trimesh
from PIL import Image

from headprep.errors import InputError
from headprep.pipeline.config import load_config
from headprep.pipeline.runner import scan_hash, stage_keys
from headprep.scan.load import file_sha256, read_scan, scan_inputs
from headprep.scan.manifest import (
    SCAN_ID_MAX,
    ScanRow,
    faceverse_manifest,
    glob_manifest,
    read_manifest,
    scan_id_problem,
    write_manifest,
)


def _png(path, value, size=8):
    Image.fromarray(np.full((size, size, 3), value, np.uint8)).save(path)


def _textured_obj(folder, mesh, *, header_lines=0, mtl="s.mtl", texture="tex.png", name="s.obj"):
    """An OBJ (``header_lines`` comment lines before ``mtllib``) + MTL + PNG texture."""
    folder.mkdir(parents=True, exist_ok=True)
    text = "".join(f"# exported by a scanner, comment line {i}\n" for i in range(header_lines))
    text += f"mtllib {mtl}\nusemtl skin\n"
    text += "".join(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in mesh.vertices)
    text += "".join(f"vt {0.5 + 0.4 * x:.6f} {0.5 + 0.4 * y:.6f}\n" for x, y, _ in mesh.vertices)
    text += "".join(f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}\n" for a, b, c in mesh.faces)
    (folder / name).write_text(text)
    (folder / mtl).write_text(f"newmtl skin\nKd 1 1 1\nmap_Kd {texture}\n")
    if texture:
        _png(folder / texture, 200)
    return folder / name


def _key(row, root):
    return stage_keys("render", row, load_config(None), root)["render"]


@pytest.mark.parametrize(
    "header_lines,texture", [(2500, "tex.png"), (0, "my texture.png"), (2500, "maps/my skin texture.png")]
)
def test_texture_the_loader_reads_is_in_the_key(tmp_path, icosphere, header_lines, texture):
    (tmp_path / "maps").mkdir()
    obj = _textured_obj(tmp_path, icosphere, header_lines=header_lines, texture=texture)
    scan = read_scan(obj, scan_id="s", allowed_root=tmp_path)
    assert scan.texture is not None and scan.texture[0, 0, 0] == 200  # it renders with its texture
    inputs = scan_inputs(obj, None, tmp_path)
    assert {f.name for f in inputs.files} == {"s.mtl", texture}
    assert set(scan.files) == {str(p) for p in inputs.paths}  # the key covers what the load read

    row = ScanRow(scan_id="s", mesh="s.obj")
    before = _key(row, tmp_path)
    assert _key(row, tmp_path) == before
    _png(tmp_path / texture, 90, size=16)  # edit the texture only
    after = _key(row, tmp_path)
    assert after != before
    (tmp_path / "s.mtl").write_text(f"newmtl skin\nKd 0.5 0.5 0.5\nmap_Kd {texture}\n")
    assert _key(row, tmp_path) != after  # and the MTL


def test_a_texture_that_appears_later_changes_the_key(tmp_path, icosphere):
    obj = _textured_obj(tmp_path, icosphere, texture="")
    (tmp_path / "s.mtl").write_text("newmtl skin\nmap_Kd later.png\n")
    row = ScanRow(scan_id="s", mesh="s.obj")
    before = scan_hash(row, tmp_path)
    assert read_scan(obj, allowed_root=tmp_path).texture is None
    _png(tmp_path / "later.png", 10)
    assert scan_hash(row, tmp_path) != before
    assert read_scan(obj, allowed_root=tmp_path).texture is not None


def test_manifest_texture_is_in_the_key_and_overrides_the_mtl(tmp_path, icosphere):
    _textured_obj(tmp_path / "meshes", icosphere)
    (tmp_path / "textures").mkdir()
    _png(tmp_path / "textures" / "s.png", 30)
    row = ScanRow(scan_id="s", mesh="meshes/s.obj", texture="textures/s.png")
    before = scan_hash(row, tmp_path)
    assert scan_hash(ScanRow(scan_id="s", mesh="meshes/s.obj"), tmp_path) != before
    scan = read_scan(
        tmp_path / "meshes/s.obj", texture_path=tmp_path / "textures/s.png", allowed_root=tmp_path
    )
    assert scan.texture[0, 0, 0] == 30 and str((tmp_path / "textures/s.png").resolve()) in scan.files
    _png(tmp_path / "textures" / "s.png", 31, size=12)
    assert scan_hash(row, tmp_path) != before


def test_files_outside_the_root_are_never_keyed_or_read(tmp_path, icosphere):
    root = tmp_path / "root"
    _textured_obj(root / "a", icosphere, texture="")
    (root / "a" / "s.mtl").write_text("newmtl skin\nmap_Kd ../../secret.png\n")
    _png(tmp_path / "secret.png", 1)
    (root / "a" / "link.png").symlink_to(tmp_path / "secret.png")
    _textured_obj(root / "b", icosphere, mtl="../../outside.mtl", texture="")
    (tmp_path / "outside.mtl").write_text("newmtl skin\nmap_Kd link.png\n")
    for sub in ("a", "b"):
        inputs = scan_inputs(root / sub / "s.obj", None, root)
        assert all(f.path.is_relative_to(root.resolve()) for f in inputs.files), sub
        assert inputs.refused, sub
        scan = read_scan(root / sub / "s.obj", allowed_root=root)
        assert scan.texture is None and any("outside the dataset root" in w for w in scan.warnings)
        assert all(p.startswith(str(root.resolve())) for p in scan.files)
    (root / "a" / "s.mtl").write_text("newmtl skin\nmap_Kd link.png\n")  # a symlink pointing out
    row = ScanRow(scan_id="a", mesh="a/s.obj")
    before = scan_hash(row, root)
    _png(tmp_path / "secret.png", 2, size=4)
    assert scan_hash(row, root) == before
    assert read_scan(root / "a" / "s.obj", allowed_root=root).texture is None


def test_loader_and_key_agree_on_ply_and_gltf(tmp_path, icosphere):
    n = len(icosphere.vertices)
    uv = np.c_[0.5 + 0.4 * icosphere.vertices[:, 0], 0.5 + 0.4 * icosphere.vertices[:, 1]]
    lines = ["ply", "format ascii 1.0", "comment TextureFile skin map.png", f"element vertex {n}"]
    lines += [f"property float {k}" for k in ("x", "y", "z", "s", "t")]
    lines += [f"element face {len(icosphere.faces)}", "property list uchar int vertex_indices", "end_header"]
    lines += [f"{x} {y} {z} {u} {v}" for (x, y, z), (u, v) in zip(icosphere.vertices, uv)]
    lines += [f"3 {a} {b} {c}" for a, b, c in icosphere.faces]
    (tmp_path / "p").mkdir()
    (tmp_path / "p" / "s.ply").write_text("\n".join(lines) + "\n")
    _png(tmp_path / "p" / "skin map.png", 120)

    mesh = icosphere.copy()
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.new("RGB", (4, 4)))
    files = mesh.export(file_type="gltf")
    tree = json.loads(files["model.gltf"])
    tree["images"] = [{"uri": "my tex.png"}]
    files["model.gltf"] = json.dumps(tree).encode()
    (tmp_path / "g").mkdir()
    for name, data in files.items():
        (tmp_path / "g" / ("s.gltf" if name == "model.gltf" else name)).write_bytes(data)
    _png(tmp_path / "g" / "my tex.png", 140)

    for mesh_path, value, texture in (
        (tmp_path / "p" / "s.ply", 120, "skin map.png"),
        (tmp_path / "g" / "s.gltf", 140, "my tex.png"),
    ):
        scan = read_scan(mesh_path, allowed_root=tmp_path)
        inputs = scan_inputs(mesh_path, None, tmp_path)
        assert scan.texture is not None and scan.texture[0, 0, 0] == value, mesh_path
        assert texture in {f.name for f in inputs.files}
        assert set(scan.files) == {str(p) for p in inputs.paths}, mesh_path
        assert not [w for w in scan.warnings if "not in the scan key" in w]


def test_manifest_sha256_is_checked(tmp_path, icosphere):
    obj = _textured_obj(tmp_path, icosphere)
    good = file_sha256(obj)
    (tmp_path / "m.csv").write_text(f"scan_id,mesh,sha256\ns1,s.obj,{good.upper()}\n")
    m = read_manifest(tmp_path / "m.csv")
    assert scan_hash(m.rows[0], m.root)  # match: fine (case does not matter)
    bad = "0" * 64
    (tmp_path / "m.csv").write_text(f"scan_id,mesh,sha256\ns1,s.obj,{bad}\n")
    m = read_manifest(tmp_path / "m.csv")
    with pytest.raises(InputError) as e:
        scan_hash(m.rows[0], m.root)
    msg = e.value.message
    assert e.value.code == "E113" and "s1" in msg and str(obj) in msg and good in msg and bad in msg
    assert "manifest" in e.value.hint
    (tmp_path / "m.csv").write_text("scan_id,mesh,sha256\ns1,s.obj,abc\n")
    with pytest.raises(InputError, match="64 hex") as e:
        read_manifest(tmp_path / "m.csv")
    assert e.value.code == "E112"


@pytest.mark.parametrize(
    "sid",
    ["..", ".", ".hidden", "a/b", "a\\b", "x" * 300, "x" * (SCAN_ID_MAX + 1), "caf\u00e9", "a b"],
)
def test_unsafe_scan_ids_are_refused_at_read(tmp_path, sid):
    (tmp_path / "m.csv").write_text(f"scan_id,mesh\nok_1,a.obj\n{sid},b.obj\n", encoding="utf-8")
    with pytest.raises(InputError) as e:
        read_manifest(tmp_path / "m.csv")
    assert e.value.code == "E112"
    assert "line 3" in e.value.message and repr(sid[:160]) in e.value.message
    assert e.value.hint


def test_safe_scan_ids_pass(tmp_path):
    ids = ["x" * SCAN_ID_MAX, "demo000", "007_13", "a.b-c_d", "scan..v2"]
    (tmp_path / "m.csv").write_text("scan_id,mesh\n" + "".join(f"{s},{s}.obj\n" for s in ids))
    assert [r.scan_id for r in read_manifest(tmp_path / "m.csv").rows] == ids


def test_generated_ids_are_valid_and_unique(tmp_path):
    root = tmp_path / "scans"
    deep = root / ("very_long_folder_name_" * 4) / ("another_long_folder_" * 4)
    for rel in (".hidden/x.obj", "a b.obj", "a_b.obj", "caf\u00e9.obj", ".obj"):
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text("v 0 0 0\n")
    deep.mkdir(parents=True)
    (deep / "scan.obj").write_text("v 0 0 0\n")
    m = glob_manifest(root, "**/*.obj", hash_files=False)
    ids = [r.scan_id for r in m.rows]
    assert len(ids) == 6 and len(set(ids)) == 6
    assert all(scan_id_problem(s) is None for s in ids), ids
    write_manifest(m.rows, root / "m.csv")
    assert sorted(r.scan_id for r in read_manifest(root / "m.csv").rows) == sorted(ids)

    fv = tmp_path / "fv"
    for rel in ("001_01/001_01.obj", "001_01.obj", "002_03.obj"):
        (fv / rel).parent.mkdir(parents=True, exist_ok=True)
        (fv / rel).write_text("v 0 0 0\n")
    m = faceverse_manifest(fv)
    assert [r.scan_id for r in m.rows] == ["001_01", "002_03"] and len(m.skipped) == 1
    write_manifest(m.rows, fv / "m.csv")
    assert len(read_manifest(fv / "m.csv").rows) == 2


def _root_line_manifest(folder, root_line):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "m.csv").write_text(f"#root={root_line}\nscan_id,mesh\ns1,etc/passwd\n")
    return folder / "m.csv"


@pytest.mark.parametrize("line", ["/", "..", "../other"])
def test_root_line_cannot_widen_the_root(tmp_path, line):
    m = _root_line_manifest(tmp_path / "data" / "manifests", line)
    with pytest.raises(InputError) as e:
        read_manifest(m)
    assert e.value.code == "E111" and str(m) in e.value.message and "--root" in e.value.hint
    with pytest.raises(InputError) as e:  # nor past the root given on the command line
        read_manifest(m, tmp_path / "data" / "manifests")
    assert e.value.code == "E111" and "--root" in e.value.message


def test_root_line_may_narrow_the_root(tmp_path):
    m = _root_line_manifest(tmp_path / "data", "scans")
    assert read_manifest(m).root.resolve() == (tmp_path / "data" / "scans").resolve()
    # with --root, the line must lie inside it, and narrows it
    m = _root_line_manifest(tmp_path / "elsewhere", str(tmp_path / "data" / "scans"))
    assert read_manifest(m, tmp_path / "data").root.resolve() == (tmp_path / "data" / "scans").resolve()
    with pytest.raises(InputError) as e:
        read_manifest(m)
    assert e.value.code == "E111"
