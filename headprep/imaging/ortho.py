"""GANHead-style orthographic training views by embree ray casting (no OpenGL).

Camera (reference/ganhead.md 2.4 item 6, pytorch3d ``FoVOrthographicCameras`` with
R = diag(-1, 1, -1), T = (0, 0, 2)): orthographic over ``[-extent, extent]^2`` in x and y,
looking from +z towards -z, image right = +x, image up = +y. Pixel (row i, column j) of an
``S x S`` image sees the ray through ``x = extent (-1 + (2 j + 1) / S)``,
``y = extent (1 - (2 i + 1) / S)``.

View k shows the mesh rotated by the yaw ``R_y(yaw_k)`` about ``pivot``:
``x' = R_y (x - pivot) + pivot``. Instead of rotating the mesh (one BVH per view) the rays
are rotated into the mesh frame (``R_y^T``), so one embree scene serves every view; normals
are rotated back into the view's world frame (the frame of the rotated mesh, as GANHead's
normal maps are).

Outputs per view: unlit colour from ``color_fn(face_ids, bary)`` (the scan's texture at the
hit's UV), the normal map ``0.5 n + 0.5`` of the interpolated, re-normalised vertex normals
(GANHead renders interpolated vertex normals too), both uint8 on a white background, and
the hit mask. Embree intersects both sides of a triangle (no back-face culling), like
pytorch3d's rasteriser.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from headprep.geometry.mesh_sampling import vertex_normals as _vertex_normals


@dataclass(frozen=True)
class OrthoViews:
    """Rendered views (K views of S x S pixels)."""

    rgb: np.ndarray  # (K, S, S, 3) uint8 unlit colour, white background
    normal: np.ndarray  # (K, S, S, 3) uint8 round(255 (0.5 n + 0.5)), white background
    mask: np.ndarray  # (K, S, S) bool, True where a triangle was hit
    face_id: np.ndarray  # (K, S, S) int64 hit triangle, -1 on background


def yaw_rotation(angle: float) -> np.ndarray:
    """3x3 rotation by ``angle`` (rad) about +y (right-handed: +z turns towards +x)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def pixel_centres(size: int, extent: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """World x of each column and world y of each row of the orthographic image."""
    k = (2.0 * np.arange(size) + 1.0) / size
    return extent * (-1.0 + k), extent * (1.0 - k)


def to_uint8(values: np.ndarray) -> np.ndarray:
    """[0, 1] floats -> uint8 by rounding."""
    return np.clip(np.round(np.asarray(values) * 255.0), 0, 255).astype(np.uint8)


class _Embree:
    """One embree scene of a fixed mesh, shifted to its centre for float32 precision."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.origin = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
        self.scene = rtcore_scene.EmbreeScene()
        TriangleMesh(
            scene=self.scene,
            vertices=(vertices - self.origin).astype(np.float32),
            indices=np.ascontiguousarray(faces, dtype=np.int32),
        )

    def first_hits(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Face id (-1 on a miss) and barycentrics (b0, b1, b2) of each ray's first hit."""
        out = self.scene.run(
            np.ascontiguousarray(origins - self.origin, dtype=np.float32),
            np.ascontiguousarray(directions, dtype=np.float32),
            output=1,
        )
        fid = out["primID"].astype(np.int64)
        u = out["u"].astype(np.float64)
        v = out["v"].astype(np.float64)
        return fid, np.stack([1.0 - u - v, u, v], axis=1)


def render_yaw_views(
    vertices: np.ndarray,
    faces: np.ndarray,
    color_fn: Callable[[np.ndarray, np.ndarray], np.ndarray],
    yaws: np.ndarray,
    pivot: np.ndarray,
    *,
    size: int = 256,
    extent: float = 1.0,
    normals: np.ndarray | None = None,
) -> OrthoViews:
    """Render the mesh turned by each yaw about ``pivot`` (see the module docstring).

    Args:
        vertices: (V, 3) float64 mesh in the world frame of the camera.
        faces: (F, 3) int64.
        color_fn: ``(face_ids (n,), bary (n, 3)) -> (n, 3)`` colours in [0, 1].
        yaws: (K,) yaw angles in radians.
        pivot: (3,) rotation centre (GANHead: the FLAME root joint).
        size: image size in pixels.
        extent: half-width of the orthographic window.
        normals: (V, 3) unit vertex normals (default: area-weighted from the mesh).

    Returns:
        :class:`OrthoViews`.
    """
    V = np.ascontiguousarray(vertices, dtype=np.float64)
    F = np.ascontiguousarray(faces, dtype=np.int64)
    pivot = np.asarray(pivot, dtype=np.float64)
    vn = _vertex_normals(V, F) if normals is None else np.asarray(normals, dtype=np.float64)
    scene = _Embree(V, F)
    xs, ys = pixel_centres(size, extent)
    radius = float(np.linalg.norm(V - pivot, axis=1).max())
    z_start = pivot[2] + radius + 1.0  # in front of everything, in the view frame
    pixel = 2.0 * extent / size
    K = len(yaws)
    rgb = np.full((K, size, size, 3), 255, dtype=np.uint8)
    nrm = np.full((K, size, size, 3), 255, dtype=np.uint8)
    mask = np.zeros((K, size, size), dtype=bool)
    face_id = np.full((K, size, size), -1, dtype=np.int64)
    for k, yaw in enumerate(np.asarray(yaws, dtype=np.float64)):
        R = yaw_rotation(yaw)
        # 1. only cast rays inside the projected bounding box of the rotated mesh
        xy = ((V - pivot) @ R.T + pivot)[:, :2]
        cols = np.flatnonzero((xs >= xy[:, 0].min() - pixel) & (xs <= xy[:, 0].max() + pixel))
        rows = np.flatnonzero((ys >= xy[:, 1].min() - pixel) & (ys <= xy[:, 1].max() + pixel))
        if len(cols) == 0 or len(rows) == 0:
            continue
        rr, cc = np.meshgrid(rows, cols, indexing="ij")
        rr, cc = rr.ravel(), cc.ravel()
        # 2. rays in the view frame: o' = (x, y, z_start), d' = -z; into the mesh frame by R^T
        o_view = np.stack([xs[cc], ys[rr], np.full(len(rr), z_start)], axis=1)
        origins = (o_view - pivot) @ R + pivot  # row-vector form of R^T (o' - p) + p
        direction = np.array([0.0, 0.0, -1.0]) @ R
        fid, bary = scene.first_hits(origins, np.broadcast_to(direction, origins.shape))
        hit = fid >= 0
        if not hit.any():
            continue
        fid, bary, rr, cc = fid[hit], bary[hit], rr[hit], cc[hit]
        # 3. shading inputs: colour at the hit, interpolated vertex normal turned into view frame
        colors = np.asarray(color_fn(fid, bary), dtype=np.float64)
        n = np.einsum("nk,nkd->nd", bary, vn[F[fid]])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        n = n @ R.T
        rgb[k, rr, cc] = to_uint8(colors)
        nrm[k, rr, cc] = to_uint8(0.5 * n + 0.5)
        mask[k, rr, cc] = True
        face_id[k, rr, cc] = fid
    return OrthoViews(rgb, nrm, mask, face_id)
