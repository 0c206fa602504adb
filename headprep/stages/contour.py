"""Silhouette lifts of the contour (jaw line) landmarks.

A helper of the ``landmarks`` stage (not a stage itself: no ``SPEC``).

dlib's 17 contour points follow the face's outline in each view: where the cheek or the
jaw occludes the neck, the ears or the background. The camera ray through such a point
grazes the face and hits what lies behind it (the neck, the shoulder) or nothing. The
point belongs to the face's **contour generator** for that camera: the surface points
where the view ray is tangent, ``n(x) . (x - c) = 0`` (``n``: smooth vertex normals,
``c``: camera centre). Per view and contour landmark:

1. The zero crossings of ``g(x) = n(x) . (x - c) / |x - c|`` on the mesh edges give the
   contour generator as points with a face id and barycentrics (linear along each edge).
2. Those that project within ``radius_px`` of the 2D point and lie in front of the ray's
   own hit by more than ``step`` (or anywhere, when the ray misses) are candidates: the
   2D point sits on a depth edge and the ray went past the front surface.
3. The candidate nearest to the 2D point that the camera sees (a ray to it hits nothing
   more than ``vis_tol`` in front of it) is the lift; otherwise the ray's own hit stands.

The lift is exact on the mesh
(``bary @ vertices[faces[face_id]]``) and view dependent: a silhouette lift of one view
is not the same surface point as that of another, so the fusion
(:func:`headprep.stages.lift.fuse_contour`) takes only near-frontal views and asks them
to agree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from headprep.geometry.cameras import project
from headprep.geometry.raycast import MeshRaycaster


@dataclass(frozen=True)
class Generator:
    """Contour generator of one camera: (M,) points on mesh edges."""

    points: np.ndarray  # (M, 3) scan frame
    face_id: np.ndarray  # (M,) int64
    bary: np.ndarray  # (M, 3)


def contour_generator(
    vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, centre: np.ndarray
) -> Generator:
    """Zero crossings of ``n . (x - c) / |x - c|`` on every face edge (each edge may appear
    twice, once per face: harmless for a nearest-point query)."""
    rel = vertices - centre
    g = np.einsum("nd,nd->n", normals, rel) / np.maximum(np.linalg.norm(rel, axis=1), 1e-300)
    gf = g[faces]
    pts, fid, bary = [], [], []
    for a, b in ((0, 1), (1, 2), (2, 0)):
        sel = np.flatnonzero(gf[:, a] * gf[:, b] < 0)
        t = gf[sel, a] / (gf[sel, a] - gf[sel, b])
        B = np.zeros((len(sel), 3))
        B[np.arange(len(sel)), a] = 1.0 - t
        B[np.arange(len(sel)), b] = t
        pts.append(np.einsum("nk,nkd->nd", B, vertices[faces[sel]]))
        fid.append(sel)
        bary.append(B)
    return Generator(np.concatenate(pts), np.concatenate(fid).astype(np.int64), np.concatenate(bary))


@dataclass(frozen=True)
class SilhouetteLifts:
    """Per contour landmark of one view."""

    found: np.ndarray  # (L,) bool: a visible silhouette point replaces the ray hit
    points: np.ndarray  # (L, 3)
    face_id: np.ndarray  # (L,) int64, -1 where not found
    bary: np.ndarray  # (L, 3)


def silhouette_lifts(
    caster: MeshRaycaster,
    normals: np.ndarray,
    K: np.ndarray,
    c2w: np.ndarray,
    uv: np.ndarray,
    ray_t: np.ndarray,
    ray_hit: np.ndarray,
    radius_px: float,
    step: float,
    vis_tol: float,
) -> SilhouetteLifts:
    """Silhouette lifts of the 2D points ``uv`` (L, 2) of one view (module docstring).

    ``ray_t`` / ``ray_hit`` (L,): the distance and hit flag of each point's own ray;
    ``step`` and ``vis_tol`` in scan units. Where ``normals`` are zero (off the region the
    caller gave them for) no outline is found.
    """
    n = len(uv)
    found = np.zeros(n, dtype=bool)
    points = np.zeros((n, 3))
    face_id = np.full(n, -1, dtype=np.int64)
    bary = np.zeros((n, 3))
    centre = c2w[:3, 3]
    gen = contour_generator(caster.vertices, caster.faces, normals, centre)
    if not len(gen.points):
        return SilhouetteLifts(found, points, face_id, bary)
    puv, z = project(K, c2w, gen.points)  # once per view, for all its points
    dist = np.linalg.norm(gen.points - centre, axis=1)
    for i, p in enumerate(uv):
        if not np.isfinite(p).all():
            continue
        d2 = np.linalg.norm(puv - p, axis=1)
        cand = (d2 <= radius_px) & (z > 0)
        if ray_hit[i]:
            cand &= dist < ray_t[i] - step
        idx = np.flatnonzero(cand)
        if not len(idx):
            continue
        idx = idx[np.argsort(d2[idx], kind="stable")]
        dirs = (gen.points[idx] - centre) / dist[idx, None]
        h = caster.cast(np.broadcast_to(centre, dirs.shape).copy(), dirs)
        visible = ~h.hit | (h.t >= dist[idx] - vis_tol)
        if visible.any():
            j = idx[int(np.argmax(visible))]
            found[i] = True
            face_id[i], bary[i] = gen.face_id[j], gen.bary[j]
            points[i] = bary[i] @ caster.vertices[caster.faces[face_id[i]]]
    return SilhouetteLifts(found, points, face_id, bary)
