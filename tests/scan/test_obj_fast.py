"""The vectorised OBJ reader gives trimesh's exact result, or declines.

Every case writes an OBJ (with its MTL and PNG where it has a material), loads it with
``trimesh.load(process=False)`` through the scan resolver and with ``load_simple_obj``, and
compares everything ``read_scan`` takes from the mesh: vertices, faces, UVs, vertex colours,
vertex normals and the material's image. Cases outside the reader's layout must return
None (trimesh then reads them); a seeded fuzz test mixes the features at random.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from PIL import Image

from headprep.errors import InputError
from headprep.scan import load as load_mod
from headprep.scan.load import _Resolver, read_scan, scan_inputs
from headprep.scan.obj_fast import load_simple_obj

# a square pyramid split into 6 triangles, with a UV seam at vertex 1 (two uvs)
V = ["0 0 0", "1 0 0", "1 1 0", "0 1 0", "0.5 0.5 1.25e-1"]
VT = ["0 0", "1 0", "1 1", "0 1", "0.5 0.5", "0.9 0.1"]
VN = ["0 0 -1", "0 0 1", "1 0 0"]
TRIS = [((1, 1), (3, 3), (2, 2)), ((1, 1), (4, 4), (3, 3)), ((1, 1), (2, 6), (5, 5)),
        ((2, 2), (3, 3), (5, 5)), ((3, 3), (4, 4), (5, 5)), ((4, 4), (1, 1), (5, 5))]  # fmt: skip


def _face(tri, fmt: str, neg: bool = False, n_v: int = 5, n_vt: int = 6) -> str:
    def ref(v, t, k):
        if neg:
            v, t = v - n_v - 1, t - n_vt - 1
        n = (k % 3) + 1
        return {"v": f"{v}", "v/vt": f"{v}/{t}", "v/vt/vn": f"{v}/{t}/{n}", "v//vn": f"{v}//{n}"}[fmt]

    return "f " + " ".join(ref(v, t, k) for k, (v, t) in enumerate(tri))


def _write(tmp_path, text: str, *, material: str | None = "skin", mtl: bool = True):
    """The OBJ (and MTL + texture when ``material``) in tmp_path; returns its path."""
    if material and mtl:
        Image.fromarray(np.arange(4 * 4 * 3, dtype=np.uint8).reshape(4, 4, 3)).save(tmp_path / "tex.png")
        (tmp_path / "m.mtl").write_text(f"newmtl {material}\nKd 1 1 1\nmap_Kd tex.png\n")
    p = tmp_path / "s.obj"
    p.write_bytes(text.encode() if isinstance(text, str) else text)
    return p


HEADER = "mtllib m.mtl\nusemtl skin\n"


def _obj(fmt="v/vt", *, header=HEADER, colours=False, neg=False, extra="", w=False) -> str:
    vs = [f"v {v}" + (" 0.5 0.25 1" if colours else "") + (" 1" if w and not colours else "") for v in V]
    lines = [*vs]
    if "vt" in fmt:
        lines += [f"vt {t}" for t in VT]
    if "vn" in fmt:
        lines += [f"vn {n}" for n in VN]
    lines += [_face(t, fmt, neg) for t in TRIS]
    return header + "\n".join(lines) + "\n" + extra


def _both(path):
    inputs = scan_inputs(path, None, None, scan_id="s")
    fast = load_simple_obj(path.read_bytes(), _Resolver(path, inputs.root, allow=inputs.paths))
    ref = trimesh.load(path, process=False, resolver=_Resolver(path, inputs.root, allow=inputs.paths))
    return fast, ref


def _same(a: trimesh.Trimesh, b: trimesh.Trimesh) -> None:
    assert isinstance(a, trimesh.Trimesh) and isinstance(b, trimesh.Trimesh)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    assert a.visual.kind == b.visual.kind
    ua, ub = getattr(a.visual, "uv", None), getattr(b.visual, "uv", None)
    assert (ua is None) == (ub is None)
    if ua is not None:
        np.testing.assert_array_equal(ua, ub)
    ia = getattr(getattr(a.visual, "material", None), "image", None)
    ib = getattr(getattr(b.visual, "material", None), "image", None)
    assert (ia is None) == (ib is None)
    if ia is not None:
        np.testing.assert_array_equal(np.asarray(ia), np.asarray(ib))
        assert ia.info.get("file_path") == ib.info.get("file_path")
    if a.visual.kind == "vertex":
        np.testing.assert_array_equal(a.visual.vertex_colors, b.visual.vertex_colors)
    np.testing.assert_array_equal(a.vertex_normals, b.vertex_normals)


ACCEPTED = {
    "v/vt with a seam": dict(),
    "v/vt/vn": dict(fmt="v/vt/vn"),
    "v//vn": dict(fmt="v//vn"),
    "plain v": dict(fmt="v", header=""),
    "vertex colours": dict(fmt="v", header="", colours=True),
    "a w coordinate": dict(fmt="v", header="", w=True),
    "negative indices": dict(neg=True),
    "missing material": dict(header="mtllib m.mtl\nusemtl other\n"),
    "uv without a material": dict(header=""),
    "comments, groups, blank line": dict(
        header="# scanner 1.0\nmtllib m.mtl\no head\ng skin\ns off\nusemtl skin\n\n"
    ),
    "trailing comment": dict(extra="# 6 faces\n"),
    "mtllib only in a comment": dict(header="# mtllib m.mtl\nusemtl skin\n"),
}  # fmt: skip


@pytest.mark.parametrize("case", list(ACCEPTED))
def test_accepted_layouts_equal_trimesh(tmp_path, case):
    fast, ref = _both(_write(tmp_path, _obj(**ACCEPTED[case])))
    assert fast is not None, f"{case}: the reader declined"
    _same(fast, ref)


def test_crlf_and_unreferenced_vertices(tmp_path):
    text = _obj().replace("\nvt 0 0", "\nv 9 9 9\nvt 0 0", 1).replace("\n", "\r\n")
    fast, ref = _both(_write(tmp_path, text))
    assert fast is not None
    _same(fast, ref)
    assert len(fast.vertices) == 6  # 5 + the seam copy; the unreferenced one dropped


DECLINED = {
    "a quad": _obj("v", header="").replace("f 1 3 2\n", "f 1 3 2 4\n"),
    "two materials": _obj().replace("f 3/3 4/4 5/5", "usemtl b\nf 3/3 4/4 5/5"),
    "faces before the material": _obj(header="mtllib m.mtl\n").replace(
        "f 2/2 3/3 5/5", "usemtl skin\nf 2/2 3/3 5/5"
    ),
    "usemtl in a comment": _obj(extra="# usemtl skin\n"),
    "a polyline": _obj(extra="l 1 2\n"),
    "an indented line": _obj().replace("v 1 0 0", "  v 1 0 0"),
    "a vertex after the faces": _obj(extra="v 9 9 9\n"),
    "tabs": _obj().replace("v 1 0 0", "v\t1 0 0"),
    "non-ascii comment": "# t\u00eate\n" + _obj(),
    "a line continuation": _obj().replace("v 1 0 0", "v 1 \\\n0 0"),
    "+e in a number": _obj().replace("1.25e-1", "1.25+e1"),
    "interleaved v and vt": "mtllib m.mtl\nusemtl skin\n" + "\n".join(
        f"v {v}\nvt {t}" for v, t in zip(V, VT, strict=False)) + "\nvt 0.9 0.1\n" + "\n".join(
        _face(t, "v/vt") for t in TRIS) + "\n",
    "a bare s line": _obj(extra="s\n"),
}  # fmt: skip


@pytest.mark.parametrize("case", list(DECLINED))
def test_other_layouts_are_left_to_trimesh(tmp_path, case):
    p = _write(tmp_path, DECLINED[case])
    inputs = scan_inputs(p, None, None, scan_id="s")
    assert load_simple_obj(p.read_bytes(), _Resolver(p, inputs.root, allow=inputs.paths)) is None, case


@pytest.mark.parametrize(
    "faces,ok",
    [("f 1 2 3\nf 1 3 4\n", True), ("f 1 2 9\n", False), ("f 0 1 2\n", False), ("f -1 -2 -9\n", False)],
)
def test_bad_references_are_left_to_the_line_check(tmp_path, faces, ok):
    p = _write(tmp_path, "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n" + faces, material=None)
    inputs = scan_inputs(p, None, None, scan_id="s")
    fast = load_simple_obj(p.read_bytes(), _Resolver(p, inputs.root, allow=inputs.paths))
    assert (fast is not None) == ok
    if not ok:  # read_scan: the line check names the fault
        with pytest.raises(InputError) as e:
            read_scan(p, scan_id="s1")
        assert e.value.code in ("E103", "E105") and "s1" in e.value.message


def test_read_scan_same_scan_with_and_without_the_reader(tmp_path, monkeypatch):
    p = _write(tmp_path, _obj())
    fast = read_scan(p, scan_id="s", unit="m")
    monkeypatch.setattr(load_mod, "load_simple_obj", lambda data, resolver: None)
    ref = read_scan(p, scan_id="s", unit="m")
    for name in ("vertices", "faces", "uv", "texture", "vertex_colors"):
        a, b = getattr(fast, name), getattr(ref, name)
        assert (a is None) == (b is None), name
        if a is not None:
            np.testing.assert_array_equal(a, b)
    assert fast.files == ref.files and fast.warnings == ref.warnings


def test_fuzz_the_reader_never_differs_from_trimesh(tmp_path):
    """Random mixes of the features above, plus random edits; 300 files (seeded)."""
    rng = np.random.default_rng(7)
    edits = [
        lambda t: t.replace("\n", "\n\n", 1),
        lambda t: t.replace("f ", "f  ", 1),
        lambda t: t.replace("\nf", "\n# c\nf", 1),
        lambda t: t + "f 1 2 3\n",
        lambda t: t + "f 1/1 2/2 3/3 4/4\n",
        lambda t: t.replace("/", "//", 1),
        lambda t: t.replace(" 0 ", " nan ", 1),
        lambda t: t.replace(" 1 ", " 1e0 ", 1),
        lambda t: t + "o tail\n",
        lambda t: t.replace("v 0 0 0", "v 0 0", 1),
        lambda t: t.replace("vt 0 0", "vt 0 0 0", 1),
        lambda t: t.replace("f ", "f -", 1),
        lambda t: t[: len(t) - int(rng.integers(1, 6))] + "\n",
    ]
    kinds = list(ACCEPTED.values())
    accepted = declined = 0
    for i in range(300):
        d = tmp_path / f"f{i}"
        d.mkdir()
        text = _obj(**kinds[int(rng.integers(len(kinds)))])
        for k in rng.choice(len(edits), size=int(rng.integers(0, 3)), replace=False):
            text = edits[int(k)](text)
        p = _write(d, text)
        try:
            _, ref = _both(p)
        except Exception:  # noqa: BLE001  (trimesh refuses it: the reader must not vouch for it)
            ref = None
        inputs = scan_inputs(p, None, None, scan_id="s")
        try:
            fast = load_simple_obj(p.read_bytes(), _Resolver(p, inputs.root, allow=inputs.paths))
        except Exception:  # noqa: BLE001  (read_scan falls back to trimesh on any error)
            fast = None
        if fast is None:
            declined += 1
            continue
        accepted += 1
        assert isinstance(ref, trimesh.Trimesh), f"file {i}: the reader read what trimesh did not\n{text}"
        _same(fast, ref)
    print("fuzz: accepted", accepted, "declined", declined)
    assert accepted > 50 and declined > 50, (accepted, declined)
