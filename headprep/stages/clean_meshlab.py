"""The pymeshlab side of the ``clean`` stage (a helper, not a stage: no ``SPEC``).

pymeshlab is imported here, lazily (E644 when missing). Every vertex carries the index of
the raw-scan vertex it came from in its quality (``v_scalar_array``) and every face its
raw index + 1 (0 marks a face a filter made), so colours and counts survive the filters
whatever order they leave the arrays in. Vertex positions go through pymeshlab in float64
(exact); wedge texture coordinates come back in float32 precision (about 6e-8).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
from jaxtyping import Float, Integer

from headprep.artifacts import load_npz, save_npz
from headprep.errors import StageError
from headprep.geometry import mesh_repair as mr
from headprep.scan.load import Scan
from headprep.stages.output_io import check_arrays


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh in the Scan's form (per-vertex uv), scan frame and units (the meshes
    of a clean Output: shapes checked when made or loaded)."""

    STAGE: ClassVar[str] = "clean"

    vertices: Float[np.ndarray, "n 3"]  # float64
    faces: Integer[np.ndarray, "f 3"]  # int64
    uv: Float[np.ndarray, "n 2"] | None = None  # float64
    vertex_colors: Float[np.ndarray, "n 3"] | None = None  # float64 in [0, 1]

    def __post_init__(self) -> None:
        check_arrays(self)

    def save(self, path: Path) -> None:
        arrays = {"vertices": self.vertices, "faces": self.faces.astype(np.int32)}
        arrays.update({k: getattr(self, k) for k in ("uv", "vertex_colors") if getattr(self, k) is not None})
        save_npz(path, arrays, compress=True)

    @classmethod
    def load(cls, path: Path) -> Mesh:
        a = load_npz(path)
        return cls(a["vertices"], a["faces"].astype(np.int64), a.get("uv"), a.get("vertex_colors"))


@dataclass(frozen=True)
class WorkMesh:
    """A welded mesh between filters."""

    vertices: np.ndarray  # (N, 3) float64
    faces: np.ndarray  # (F, 3) int64
    vid: np.ndarray  # (N,) int64 raw-scan vertex each came from
    fid: np.ndarray  # (F,) float64 raw face index + 1; 0 = made by a filter (hole fill)
    wedge_uv: np.ndarray | None  # (3F, 2) float64 or None

    def subset(self, keep_face: np.ndarray) -> WorkMesh:
        """The faces ``keep_face`` and the vertices they use."""
        f = self.faces[keep_face]
        used = np.unique(f)
        remap = np.full(len(self.vertices), -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        w = None if self.wedge_uv is None else self.wedge_uv.reshape(-1, 3, 2)[keep_face].reshape(-1, 2)
        return WorkMesh(self.vertices[used], remap[f], self.vid[used], self.fid[keep_face], w)

    def to_scan_mesh(self, scan: Scan):
        """The Scan's form (per-vertex uv: seams split again), colours from the raw vertices;
        vertices in the order of the raw vertices they came from (so the mesh's edit of the
        raw scan, clean_rawdiff, is mostly runs)."""
        src, faces, uv = mr.split_wedges(self.faces, self.wedge_uv if scan.uv is not None else None)
        order = np.argsort(self.vid[src], kind="stable")
        rank = np.zeros(len(order), dtype=np.int64)
        rank[order] = np.arange(len(order))
        src, faces = src[order], rank[faces]
        uv = None if uv is None else uv[order]
        colors = None if scan.vertex_colors is None else np.asarray(scan.vertex_colors)[self.vid[src]]
        return Mesh(self.vertices[src], faces, uv, colors)


def _pymeshlab(scan_id: str):
    try:
        import pymeshlab
    except ImportError as exc:  # a declared dependency: a broken install
        raise StageError(
            "E644",
            f"scan {scan_id!r}: the clean stage needs pymeshlab ({exc})",
            "pip install pymeshlab (requirements.txt), or set clean.enabled=false",
        ) from exc
    return pymeshlab


def _meshset(m: WorkMesh, scan_id: str, fid: np.ndarray | None = None):
    pymeshlab = _pymeshlab(scan_id)
    kw = dict(
        vertex_matrix=np.ascontiguousarray(m.vertices, dtype=np.float64),
        face_matrix=np.ascontiguousarray(m.faces, dtype=np.int32),
        v_scalar_array=m.vid.astype(np.float64),
        f_scalar_array=(m.fid if fid is None else fid).astype(np.float64),
    )
    if m.wedge_uv is not None:
        kw["w_tex_coords_matrix"] = np.ascontiguousarray(m.wedge_uv, dtype=np.float64)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(**kw))
    return ms


