"""A vectorised OBJ reader for the usual scanner layout, with trimesh's exact result.

``trimesh.exchange.obj.load_obj`` turns the text into arrays with Python loops over the
lines (a split, a strip and a column count per face): 3.7 s of a 1M-face scan's 5 s load.
:func:`load_simple_obj` follows the same algorithm step by step (the same number parser,
the same face-column rule, ``unmerge_faces`` for the UV seams, ``parse_mtl`` for the
material) but classifies the lines and cuts out their numbers with numpy passes over the
bytes. It answers only for the layout it can reproduce exactly, and returns None for
anything else, which the caller then loads with trimesh itself:

- printable ASCII with LF or CRLF line ends (no tabs or other control bytes), no
  backslash line continuations, no indented lines;
- only ``v``, ``vt``, ``vn``, ``f``, ``s``, ``o``, ``g``, ``mtllib``, ``usemtl`` and comment
  lines; at most one ``usemtl`` (one material, named before the first face) and the word
  ``usemtl`` nowhere else (trimesh splits the faces at each occurrence);
- triangles only, every face line with the same number of indices; the ``v``, the ``vt``
  and the ``vn`` lines each one contiguous block, all vertices before the first face and
  every face index naming one of them (else the precheck's line check names the fault);
- no ``+e`` / ``-e`` in the text (trimesh rewrites those in the vertex block).

The result is the ``trimesh.Trimesh`` that ``trimesh.load(path, process=False,
resolver=resolver)`` returns for such a file: the same vertices, faces, UVs, vertex
colours and normals, the same material. ``tests/scan/test_obj_fast.py`` checks that on
every layout the fixtures write and on crafted variants, and that it declines the others.
"""

from __future__ import annotations

import logging

import numpy as np

LOG = logging.getLogger("headprep")

# Bytes the reader takes: printable ASCII and line ends.
_ALLOWED = bytes(range(0x20, 0x7F)) + b"\n"
SP, NL, SLASH = ord(" "), ord("\n"), ord("/")
# line kinds, by their first bytes
V, VT, VN, F, OTHER_OK, WORD = 1, 2, 3, 4, 5, 6


class _Lines:
    """The lines of ``text`` (which starts and ends with a newline), classified by kind."""

    def __init__(self, text: bytes) -> None:
        self.text = text
        self.arr = np.frombuffer(text, dtype=np.uint8)
        self.nl = np.flatnonzero(self.arr == NL)  # line i lies between nl[i] and nl[i + 1]
        start = self.nl[:-1] + 1
        last = len(self.arr) - 1
        c0, c1, c2 = (self.arr[np.minimum(start + k, last)] for k in range(3))
        kind = np.zeros(len(start), dtype=np.int8)
        is_v = c0 == ord("v")
        kind[is_v & (c1 == SP)] = V
        kind[is_v & (c1 == ord("t")) & (c2 == SP)] = VT
        kind[is_v & (c1 == ord("n")) & (c2 == SP)] = VN
        kind[(c0 == ord("f")) & (c1 == SP)] = F
        kind[np.isin(c0, np.frombuffer(b"sog", np.uint8)) & (c1 == SP)] = OTHER_OK
        kind[(c0 == ord("#")) | (c0 == NL)] = OTHER_OK  # comments, blank lines
        kind[np.isin(c0, np.frombuffer(b"mu", np.uint8)) & (kind == 0)] = WORD
        self.kind = kind
        self.start = start

    def line(self, i: int) -> bytes:
        return self.text[self.start[i] : self.nl[i + 1]]

    def known(self) -> bool:
        """Every line is one the reader knows (``mtllib`` / ``usemtl`` checked by word)."""
        if np.any(self.kind == 0):
            return False
        words = np.flatnonzero(self.kind == WORD)
        return all(self.line(i).startswith((b"mtllib ", b"usemtl ")) for i in words)

    def block(self, kind: int, key_len: int) -> tuple[int, bytes, np.ndarray] | None:
        """(number of lines, first line, the lines' bytes with their keyword blanked) of
        one kind of line; None when those lines are not one contiguous block."""
        idx = np.flatnonzero(self.kind == kind)
        if len(idx) == 0:
            return 0, b"", np.zeros(0, dtype=np.uint8)
        if idx[-1] - idx[0] + 1 != len(idx):
            return None  # interleaved with other lines: trimesh's path
        lo, hi = int(self.nl[idx[0]]), int(self.nl[idx[-1] + 1])
        body = self.arr[lo:hi].copy()
        for k in range(key_len):
            body[self.start[idx] + k - lo] = SP
        return len(idx), self.line(int(idx[0]))[key_len:], body


