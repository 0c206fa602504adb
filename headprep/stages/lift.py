"""Lifting 2D landmarks onto the scan mesh and fusing them across views.

A helper of the ``landmarks`` stage (not a stage itself: no ``SPEC``).

- **Lift**: the camera ray through a landmark's sub-pixel position is cast onto the scan
  mesh with embree; the first hit gives an exact surface point (face id + barycentrics, scan
  frame). A depth lookup is not used: it rounds to a pixel and can read through holes. A
  lift whose depth disagrees with the median rendered depth around its pixel by more than
  a tolerance, or that lands on the back of a face (for the mesh's dominant winding), went
  through a hole and is dropped.
- **Fuse** (per landmark): candidates are the views that detected the face, whose ray hit
  the mesh, and where the surface faces the camera (angle between the face normal and the
  reversed ray below ``max_angle_deg``). The component-wise median of the candidates is
  the first estimate; candidates farther than ``max(k * median distance, floor)`` from it
  are outliers; the median of the inliers is the fused point.
- **Re-project**: the fused point is moved onto the surface by casting from it, backed off
  towards the inlier cameras, along their mean viewing direction; when that misses (or
  lands far away) the inlier lift nearest to the fused point is used. The output point is
  exactly ``bary @ vertices[faces[face_id]]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from headprep.geometry.cameras import pixel_rays
from headprep.geometry.raycast import MeshRaycaster


@dataclass(frozen=True)
class Lifts:
    """Per view and landmark: (V, L) arrays."""

    ok: np.ndarray  # (V, L) bool: detected, hit, facing the camera
    hit: np.ndarray  # (V, L) bool: the ray hit the mesh
    points: np.ndarray  # (V, L, 3) float64 surface points, scan frame (0 where no hit)
    face_id: np.ndarray  # (V, L) int64, -1 where no hit
    bary: np.ndarray  # (V, L, 3) float64
    cos_view: np.ndarray  # (V, L) float64 |normal . ray|
    rays: np.ndarray  # (V, L, 3) unit ray directions, scan frame


def face_normals(vertices: np.ndarray, faces: np.ndarray, face_id: np.ndarray) -> np.ndarray:
    tri = vertices[faces[face_id]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


def window_depth(depth: np.ndarray, mask: np.ndarray, uv: np.ndarray, radius: int) -> np.ndarray:
    """Median depth of the covered pixels in a (2r+1)^2 window around each point (NaN if none)."""
    h, w = depth.shape
    out = np.full(len(uv), np.nan)
    for i, (u, v) in enumerate(np.rint(uv).astype(np.int64)):
        u0, u1 = max(u - radius, 0), min(u + radius + 1, w)
        v0, v1 = max(v - radius, 0), min(v + radius + 1, h)
        if u0 < u1 and v0 < v1:
            d = depth[v0:v1, u0:u1][mask[v0:v1, u0:u1]]
            if len(d):
                out[i] = np.median(d)
    return out


def lift_views(
    caster: MeshRaycaster,
    K: np.ndarray,
    c2w: np.ndarray,
    pts2d: np.ndarray,
    detected: np.ndarray,
    max_angle_deg: float,
    depth: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    hole_tol: float = np.inf,
    window: int = 3,
) -> Lifts:
    """Cast every view's landmark rays (``pts2d`` (V, L, 2) pixels) onto the mesh.

    With the views' ``depth`` (V, H, W, scan units) and ``mask``, a lift whose depth is more
    than ``hole_tol`` behind (or in front of) the median depth of its pixel window is
    refused: its ray went through a hole in the scan (e.g. an eye corner reading the
    inside of the skull). Hits on back faces (for this mesh's dominant winding) are refused
    for the same reason.
    """
    n_views, n_lmk = pts2d.shape[:2]
    shape = (n_views, n_lmk)
    hit = np.zeros(shape, dtype=bool)
    points = np.zeros((*shape, 3))
    face_id = np.full(shape, -1, dtype=np.int64)
    bary = np.zeros((*shape, 3))
    facing = np.zeros(shape)  # -(face normal . ray): > 0 where the face's front is seen
    rays = np.zeros((*shape, 3))
    for v in range(n_views):
        if not detected[v]:
            continue
        origins, dirs = pixel_rays(K[v], c2w[v], pts2d[v])
        hits = caster.cast(origins, dirs)
        rays[v] = dirs
        hit[v] = hits.hit
        points[v], face_id[v], bary[v] = hits.points, hits.face_id, hits.bary
        if hits.hit.any():
            n = face_normals(caster.vertices, caster.faces, hits.face_id[hits.hit])
            facing[v, hits.hit] = -np.einsum("nd,nd->n", n, dirs[hits.hit])
        if depth is not None and np.isfinite(hole_tol):
            z_hit = hits.t * (dirs @ c2w[v][:3, 2])
            z_win = window_depth(depth[v], mask[v], pts2d[v], window)
            hit[v] &= ~(np.abs(z_hit - z_win) > hole_tol)  # NaN window: keep
    # Winding convention of this mesh: most landmark hits see front faces. A hit on a back
    # face then means the ray went through a hole and hit the inside (scans are not
    # watertight); a mesh wound inside-out flips the sign.
    sign = 1.0 if np.median(facing[hit]) >= 0 else -1.0 if hit.any() else 1.0
    hit &= sign * facing > 0
    cos_view = np.abs(facing)
    ok = hit & (cos_view >= np.cos(np.deg2rad(max_angle_deg)))
    return Lifts(ok, hit, points, face_id, bary, cos_view, rays)


@dataclass(frozen=True)
class Fused:
    """Per landmark (L,)."""

    points: np.ndarray  # (L, 3) surface points, scan frame (0 where not valid)
    valid: np.ndarray  # (L,) bool
    spread: np.ndarray  # (L,) RMS distance of the inlier lifts to the fused point (scan units)
    face_id: np.ndarray  # (L,) int64, -1 where not valid
    bary: np.ndarray  # (L, 3)
    used: np.ndarray  # (L, V) bool, views whose lift was an inlier


def fuse(
    caster: MeshRaycaster,
    lifts: Lifts,
    outlier_k: float,
    outlier_floor: float,
    min_views: int,
    backoff: float,
) -> Fused:
    """Robust per-landmark fusion (see the module docstring). Lengths in scan units."""
    n_views, n_lmk = lifts.ok.shape
    points = np.zeros((n_lmk, 3))
    valid = np.zeros(n_lmk, dtype=bool)
    spread = np.zeros(n_lmk)
    face_id = np.full(n_lmk, -1, dtype=np.int64)
    bary = np.zeros((n_lmk, 3))
    used = np.zeros((n_lmk, n_views), dtype=bool)
    for k in range(n_lmk):
        views = np.flatnonzero(lifts.ok[:, k])
        if len(views) < min_views or len(views) == 0:
            continue
        cand = lifts.points[views, k]
        med = np.median(cand, axis=0)
        dist = np.linalg.norm(cand - med, axis=1)
        inl = dist <= max(outlier_k * np.median(dist), outlier_floor)
        if inl.sum() < min_views:
            continue
        views, cand = views[inl], cand[inl]
        fused = np.median(cand, axis=0)
        used[k, views] = True
        spread[k] = float(np.sqrt(np.mean(np.sum((cand - fused) ** 2, axis=1))))
        # Re-project onto the surface along the inliers' mean viewing direction.
        d = lifts.rays[views, k].mean(0)
        d /= np.linalg.norm(d)
        h = caster.cast(fused - backoff * d, d[None])
        if h.hit[0] and abs(h.t[0] - backoff) <= backoff:
            face_id[k], bary[k] = h.face_id[0], h.bary[0]
        else:
            j = int(np.argmin(np.linalg.norm(cand - fused, axis=1)))
            face_id[k], bary[k] = lifts.face_id[views[j], k], lifts.bary[views[j], k]
        points[k] = bary[k] @ caster.vertices[caster.faces[face_id[k]]]
        valid[k] = True
    return Fused(points, valid, spread, face_id, bary, used)
