"""Pure numpy helpers of the ``clean`` stage: connected components, separate parts, boundary
loops, and per-wedge texture coordinates split back into per-vertex ones.

Meshes here are welded (one vertex per position): a UV seam is a pair of wedges of one
vertex, not two vertices, so it is neither a hole nor a component border.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

_MIX = (np.uint64(0x9E3779B97F4A7C15), np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB))


def row_hash(bits: np.ndarray) -> np.ndarray:
    """(N,) uint64 hash of each row of an (N, K) 64-bit integer array (splitmix64 per column,
    combined): equal rows hash equal; unequal rows collide with probability ~2^-64."""
    u = np.ascontiguousarray(bits).view(np.uint64)
    h = np.zeros(len(u), dtype=np.uint64)
    with np.errstate(over="ignore"):
        for j in range(u.shape[1]):
            x = u[:, j] + _MIX[0] * np.uint64(j + 1)
            x = (x ^ (x >> np.uint64(30))) * _MIX[1]
            x = (x ^ (x >> np.uint64(27))) * _MIX[2]
            x ^= x >> np.uint64(31)
            h = (h ^ x) * _MIX[0] + np.uint64(j)
    return h


def unique_rows(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(index of the first row of each distinct row, in input order; (N,) inverse: the number
    of each row's distinct row, numbered by first appearance) of a 2-D array, rows equal
    when bit-equal. ``np.unique(axis=0)`` sorts structured rows (seconds on a million rows);
    this sorts one 64-bit hash per row and checks that rows of equal hash are equal (a
    collision, never seen, falls back to a ``lexsort`` of the columns' bits)."""
    a = np.ascontiguousarray(a)
    bits = a.view(np.int64) if a.dtype.itemsize == 8 else a.astype(np.int64)
    n = len(bits)
    if n == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    key = row_hash(bits)
    order = np.argsort(key, kind="stable")
    srt, ks = bits[order], key[order]
    same = ks[1:] == ks[:-1]
    if (same & (srt[1:] != srt[:-1]).any(axis=1)).any():  # equal hashes, different rows
        order = np.lexsort(bits.T[::-1])
        srt = bits[order]
        same = (srt[1:] == srt[:-1]).all(axis=1)
    return _number_groups(order, same, n)