def _numbers(block, dtype) -> np.ndarray | bool | None:
    """(n, k) array of a block's numbers as trimesh parses them (k from the first line);
    None where there is no such line, False where the count is not n x k."""
    n, first, body = block
    if n == 0:
        return None
    per_row = len(first.split())
    flat = np.fromstring(body.tobytes(), sep=" ", dtype=dtype)
    if per_row == 0 or len(flat) != n * per_row:
        return False
    return flat.reshape(n, per_row)


def _faces(lines: _Lines):
    """(faces, faces_tex, faces_norm) as trimesh's vectorised face parse gives them and
    whether every face refers to a vertex defined before it, or None outside the
    triangle-only case with one column count on every face line."""
    block = lines.block(F, 1)
    if block is None or block[0] == 0:
        return None
    n, first, body = block
    first = first.strip()
    columns = len(first.replace(b"/", b" ").split())
    if len(first.split()) != 3 or columns not in (3, 6, 9):
        return None  # quads / polygons (trimesh's path), or a format trimesh reads oddly
    # trimesh's rule: every face line has `columns` tokens once '/' reads as a space
    sl = body == SLASH
    sep = sl | (body == SP) | (body == NL)
    starts = np.flatnonzero(~sep[1:] & sep[:-1]) + 1
    newlines = np.flatnonzero(body == NL)
    per_line = np.diff(np.searchsorted(starts, np.concatenate([newlines, [len(body)]])))
    if not np.all(per_line == columns):
        return None
    body[sl] = SP
    array = np.fromstring(body.tobytes(), sep=" ", dtype=np.int64)
    if len(array) != n * columns:
        return None  # a token that is not an integer
    array = array.reshape(-1, columns)
    index = np.arange(3) * (columns // 3)
    raw = array[:, index]
    n_v = int(np.count_nonzero(lines.kind == V))
    v_at, f_at = np.flatnonzero(lines.kind == V), np.flatnonzero(lines.kind == F)
    # the precheck's rule, from the parsed indices: vertices first, every index names one
    refs_ok = bool(
        (len(v_at) == 0 or v_at[-1] < f_at[0]) and np.all((raw != 0) & (raw <= n_v) & (raw >= -n_v))
    )
    array[array > 0] -= 1
    faces = array[:, index]
    faces_tex = faces_norm = None
    if columns == 6:  # trimesh tells v/vt from v//vn by the first line's slashes
        slashes = b"".join(t.strip(b"/") for t in first.split()).count(b"/")
        if slashes == columns:
            faces_norm = array[:, index + 1]
        elif slashes == columns // 2:
            faces_tex = array[:, index + 1]
        else:
            return None
    elif columns == 9:
        faces_tex = array[:, index + 1]
        faces_norm = array[:, index + 2]
    return faces, faces_tex, faces_norm, refs_ok


def _materials(text: bytes, resolver) -> dict:
    """trimesh's material lookup: the first ``mtllib`` anywhere, parsed with ``parse_mtl``."""
    from trimesh.exchange.obj import parse_mtl
    from trimesh.visual.material import SimpleMaterial

    pos = text.find(b"mtllib")
    if pos < 0:
        return {}
    mtl_path = text[pos + 6 : text.find(b"\n", pos)].strip().decode("ascii")
    try:
        kwargs = parse_mtl(resolver[mtl_path], resolver=resolver)
        return {k: SimpleMaterial(**v) for k, v in kwargs.items()}
    except Exception:  # trimesh: any failure means no materials  # noqa: BLE001
        LOG.debug("unable to load materials from: %s", mtl_path)
        return {}


def load_simple_obj(data: bytes, resolver):
    """The ``trimesh.Trimesh`` trimesh would load from ``data``, or None (module docstring).
    None also where a face refers to a vertex not defined before it: the precheck's line
    check then names the fault."""
    import trimesh
    from trimesh.visual.texture import TextureVisuals, unmerge_faces

    if not data.isascii() or b"\t" in data:
        return None  # tabs: a separator this reader's line rules do not handle
    text = b"\n" + data.strip() + b"\n"
    if b"\r" in text:
        text = text.replace(b"\r\n", b"\n")
        if b"\r" in text:
            return None
    if text.translate(None, _ALLOWED):
        return None  # control bytes (str.strip() and bytes.strip() differ on some)
    lines = _Lines(text)
    if not lines.known() or np.any(lines.arr[lines.nl[1:] - 1] == ord("\\")):
        return None  # unknown or indented lines; backslash line continuations
    e = np.flatnonzero(lines.arr == ord("e"))
    if np.any(np.isin(lines.arr[e - 1], np.frombuffer(b"+-", np.uint8))):
        return None  # trimesh rewrites "+e" / "-e" in the vertex block
    words = np.flatnonzero(lines.kind == WORD)
    mtl_lines = [i for i in words if lines.line(i).startswith(b"usemtl ")]
    if len(mtl_lines) > 1 or text.count(b"usemtl") != len(mtl_lines):
        return None  # trimesh splits the faces at every "usemtl", even in a comment
    material = None
    if mtl_lines:
        faces_at = np.flatnonzero(lines.kind == F)
        if len(faces_at) and mtl_lines[0] > faces_at[0]:
            return None  # faces before and after the material: two geometries
        material = lines.line(mtl_lines[0])[7:].strip().decode("ascii")
    parsed = _faces(lines)
    if parsed is None:
        return None
    faces, faces_tex, faces_norm, refs_ok = parsed
    if not refs_ok:
        return None
    blocks = {}
    for key, kind in ((b"v", V), (b"vt", VT), (b"vn", VN)):
        block = lines.block(kind, len(key))
        blocks[key] = _numbers(block, np.float64) if block is not None else False
    if any(b is False for b in blocks.values()):
        return None
    v, vt, vn = blocks[b"v"], blocks[b"vt"], blocks[b"vn"]
    if v is None:
        return None
    vc = None
    if v.shape[1] >= 6:
        v, vc = v[:, :3], v[:, 3:6]
    elif v.shape[1] > 3:
        v = v[:, :3]
    if vt is not None:
        vt = vt[:, :2]
    materials = _materials(text, resolver)
    mesh: dict = {"process": False}
    mask_vn = None
    if faces_tex is not None:
        if faces_norm is not None and len(faces_norm) == len(faces):
            new_faces, mask_v, mask_vt, mask_vn = unmerge_faces(faces, faces_tex, faces_norm)
        else:
            new_faces, mask_v, mask_vt = unmerge_faces(faces, faces_tex)
        try:
            uv = vt[mask_vt]
        except Exception:  # trimesh: UVs that do not index are dropped  # noqa: BLE001
            uv = None
        mesh.update(vertices=v[mask_v].copy(), faces=new_faces)
    else:
        uv = None
        if vn is not None and np.shape(faces_norm) == faces.shape:
            new_faces, mask_v, mask_vn = unmerge_faces(faces, faces_norm)
        else:
            mask_v = np.zeros(len(v), dtype=bool)
            mask_v[faces] = True
            inverse = np.zeros(len(v), dtype=np.int64)
            inverse[mask_v] = np.arange(mask_v.sum())
            new_faces = inverse[faces]
        mesh.update(faces=new_faces, vertices=v[mask_v].copy())
    if vc is not None:
        try:
            mesh["vertex_colors"] = vc[mask_v]
        except Exception:  # noqa: BLE001
            pass
    if mask_vn is not None:
        try:
            normals = vn[mask_vn]
            if normals.shape == mesh["vertices"].shape:
                mesh["vertex_normals"] = normals
        except Exception:  # noqa: BLE001
            pass
    visual = None
    if material in materials:
        visual = TextureVisuals(uv=uv, material=materials[material])
    elif uv is not None and len(uv) == len(mesh["vertices"]):
        visual = TextureVisuals(uv=uv)
    mesh["visual"] = visual
    return trimesh.Trimesh(**{k: val for k, val in mesh.items() if val is not None})