def _arrays(ms) -> WorkMesh:
    cm = ms.current_mesh()
    w = cm.wedge_tex_coord_matrix().astype(np.float64) if cm.has_wedge_tex_coord() else None
    return WorkMesh(
        cm.vertex_matrix().astype(np.float64),
        cm.face_matrix().astype(np.int64),
        np.rint(cm.vertex_scalar_array()).astype(np.int64),
        cm.face_scalar_array().astype(np.float64),
        w,
    )


def _apply(ms, name: str, scan_id: str, **params):
    try:
        return getattr(ms, name)(**params)
    except Exception as exc:  # pymeshlab.PyMeshLabException and C++ failures
        raise StageError(
            "E643",
            f"scan {scan_id!r}: pymeshlab filter {name} failed: {exc}",
            "set clean.enabled=false to use the scan as it is, and report it with the file",
        ) from exc


def _faces_removed(ms, name: str, scan_id: str, **params) -> int:
    before = ms.current_mesh().face_number()
    _apply(ms, name, scan_id, **params)
    return before - ms.current_mesh().face_number()


def repair(scan: Scan, non_manifold: bool) -> tuple[WorkMesh, dict]:
    """Steps 1-2 of :mod:`headprep.stages.clean` (weld, drop, non-manifold repair)."""
    sid = scan.scan_id
    V, F = np.asarray(scan.vertices, dtype=np.float64), np.asarray(scan.faces, dtype=np.int64)
    wedge = None if scan.uv is None else np.asarray(scan.uv, dtype=np.float64)[F].reshape(-1, 2)
    ms = _meshset(WorkMesh(V, F, np.arange(len(V)), np.arange(1, len(F) + 1.0), wedge), sid)
    _apply(ms, "meshing_remove_unreferenced_vertices", sid)
    degenerate = _faces_removed(ms, "meshing_remove_duplicate_vertices", sid)  # a corner twice
    counts = {
        "zero_area_faces": degenerate + _faces_removed(ms, "meshing_remove_null_faces", sid),
        "duplicate_faces": _faces_removed(ms, "meshing_remove_duplicate_faces", sid),
    }
    if non_manifold:
        counts["non_manifold_faces"] = _faces_removed(
            ms, "meshing_repair_non_manifold_edges", sid, method="Remove Faces"
        )
        _apply(ms, "meshing_remove_unreferenced_vertices", sid)
        before = ms.current_mesh().vertex_number()
        _apply(ms, "meshing_repair_non_manifold_vertices", sid, vertdispratio=0.0)
        counts["non_manifold_vertices"] = ms.current_mesh().vertex_number() - before
    return _arrays(ms), counts


def close_holes(m: WorkMesh, max_rim: float, scan_id: str, counts: dict) -> WorkMesh:
    """Step 4: close the holes whose rim is at most ``max_rim`` (scan units) long; only
    their rims' faces are selected, so a longer rim with as few edges stays open.

    pymeshlab sees only the faces near the holes (:func:`_near_holes`): a fill is made of
    rim vertices and tested against the faces whose boxes reach the rim's box, so the fills
    are those of the whole mesh (test), without copying a 1M-face scan into a MeshSet
    again. Where pymeshlab returns more than the piece with fills appended, or a fill with a
    vertex off the small holes' rim faces, the whole mesh is closed instead."""
    small = [lp for lp in mr.boundary_loops(m.vertices, m.faces) if lp.length <= max_rim]
    if not small:
        return m
    sel = np.zeros(len(m.faces), dtype=bool)
    for lp in small:
        sel[lp.faces] = True
    near = _near_holes(m, small)
    if near.sum() < len(m.faces):
        piece = m.subset(near)
        out = _close_selected(piece, sel[near], small, scan_id, counts)
        n = len(piece.faces)
        used = np.unique(m.faces[near])  # piece vertex i is m's vertex used[i] (subset)
        same = (
            len(out.vertices) == len(piece.vertices)
            and np.array_equal(out.vertices, piece.vertices)
            and np.array_equal(out.faces[:n], piece.faces)
            and (out.fid[n:] < 0.5).all()
            and np.isin(used[out.faces[n:]], m.faces[sel]).all()  # fills of the small rims only
        )
        if same:
            wedge = None
            if m.wedge_uv is not None:
                wedge = np.concatenate([m.wedge_uv, out.wedge_uv.reshape(-1, 3, 2)[n:].reshape(-1, 2)])
            return WorkMesh(
                m.vertices,
                np.concatenate([m.faces, used[out.faces[n:]]]),
                m.vid,
                np.concatenate([m.fid, np.zeros(len(out.faces) - n)]),
                wedge,
            )
    return _close_selected(m, sel, small, scan_id, counts)