def _number_groups(order: np.ndarray, same: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """unique_rows' output from a sort ``order`` whose equal rows are adjacent (``same``: row
    k+1 of the sorted rows equals row k) and stable (a group's first member comes first)."""
    new = np.ones(n, dtype=bool)
    new[1:] = ~same
    inverse = np.zeros(n, dtype=np.int64)
    inverse[order] = np.cumsum(new) - 1  # group number in sorted order
    first = order[new]  # each group's first row (stable sorts keep input order within a group)
    is_first = np.zeros(n, dtype=bool)
    is_first[first] = True
    rank = np.cumsum(is_first) - 1  # groups renumbered by first appearance
    return np.flatnonzero(is_first), rank[first][inverse]


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    tri = vertices[faces]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def face_components(faces: np.ndarray, n_vertices: int) -> tuple[int, np.ndarray]:
    """(count, (F,) label of each face): faces are connected when they share a vertex."""
    if len(faces) == 0:
        return 0, np.zeros(0, dtype=np.int64)
    a = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
    b = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
    graph = coo_matrix((np.ones(len(a), dtype=np.int8), (a, b)), shape=(n_vertices, n_vertices))
    n, vlabel = connected_components(graph, directed=False)
    # relabel by first appearance in the face list (stable, whatever scipy's numbering)
    flabel = vlabel[faces[:, 0]]
    _, first, inv = np.unique(flabel, return_index=True, return_inverse=True)
    order = np.argsort(np.argsort(first))
    return len(first), order[inv]


@dataclass(frozen=True)
class Component:
    """One connected component (scan units)."""

    index: int  # by first face in the mesh
    n_faces: int
    area: float
    lo: np.ndarray  # (3,) bounding box
    hi: np.ndarray

    def describe(self) -> dict:
        c = 0.5 * (self.lo + self.hi)
        return {
            "component": self.index,
            "faces": self.n_faces,
            "area": round(float(self.area), 6),
            "centre": [round(float(x), 4) for x in c],
            "size": [round(float(x), 4) for x in self.hi - self.lo],
        }


def components(vertices: np.ndarray, faces: np.ndarray) -> tuple[list[Component], np.ndarray]:
    """The components of a welded mesh and each face's component index."""
    n, label = face_components(faces, len(vertices))
    areas = np.bincount(label, weights=face_areas(vertices, faces), minlength=n)
    counts = np.bincount(label, minlength=n)
    if n == 0:
        return [], label
    order = np.argsort(label, kind="stable")
    corner = vertices[faces[order]]  # (F, 3, 3), grouped by component
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    lo = np.minimum.reduceat(corner.min(1), start, axis=0)
    hi = np.maximum.reduceat(corner.max(1), start, axis=0)
    return [Component(i, int(counts[i]), float(areas[i]), lo[i], hi[i]) for i in range(n)], label


def separate_parts(comps: list[Component], pad: float) -> list[list[int]]:
    """Components grouped into parts whose bounding boxes (grown by ``pad``) overlap, directly
    or through other components: a head, its hair shell, eyeballs and shoulders are one part;
    a second head beside it is another. Parts in order of their first component."""
    n = len(comps)
    if n == 0:
        return []
    lo = np.stack([c.lo for c in comps]) - pad
    hi = np.stack([c.hi for c in comps]) + pad
    rows, cols = [], []
    for i0 in range(0, n, 512):  # (512, n, 3) blocks: bounded memory for many components
        blk = np.all((lo[i0 : i0 + 512, None] <= hi[None]) & (lo[None] <= hi[i0 : i0 + 512, None]), axis=2)
        r, c = np.nonzero(blk)
        rows.append(r + i0)
        cols.append(c)
    r, c = np.concatenate(rows), np.concatenate(cols)
    _, lab = connected_components(coo_matrix((np.ones(len(r)), (r, c)), shape=(n, n)), directed=False)
    _, first, inv = np.unique(lab, return_index=True, return_inverse=True)
    rank = np.argsort(np.argsort(first))[inv]
    return [np.flatnonzero(rank == k).tolist() for k in range(len(first))]


@dataclass(frozen=True)
class BoundaryLoop:
    """A connected set of boundary edges (a hole rim or an open border)."""

    n_edges: int
    length: float  # scan units
    faces: np.ndarray  # faces that own one of its edges


def boundary_loops(vertices: np.ndarray, faces: np.ndarray) -> list[BoundaryLoop]:
    """The boundary loops of a welded mesh (edges used by exactly one face)."""
    if len(faces) == 0:
        return []
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).astype(np.int64)
    owner = np.tile(np.arange(len(faces)), 3)
    key = np.sort(e, axis=1)
    code = key[:, 0] * (int(key.max()) + 1) + key[:, 1]  # one int64 per undirected edge
    _, inv, cnt = np.unique(code, return_inverse=True, return_counts=True)
    on_rim = cnt[inv.reshape(-1)] == 1
    if not on_rim.any():
        return []
    be, bowner = key[on_rim], owner[on_rim]
    used, local = np.unique(be, return_inverse=True)
    local = local.reshape(-1, 2)
    m = len(used)
    graph = coo_matrix((np.ones(len(local)), (local[:, 0], local[:, 1])), shape=(m, m))
    _, vlab = connected_components(graph, directed=False)
    _, elab = np.unique(vlab[local[:, 0]], return_inverse=True)
    lengths = np.linalg.norm(vertices[be[:, 0]] - vertices[be[:, 1]], axis=1)
    n_edges = np.bincount(elab)
    total = np.bincount(elab, weights=lengths)
    order = np.argsort(elab, kind="stable")
    owners = np.split(bowner[order], np.cumsum(n_edges)[:-1])
    return [BoundaryLoop(int(n_edges[i]), float(total[i]), np.unique(owners[i])) for i in range(len(n_edges))]


def split_wedges(
    faces: np.ndarray, wedge_uv: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Per-wedge texture coordinates -> per-vertex ones (the Scan's form): one output vertex
    per distinct (vertex, uv) pair, so a seam vertex becomes one copy per side again.

    Returns (source vertex of each output vertex, (F, 3) faces into the output vertices,
    (N, 2) uv or None). Without wedges the mesh is returned as it is."""
    if wedge_uv is None:
        return np.arange(int(faces.max()) + 1 if len(faces) else 0), faces, None
    uv = np.asarray(wedge_uv, dtype=np.float64).reshape(-1, 2)
    corner = faces.reshape(-1).astype(np.int64)
    key = np.concatenate([corner[:, None], uv.view(np.int64)], axis=1)
    first, inv = unique_rows(key)
    return corner[first], inv.reshape(-1, 3), uv[first]


def fill_wedges(faces: np.ndarray, wedge_uv: np.ndarray, new: np.ndarray) -> np.ndarray:
    """Wedge uv of the faces ``new`` (bool (F,), e.g. hole fills) from the wedges their
    vertices have in the other faces (a fill has no texture of its own)."""
    w = np.asarray(wedge_uv, dtype=np.float64).reshape(-1, 3, 2).copy()
    old = ~new
    vert_uv = np.zeros((int(faces.max()) + 1, 2))
    vert_uv[faces[old].reshape(-1)[::-1]] = w[old].reshape(-1, 2)[::-1]  # first wedge of each vertex
    w[new] = vert_uv[faces[new]]
    return w.reshape(-1, 2)
