"""Surface sampling on triangle meshes: areas, normals, area-weighted and vertex sampling.

Barycentrics follow ``p = b0 * v0 + b1 * v1 + b2 * v2`` with ``(v0, v1, v2) =
vertices[faces[face_id]]`` (the convention of :meth:`headprep.scan.load.Scan.colors_at`).
Every sampler takes a :class:`numpy.random.Generator`; nothing uses a global RNG.
"""

from __future__ import annotations

from typing import Literal

import numpy as np


def face_cross(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) un-normalised face normals ``(v1 - v0) x (v2 - v0)`` (length = 2 x area)."""
    v0 = vertices[faces[:, 0]]
    return np.cross(vertices[faces[:, 1]] - v0, vertices[faces[:, 2]] - v0)


def face_areas_normals(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Face areas (F,) and unit face normals (F, 3); degenerate faces get a zero normal."""
    cross = face_cross(vertices, faces)
    dbl = np.linalg.norm(cross, axis=1)
    normals = np.zeros_like(cross)
    ok = dbl > 0
    normals[ok] = cross[ok] / dbl[ok, None]
    return 0.5 * dbl, normals


def vertex_normals(
    vertices: np.ndarray, faces: np.ndarray, weighting: Literal["area", "angle"] = "area"
) -> np.ndarray:
    """(V, 3) unit vertex normals: the normals of the faces around a vertex, summed and normalised.

    ``weighting="area"`` weights each face by its area (libigl's ``per_vertex_normals``;
    zero for unreferenced vertices and for those of degenerate faces only); ``"angle"`` by
    its corner angle at the vertex (trimesh's ``vertex_normals``: on meshes of uneven
    triangles, such as the stand-in's skin, it does not lean towards the large ones).
    """
    if weighting == "angle":
        import trimesh

        return np.array(trimesh.Trimesh(vertices, faces, process=False).vertex_normals, dtype=np.float64)
    import igl  # libigl: the area-weighted sum in compiled code

    n = igl.per_vertex_normals(
        np.ascontiguousarray(vertices, dtype=np.float64),
        np.ascontiguousarray(faces, dtype=np.int64),
        igl.PER_VERTEX_NORMALS_WEIGHTING_TYPE_AREA,
    )
    n[~np.isfinite(n).all(axis=1)] = 0.0  # unreferenced vertices (and ones of degenerate faces only)
    return n


def random_barycentrics(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) barycentrics uniform over a triangle (square-root warp of two uniforms)."""
    r = rng.random((n, 2))
    s = np.sqrt(r[:, 0])
    return np.stack([1.0 - s, s * (1.0 - r[:, 1]), s * r[:, 1]], axis=1)


def sample_faces_by_area(
    areas: np.ndarray, n: int, rng: np.random.Generator, subset: np.ndarray | None = None
) -> np.ndarray:
    """``n`` face ids drawn with probability proportional to area (with replacement).

    Args:
        areas: (F,) face areas.
        n: number of draws.
        rng: random generator.
        subset: optional face ids to draw from (default: all faces).

    Returns:
        (n,) int64 face ids; zero-area faces are never drawn.
    """
    ids = np.arange(len(areas)) if subset is None else np.asarray(subset, dtype=np.int64)
    cdf = np.cumsum(areas[ids])
    if len(ids) == 0 or cdf[-1] <= 0:
        raise ValueError("no face with positive area to sample from")
    r = rng.random(n) * cdf[-1]
    pick = np.minimum(np.searchsorted(cdf, r, side="right"), len(ids) - 1)
    return ids[pick]


def sample_area(
    vertices: np.ndarray,
    faces: np.ndarray,
    n: int,
    rng: np.random.Generator,
    subset: np.ndarray | None = None,
    areas: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform surface samples as (face_ids (n,), barycentrics (n, 3))."""
    if areas is None:
        areas, _ = face_areas_normals(vertices, faces)
    fid = sample_faces_by_area(areas, n, rng, subset)
    return fid, random_barycentrics(n, rng)


def bary_points(
    vertices: np.ndarray, faces: np.ndarray, face_ids: np.ndarray, bary: np.ndarray
) -> np.ndarray:
    """(n, 3) points ``sum_k bary[:, k] * vertices[faces[face_ids, k]]``."""
    tri = vertices[faces[face_ids]]  # (n, 3 corners, 3)
    return np.einsum("nk,nkd->nd", bary, tri)
