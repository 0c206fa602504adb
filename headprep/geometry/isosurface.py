"""Isosurfaces of implicit fields: multi-resolution grid search + marching cubes.

:func:`multires_grid` evaluates a scalar field on a cube grid of ``n = coarse 2^L`` cells per
axis without evaluating most of it: the coarse ``(coarse + 1)^3`` grid is evaluated
densely; then, level by level, the grid is refined x2, values are trilinearly upsampled,
and only the corners of the child cells of *active* cells are evaluated exactly. A cell is
active where its corner values straddle the level (a sign change), dilated by ``dilate``
cells. Cells away from the surface keep interpolated values, whose sign equals their
coarse corners' (trilinear interpolation stays within the corner range), so marching
cubes sees the same sign changes as on the dense grid wherever the coarse grid resolved
the surface (a feature thinner than about ``(1 + dilate)`` coarse cells that no coarse
corner sees can be missed; raise ``coarse`` for those).

:func:`extract_isosurface` runs :func:`skimage.measure.marching_cubes` on that grid and
returns vertices in world coordinates with faces oriented so that normals point towards
lower values ("outwards" for an occupancy logit that is positive inside); surfaces cut by
the box are capped just outside it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import ndimage

FieldFn = Callable[[np.ndarray], np.ndarray]  # (P, 3) float64 world points -> (P,) values


@dataclass(frozen=True)
class GridResult:
    """Values on the final grid and what it cost.

    Attributes:
        values: (n + 1, n + 1, n + 1) float32 field values, axes (x, y, z).
        origin: (3,) world position of grid point (0, 0, 0).
        spacing: cell size (world units), the same along every axis.
        n_evaluated: field evaluations made.
        n_dense: evaluations a dense grid would need, ``(n + 1)^3``.
    """

    values: np.ndarray
    origin: np.ndarray
    spacing: float
    n_evaluated: int
    n_dense: int


def final_resolution(resolution: int, coarse: int) -> int:
    """Smallest ``coarse * 2^k >= resolution`` (k >= 0)."""
    k = max(0, math.ceil(math.log2(max(resolution, 1) / coarse) - 1e-12))
    return coarse * 2**k


def cube_box(lo: np.ndarray, hi: np.ndarray, padding: float = 0.0) -> tuple[np.ndarray, float]:
    """(origin, side) of the cube centred on the box [lo, hi] enlarged by ``padding`` per side."""
    lo, hi = np.asarray(lo, np.float64) - padding, np.asarray(hi, np.float64) + padding
    side = float((hi - lo).max())
    return 0.5 * (lo + hi) - 0.5 * side, side


def _grid_points(origin: np.ndarray, h: float, idx: np.ndarray) -> np.ndarray:
    return origin + h * idx.astype(np.float64)


def _upsample(v: np.ndarray) -> np.ndarray:
    """Trilinear x2 upsampling of point values: (m + 1)^3 -> (2 m + 1)^3."""
    for axis in range(3):
        shape = list(v.shape)
        shape[axis] = 2 * shape[axis] - 1
        out = np.zeros(shape, dtype=v.dtype)
        even = [slice(None)] * 3
        odd = [slice(None)] * 3
        even[axis], odd[axis] = slice(0, None, 2), slice(1, None, 2)
        out[tuple(even)] = v
        a = [slice(None)] * 3
        b = [slice(None)] * 3
        a[axis], b[axis] = slice(0, -1), slice(1, None)
        out[tuple(odd)] = 0.5 * (v[tuple(a)] + v[tuple(b)])
        v = out
    return v


def _cell_minmax(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Min and max over the 8 corners of every cell: (m + 1)^3 -> m^3 each."""
    corners = [v[i : v.shape[0] - 1 + i, j : v.shape[1] - 1 + j, k : v.shape[2] - 1 + k]
               for i in (0, 1) for j in (0, 1) for k in (0, 1)]  # fmt: skip
    return np.minimum.reduce(corners), np.maximum.reduce(corners)


def _cells_to_points(cells: np.ndarray) -> np.ndarray:
    """Points (m + 1)^3 that are a corner of at least one marked cell (m^3)."""
    m = cells.shape
    pts = np.zeros((m[0] + 1, m[1] + 1, m[2] + 1), dtype=bool)
    for i in (0, 1):
        for j in (0, 1):
            for k in (0, 1):
                pts[i : m[0] + i, j : m[1] + j, k : m[2] + k] |= cells
    return pts


def _evaluate(fn: FieldFn, origin: np.ndarray, h: float, mask: np.ndarray, chunk: int) -> np.ndarray:
    idx = np.argwhere(mask)
    out = np.zeros(len(idx), dtype=np.float32)
    for s in range(0, len(idx), chunk):
        out[s : s + chunk] = np.asarray(fn(_grid_points(origin, h, idx[s : s + chunk])), dtype=np.float32)
    return out