def _near_holes(m: WorkMesh, small: list) -> np.ndarray:
    """(F,) bool: the faces whose bounding boxes meet the box of a small hole's rim faces.

    A fill is made of rim vertices, so it lies in that box, and only these faces can cross
    it (the filler's self-intersection test). They also hold every face around a rim
    vertex (the fills' texture coordinates) and every neighbour of a rim face, so no rim
    face lies on the piece's own border."""
    tri = m.vertices[m.faces]
    lo, hi = tri.min(axis=1), tri.max(axis=1)
    near = np.zeros(len(m.faces), dtype=bool)
    for lp in small:
        rim = tri[lp.faces].reshape(-1, 3)
        b_lo, b_hi = rim.min(axis=0), rim.max(axis=0)
        near |= ((lo <= b_hi) & (hi >= b_lo)).all(axis=1)
    return near


def _close_selected(m: WorkMesh, sel: np.ndarray, small: list, scan_id: str, counts: dict) -> WorkMesh:
    """pymeshlab's hole filler on the rims of ``small`` (their faces ``sel``) of ``m``."""
    ms = _meshset(m, scan_id, fid=np.where(sel, -m.fid, m.fid))  # selected: negative quality
    _apply(ms, "compute_selection_by_condition_per_face", scan_id, condselect="fq < 0")
    before = ms.current_mesh().face_number()
    res = _apply(
        ms,
        "meshing_close_holes",
        scan_id,
        maxholesize=max(lp.n_edges for lp in small) + 1,
        selected=True,
        newfaceselected=False,
        selfintersection=True,
    )
    out = _arrays(ms)
    fid = np.abs(out.fid)
    new = fid < 0.5
    counts["holes_closed"] = int((res or {}).get("closed_holes", 0))
    counts["hole_faces_added"] = int(ms.current_mesh().face_number() - before)
    wedge = out.wedge_uv
    if wedge is not None and new.any():
        wedge = mr.fill_wedges(out.faces, wedge, new)
    return WorkMesh(out.vertices, out.faces, out.vid, fid, wedge)


def decimate(m: WorkMesh, budget: int, scan: Scan) -> Mesh:
    """Step 5: the working copy, quadric edge collapse to ``budget`` faces (texture-aware
    where there are UVs; boundaries kept), in the Scan's form."""
    sid = scan.scan_id
    common = dict(targetfacenum=int(budget), preserveboundary=True, optimalplacement=True, planarquadric=True)
    if m.wedge_uv is None or scan.uv is None:
        ms = _meshset(m, sid)
        _apply(
            ms, "meshing_decimation_quadric_edge_collapse", sid, preservenormal=True, autoclean=True, **common
        )
    else:
        # the texture-aware collapse wants wedges tied to a texture, which wedges passed in as
        # arrays are not: pass per-vertex uv, move them onto the wedges, weld again
        src, faces, uv = mr.split_wedges(m.faces, m.wedge_uv)
        pymeshlab = _pymeshlab(sid)
        ms = pymeshlab.MeshSet()
        mesh = pymeshlab.Mesh(
            vertex_matrix=np.ascontiguousarray(m.vertices[src]),
            face_matrix=np.ascontiguousarray(faces, dtype=np.int32),
            v_scalar_array=m.vid[src].astype(np.float64),
            f_scalar_array=m.fid.astype(np.float64),
            v_tex_coords_matrix=np.ascontiguousarray(uv),
        )
        ms.add_mesh(mesh)
        _apply(ms, "compute_texcoord_transfer_vertex_to_wedge", sid)
        _apply(ms, "meshing_remove_duplicate_vertices", sid)
        _apply(ms, "meshing_decimation_quadric_edge_collapse_with_texture", sid, extratcoordw=1.0, **common)
    _apply(ms, "meshing_remove_unreferenced_vertices", sid)
    return _arrays(ms).to_scan_mesh(scan)
