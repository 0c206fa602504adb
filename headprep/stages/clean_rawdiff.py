"""The cleaned mesh stored as an edit of the raw scan (the ``clean`` stage's compact form).

A cleaned scan is its raw scan with a few faces dropped (debris, duplicates, non-manifold
fans), a few added (hole fills) and a few vertices copied (non-manifold splits): every
vertex of the cleaned mesh repeats a raw vertex exactly (position, colour, and uv as
pymeshlab rounds it: to float32), and almost every face repeats a raw face through that
vertex map. :class:`RawDiff` stores
just that: for each vertex the raw vertex it repeats, for each face the raw face it
repeats (or -1, with the face itself in ``extra``), and a fingerprint of the raw arrays it
was made for. A 1M-face scan with six holes closed takes 37 kB instead of 15.4 MB.

:func:`encode` builds it and decodes it again: it is used only when the decoded mesh is
bit-identical to the cleaned mesh (else the stage stores the mesh itself), so the compact
form never changes a downstream byte. :meth:`RawDiff.decode` refuses raw arrays other than
the ones it was made for (E645: a stale entry; the cache key covers the scan's bytes, so
this is a guard against a changed loader, not an expected path).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
from jaxtyping import Integer

from headprep.artifacts import load_npz, save_npz
from headprep.errors import CacheError
from headprep.geometry import mesh_repair as mr
from headprep.scan.load import Scan
from headprep.stages.clean_meshlab import Mesh
from headprep.stages.output_io import check_arrays


def raw_fingerprint(raw: Scan) -> str:
    """sha256 of the raw arrays a diff refers to (vertices, faces, uv, vertex colours)."""
    h = hashlib.sha256()
    for a in (raw.vertices, raw.faces, raw.uv, raw.vertex_colors):
        h.update(b"-" if a is None else np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


@dataclass(frozen=True)
class RawDiff:
    """A cleaned mesh as an edit of its raw scan (module docstring)."""

    STAGE: ClassVar[str] = "clean"

    vertex_source: Integer[np.ndarray, " n"]  # raw vertex each vertex repeats
    face_source: Integer[np.ndarray, " f"]  # raw face each face repeats, -1: the next row of extra
    extra: Integer[np.ndarray, "e 3"]  # faces that repeat no raw face, in order
    raw_sha256: str  # raw_fingerprint of the raw scan

    def __post_init__(self) -> None:
        check_arrays(self)

    def decode(self, raw: Scan) -> Mesh:
        """The cleaned mesh (clean_meshlab.Mesh) of ``raw``."""
        if raw_fingerprint(raw) != self.raw_sha256:
            raise CacheError(
                "E645",
                f"scan {raw.scan_id!r}: the cached 'clean' output was made for other raw arrays "
                f"than the scan loads to now ({raw.source})",
                "rerun 'headprep clean --force' for this scan",
            )
        return _apply(self.vertex_source, self.face_source, self.extra, raw)

    def save(self, path: Path) -> None:
        # sources mostly count up by one: their differences deflate to almost nothing
        arrays = {
            "vertex_source_diff": np.diff(self.vertex_source, prepend=0).astype(np.int32),
            "face_source_diff": np.diff(self.face_source, prepend=0).astype(np.int32),
            "extra": self.extra.astype(np.int32),
            "raw_sha256": np.frombuffer(bytes.fromhex(self.raw_sha256), dtype=np.uint8),
        }
        save_npz(path, arrays, compress=True)

    @classmethod
    def load(cls, path: Path) -> RawDiff:
        a = load_npz(path)
        return cls(
            np.cumsum(a["vertex_source_diff"], dtype=np.int64),
            np.cumsum(a["face_source_diff"], dtype=np.int64),
            a["extra"].astype(np.int64),
            bytes(a["raw_sha256"].astype(np.uint8)).hex(),
        )


def _uv32(uv) -> np.ndarray | None:
    """uv as they come back from pymeshlab: rounded to float32 (its wedge coordinates)."""
    return None if uv is None else np.asarray(uv, dtype=np.float64).astype(np.float32).astype(np.float64)


def _apply(vsrc: np.ndarray, fsrc: np.ndarray, extra: np.ndarray, raw: Scan) -> Mesh:
    inv = np.full(len(raw.vertices), -1, dtype=np.int64)
    inv[vsrc] = np.arange(len(vsrc))
    faces = np.zeros((len(fsrc), 3), dtype=np.int64)
    ok = fsrc >= 0
    faces[ok] = inv[np.asarray(raw.faces, dtype=np.int64)[fsrc[ok]]]
    faces[~ok] = extra
    pick = lambda a: None if a is None else np.asarray(a, dtype=np.float64)[vsrc]  # noqa: E731
    uv = None if raw.uv is None else _uv32(np.asarray(raw.uv)[vsrc])
    return Mesh(pick(raw.vertices), faces, uv, pick(raw.vertex_colors))


def _same(a: Mesh, b: Mesh) -> bool:
    for name in ("vertices", "faces", "uv", "vertex_colors"):
        x, y = getattr(a, name), getattr(b, name)
        if (x is None) != (y is None) or (x is not None and (x.dtype != y.dtype or not np.array_equal(x, y))):
            return False
    return True


def _rows_equal(mesh: Mesh, raw: Scan, cand: np.ndarray) -> np.ndarray:
    """(N,) bool: vertex k of ``mesh`` equals raw vertex ``cand[k]`` (position, uv, colour)."""
    ok = cand >= 0
    c = np.where(ok, cand, 0)
    ok &= (mesh.vertices == np.asarray(raw.vertices, dtype=np.float64)[c]).all(axis=1)
    if mesh.uv is not None:
        ok &= (mesh.uv == _uv32(np.asarray(raw.uv)[c])).all(axis=1)
    if mesh.vertex_colors is not None:
        ok &= (mesh.vertex_colors == np.asarray(raw.vertex_colors, dtype=np.float64)[c]).all(axis=1)
    return ok


def encode(mesh: Mesh, raw: Scan, face_raw: np.ndarray) -> RawDiff | None:
    """The diff of ``mesh`` from ``raw``, or None where the mesh is not an edit of it.

    ``face_raw``: (F,) the raw face each face of ``mesh`` came from (-1: made by a filter),
    a hint: each vertex's raw vertex is looked for at the raw corners its faces came from
    first, then among all raw vertices; every vertex and face is checked, and the decoded
    mesh must equal ``mesh`` bit for bit.
    """
    if (mesh.uv is None) != (raw.uv is None) or (mesh.vertex_colors is None) != (raw.vertex_colors is None):
        return None
    n_raw = len(raw.vertices)
    raw_faces = np.asarray(raw.faces, dtype=np.int64)
    hint = np.asarray(face_raw, dtype=np.int64)
    hint = np.where((hint >= 0) & (hint < len(raw_faces)), hint, -1)
    cand = np.full(len(mesh.vertices), -1, dtype=np.int64)
    has = hint >= 0
    cand[mesh.faces[has].reshape(-1)] = raw_faces[hint[has]].reshape(-1)
    ok = _rows_equal(mesh, raw, cand)
    if not ok.all():  # e.g. a face turned by a filter: look the rest up among all raw rows
        cand[~ok] = _lookup(mesh, raw, np.flatnonzero(~ok))
        if not _rows_equal(mesh, raw, cand).all():
            return None  # a vertex no raw vertex has
    # faces through the map the decoder builds (a raw vertex repeated twice maps to its last)
    inv = np.full(n_raw, -1, dtype=np.int64)
    inv[cand] = np.arange(len(cand))
    pred = np.full(mesh.faces.shape, -2, dtype=np.int64)
    pred[has] = inv[raw_faces[hint[has]]]
    same = has & (pred == mesh.faces).all(axis=1)
    fsrc = np.where(same, hint, -1)
    extra = np.asarray(mesh.faces, dtype=np.int64)[~same].reshape(-1, 3)
    diff = RawDiff(cand, fsrc, extra, raw_fingerprint(raw))
    return diff if _same(_apply(diff.vertex_source, diff.face_source, diff.extra, raw), mesh) else None


def _lookup(mesh: Mesh, raw: Scan, which: np.ndarray) -> np.ndarray:
    """For the vertices ``which`` of ``mesh``: the lowest raw vertex with the same row (-1: none)."""

    def rows(v, uv, col):
        cols = [np.asarray(v, dtype=np.float64)] + [a for a in (uv, col) if a is not None]
        return np.concatenate([np.asarray(c, dtype=np.float64) for c in cols], axis=1)

    raw_rows = rows(raw.vertices, _uv32(raw.uv), raw.vertex_colors)
    sub = mesh.uv[which] if mesh.uv is not None else None
    col = mesh.vertex_colors[which] if mesh.vertex_colors is not None else None
    _, group = mr.unique_rows(np.concatenate([raw_rows, rows(mesh.vertices[which], sub, col)]))
    n_raw = len(raw_rows)
    first = np.full(int(group.max()) + 1, -1, dtype=np.int64)
    first[group[:n_raw][::-1]] = np.arange(n_raw)[::-1]
    return first[group[n_raw:]]