def multires_grid(
    fn: FieldFn,
    origin: np.ndarray,
    side: float,
    resolution: int,
    coarse: int = 32,
    level: float = 0.0,
    dilate: int = 1,
    chunk: int = 65536,
) -> GridResult:
    """Field values on the cube grid ``origin + side [0, 1]^3`` (see the module docstring).

    Args:
        fn: the field (vectorised, world coordinates).
        origin: (3,) cube corner.
        side: cube side length.
        resolution: wanted cells per axis (rounded up to ``coarse 2^k``).
        coarse: cells per axis of the dense first level; ``coarse >= resolution`` is a
            plain dense grid.
        level: the isovalue whose crossings are refined.
        dilate: extra rings of active cells.
        chunk: points per call of ``fn``.
    """
    origin = np.asarray(origin, dtype=np.float64)
    n_final = final_resolution(resolution, coarse)
    n = coarse
    h = side / n
    v = _evaluate(fn, origin, h, np.ones((n + 1,) * 3, dtype=bool), chunk).reshape((n + 1,) * 3)
    count = v.size
    while n < n_final:
        lo, hi = _cell_minmax(v)
        active = (lo < level) & (hi >= level)
        if dilate > 0 and active.any():
            active = ndimage.binary_dilation(active, np.ones((3, 3, 3), bool), iterations=dilate)
        v = _upsample(v)
        n, h = 2 * n, h / 2
        exact_old = np.zeros(v.shape, dtype=bool)
        exact_old[::2, ::2, ::2] = True  # coarse points were evaluated (at some level) exactly
        child = np.repeat(np.repeat(np.repeat(active, 2, 0), 2, 1), 2, 2)
        need = _cells_to_points(child) & ~exact_old
        v[need] = _evaluate(fn, origin, h, need, chunk)
        count += int(need.sum())
    return GridResult(values=v, origin=origin, spacing=h, n_evaluated=count, n_dense=(n_final + 1) ** 3)


def marching_cubes(grid: GridResult, level: float = 0.0, close: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) float64 world and faces (F, 3) int64, normals towards lower values.

    ``close`` pads the grid with one layer below the level, so a surface cut by the box
    (a neck leaving it) is capped half a cell outside the box instead of left open.
    Returns empty arrays when the level is not crossed.
    """
    from skimage import measure

    v, origin = grid.values, grid.origin
    if v.max() <= level:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    if close:
        v = np.pad(v, 1, constant_values=min(float(v.min()), level) - 1.0)
        origin = origin - grid.spacing
    if not v.min() < level:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    verts, faces, _, _ = measure.marching_cubes(v, level=level, spacing=(grid.spacing,) * 3)
    verts = verts.astype(np.float64) + origin
    faces = faces.astype(np.int64)
    # orientation: skimage's winding depends on its gradient convention; fix it by the
    # signed volume (positive when normals point outwards of the high-value region)
    if signed_volume(verts, faces) < 0:
        faces = faces[:, ::-1].copy()
    return verts, faces


def signed_volume(verts: np.ndarray, faces: np.ndarray) -> float:
    """Signed volume enclosed by a triangle mesh (positive for outward normals)."""
    a, b, c = (verts[faces[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def keep_large_components(
    verts: np.ndarray, faces: np.ndarray, min_fraction: float
) -> tuple[np.ndarray, np.ndarray]:
    """Drop connected components with fewer faces than ``min_fraction`` x the largest's.

    Unreferenced vertices are removed; vertex order is kept otherwise.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if len(faces) == 0:
        return verts, faces
    V = len(verts)
    rows = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
    cols = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(V, V))
    _, label = connected_components(graph, directed=False)
    face_label = label[faces[:, 0]]
    sizes = np.bincount(face_label)
    keep = sizes[face_label] >= min_fraction * sizes.max()
    faces = faces[keep]
    used = np.zeros(V, dtype=bool)
    used[faces.ravel()] = True
    remap = np.cumsum(used) - 1
    return verts[used], remap[faces]


def extract_isosurface(
    fn: FieldFn,
    origin: np.ndarray,
    side: float,
    resolution: int,
    *,
    min_component: float = 0.0,
    close: bool = True,
    **grid_options: Any,
) -> tuple[np.ndarray, np.ndarray, GridResult]:
    """:func:`multires_grid` (``grid_options``: its ``coarse``, ``level``, ``dilate``,
    ``chunk``) + :func:`marching_cubes` at the same level (+ small-component removal)."""
    grid = multires_grid(fn, origin, side, resolution, **grid_options)
    verts, faces = marching_cubes(grid, grid_options.get("level", 0.0), close)
    if min_component > 0:
        verts, faces = keep_large_components(verts, faces, min_component)
    return verts, faces, grid
