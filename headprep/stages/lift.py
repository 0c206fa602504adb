"""Lifting 2D landmarks onto the scan mesh and fusing them across views.

A helper of the ``landmarks`` stage (not a stage itself: no ``SPEC``).

- **Lift**: the camera ray through a landmark's sub-pixel position is cast onto the scan
  mesh with embree; the first hit gives an exact surface point (face id + barycentrics, scan
  frame). A depth lookup is not used: it rounds to a pixel and can read through holes. A
  lift whose depth disagrees with the median rendered depth around its pixel by more than
  a tolerance, or that lands on the back of a face (for the mesh's dominant winding), went
  through a hole and is dropped.
- **Contour landmarks** (the jaw line, given as ``contour``): where the 2D point sits on a
  depth edge (the ray misses, or passes a front surface and hits the neck behind), the
  lift is the visible point of the view's contour generator nearest to it
  (:mod:`headprep.stages.contour`); ``kind`` records which (1 ray hit, 2 silhouette).
- **Inner lips in the mouth gap** (:mod:`headprep.stages.mouth_gap`): a point that sits in
  the gap between the lips is cast from its lip's rim instead (``kind`` 3).
- **Fuse** (per inner landmark): candidates are the views that have 68 points, whose ray
  hit the mesh, and where the surface faces the camera (angle between the face normal and
  the reversed ray below ``max_angle_deg``). Each candidate has a weight (how frontal the
  surface is there for that view, how frontal the face is, where the view's box came
  from: :func:`view_weights`). The weighted component-wise median is the first estimate;
  candidates farther than ``max(k * weighted median distance, floor)`` from it are
  outliers. The fused point (``point="median"``, the default) is the inliers' weighted
  geometric median (Weiszfeld); ``point="mean"`` takes their weighted mean. On the demo
  truth (8 scans, pooled inner-51 error / inter-ocular distance) the median gives 2.22 %
  where the mean gave 2.35 %, and on menpo3d's james 2.07 mm where the mean gave 2.09 mm
  (textured); lit only, without a texture, the mean is better (2.90 vs 3.21 mm).
- **Fuse contour** (:func:`fuse_contour`): silhouette lifts differ from view to view (each
  view has its own outline), so only views within ``max_deg`` of the face's forward
  direction count, and at least ``min_views`` of them must agree within ``agree``; the
  fused point is the inlier lift nearest to their mean. Otherwise the point is invalid
  with a reason.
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
from headprep.stages.contour import silhouette_lifts

RAY, SILHOUETTE, RIM = 1, 2, 3  # Lifts.kind (RIM: a ray hit cast from a mouth-gap rim)


@dataclass(frozen=True)
class Lifts:
    """Per view and landmark: (V, L) arrays."""

    ok: np.ndarray  # (V, L) bool: detected, hit, facing the camera
    hit: np.ndarray  # (V, L) bool: the ray hit the mesh
    points: np.ndarray  # (V, L, 3) float64 surface points, scan frame (0 where no hit)
    face_id: np.ndarray  # (V, L) int64, -1 where no hit
    bary: np.ndarray  # (V, L, 3) float64
    cos_view: np.ndarray  # (V, L) float64 |normal . ray| (0 for silhouette lifts)
    rays: np.ndarray  # (V, L, 3) unit ray directions, scan frame
    kind: np.ndarray  # (V, L) int8: 0 no lift, RAY (1), SILHOUETTE (2), RIM (3)


@dataclass(frozen=True)
class ContourOptions:
    """How the contour landmarks are lifted (:mod:`headprep.stages.contour`)."""

    index: np.ndarray  # landmark ids lifted with the silhouette rule (iBUG 0-16)
    normals: np.ndarray  # (N, 3) vertex normals (zero where no outline is to be looked for)
    radius_px: float
    step: float  # scan units
    vis_tol: float  # scan units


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
    contour: ContourOptions | None = None,
    rim: np.ndarray | None = None,
) -> Lifts:
    """Cast every view's landmark rays (``pts2d`` (V, L, 2) pixels) onto the mesh.

    With the views' ``depth`` (V, H, W, scan units) and ``mask``, a lift whose depth is more
    than ``hole_tol`` behind (or in front of) the median depth of its pixel window is
    refused: its ray went through a hole in the scan (e.g. an eye corner reading the
    inside of the skull). Hits on back faces (for this mesh's dominant winding) are refused
    for the same reason. With ``contour``, those landmarks get silhouette lifts where
    their 2D point sits on a depth edge (module docstring). ``rim`` (V, L) marks the points
    that :func:`headprep.stages.mouth_gap.bridge` moved to a rim: their ray lifts get kind 3.
    """
    n_views, n_lmk = pts2d.shape[:2]
    shape = (n_views, n_lmk)
    hit = np.zeros(shape, dtype=bool)
    points = np.zeros((*shape, 3))
    face_id = np.full(shape, -1, dtype=np.int64)
    bary = np.zeros((*shape, 3))
    facing = np.zeros(shape)  # -(face normal . ray): > 0 where the face's front is seen
    rays = np.zeros((*shape, 3))
    sil = []  # (view, SilhouetteLifts) of the contour landmarks
    raw = np.zeros(shape, dtype=bool)  # the ray hit, before the hole test
    for v in range(n_views):
        if not detected[v]:
            continue
        origins, dirs = pixel_rays(K[v], c2w[v], pts2d[v])
        hits = caster.cast(origins, dirs)
        rays[v] = dirs
        hit[v] = hits.hit
        points[v], face_id[v], bary[v] = hits.points, hits.face_id, hits.bary
        if contour is not None:
            ix = contour.index
            sil.append(
                (
                    v,
                    silhouette_lifts(
                        caster,
                        contour.normals,
                        K[v],
                        c2w[v],
                        pts2d[v, ix],
                        hits.t[ix],
                        hits.hit[ix],
                        contour.radius_px,
                        contour.step,
                        contour.vis_tol,
                    ),
                )
            )
        if hits.hit.any():
            n = face_normals(caster.vertices, caster.faces, hits.face_id[hits.hit])
            facing[v, hits.hit] = -np.einsum("nd,nd->n", n, dirs[hits.hit])
        raw[v] = hits.hit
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
    if contour is not None:
        # A contour point's own ray hit stands where no front surface lies before it: it
        # is near the outline, so neither the facing angle nor the window depth (which
        # mixes the face and what lies behind it) can judge it; only a back-face hit fails.
        ix = contour.index
        front = raw[:, ix] & (sign * facing[:, ix] > 0)
        hit[:, ix] = front
        ok[:, ix] = front
    kind = np.where(ok, RAY, 0).astype(np.int8)
    if rim is not None:
        kind[ok & rim] = RIM
    for v, s in sil:
        ix = contour.index[s.found]
        ok[v, ix] = hit[v, ix] = True
        points[v, ix], face_id[v, ix], bary[v, ix] = s.points[s.found], s.face_id[s.found], s.bary[s.found]
        cos_view[v, ix] = 0.0
        kind[v, ix] = SILHOUETTE
    return Lifts(ok, hit, points, face_id, bary, cos_view, rays, kind)


@dataclass(frozen=True)
class Fused:
    """Per landmark (L,)."""

    points: np.ndarray  # (L, 3) surface points, scan frame (0 where not valid)
    valid: np.ndarray  # (L,) bool
    spread: np.ndarray  # (L,) RMS distance of the inlier lifts to the fused point (scan units)
    face_id: np.ndarray  # (L,) int64, -1 where not valid
    bary: np.ndarray  # (L, 3)
    used: np.ndarray  # (L, V) bool, views whose lift was an inlier
    weight: np.ndarray  # (L, V) the weight each used view had in the fused point (0 = unused)
    reason: tuple[str, ...]  # (L,) why a landmark is not valid ("" where valid)


def _weighted_median(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Component-wise weighted median of (N, D) ``x`` (lower median on a tie)."""
    out = np.zeros(x.shape[1])
    for d in range(x.shape[1]):
        o = np.argsort(x[:, d], kind="stable")
        c = np.cumsum(w[o])
        out[d] = x[o[np.searchsorted(c, 0.5 * c[-1])], d]
    return out


def _geometric_median(x: np.ndarray, w: np.ndarray, iters: int = 50, rtol: float = 1e-6) -> np.ndarray:
    """Weighted geometric median of (N, D) ``x`` (see :func:`geometric_medians`)."""
    return geometric_medians(x[None], w[None], iters, rtol)[0]


def geometric_medians(x: np.ndarray, w: np.ndarray, iters: int = 50, rtol: float = 1e-6) -> np.ndarray:
    """(L, D) weighted geometric medians of L point sets ``x`` (L, N, D), weights ``w`` (L, N)
    (0 = padding). Weiszfeld's iteration from the weighted mean, per set until a step is
    below ``rtol`` x its points' mean distance from the start, or ``iters`` steps."""
    x = np.asarray(x, dtype=np.float64)
    w = np.asarray(w, dtype=np.float64)
    real = w > 0
    g = (w[..., None] * x).sum(1) / w.sum(1)[:, None]
    d = np.linalg.norm(x - g[:, None], axis=2)
    tol = rtol * np.where(real, d, 0.0).sum(1) / np.maximum(real.sum(1), 1)
    floor = np.maximum(tol, 1e-300)[:, None]
    active = np.ones(len(x), dtype=bool)
    for _ in range(iters):
        a = w / np.maximum(d, floor)
        g_new = (a[..., None] * x).sum(1) / a.sum(1)[:, None]
        step = np.linalg.norm(g_new - g, axis=1)
        g = np.where(active[:, None], g_new, g)
        active &= step > tol
        if not active.any():
            break
        d = np.linalg.norm(x - g[:, None], axis=2)
    return g


def face_forward(points: np.ndarray, valid: np.ndarray, centres: np.ndarray) -> np.ndarray | None:
    """Unit forward direction of the face from fused inner landmarks: the normal of the
    plane through the outer eye corners (36, 45) and the mouth corners (48, 54), turned
    towards the cameras; None when one of them is missing."""
    if not valid[[36, 45, 48, 54]].all():
        return None
    eyes = 0.5 * (points[36] + points[45])
    mouth = 0.5 * (points[48] + points[54])
    n = np.cross(points[45] - points[36], mouth - eyes)
    norm = np.linalg.norm(n)
    if norm == 0:
        return None
    n /= norm
    return n if n @ (centres.mean(axis=0) - eyes) >= 0 else -n


def view_angles(forward: np.ndarray | None, centres: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(V,) degrees between each camera's direction from ``target`` and ``forward`` (0 when
    the forward direction is unknown: every view counts as frontal)."""
    if forward is None:
        return np.zeros(len(centres))
    d = centres - target
    cos = (d @ forward) / np.linalg.norm(d, axis=1)
    return np.rad2deg(np.arccos(np.clip(cos, -1.0, 1.0)))


def view_weights(
    lifts: Lifts, angles_deg: np.ndarray, box_weight: np.ndarray, facing_power: float, frontal_power: float
) -> np.ndarray:
    """(V, L) fusion weights: cos(surface angle)^facing_power x cos(face angle)^frontal_power
    x the view's box weight (1 for the detector's box, less for a box from geometry)."""
    frontal = np.clip(np.cos(np.deg2rad(angles_deg)), 0.0, 1.0) ** frontal_power
    facing = np.where(lifts.kind == SILHOUETTE, 1.0, lifts.cos_view**facing_power)  # an outline: no angle
    return facing * (frontal * box_weight)[:, None]


def fuse(
    caster: MeshRaycaster,
    lifts: Lifts,
    outlier_k: float,
    outlier_floor: float,
    min_views: int,
    backoff: float,
    weights: np.ndarray | None = None,
    index: np.ndarray | None = None,
    point: str = "median",
) -> Fused:
    """Robust weighted per-landmark fusion of the landmarks ``index`` (default all; the
    rest stay invalid); see the module docstring. Lengths in scan units. ``point``:
    "median" (weighted geometric median) or "mean" of the inliers."""
    if point not in ("median", "mean"):
        raise ValueError(f"fuse: point must be 'median' or 'mean', not {point!r}")
    n_views, n_lmk = lifts.ok.shape
    w_all = np.ones((n_views, n_lmk)) if weights is None else weights
    out = _empty(n_lmk, n_views)
    kept = []  # (landmark, inlier views) of the landmarks that fuse
    for k in range(n_lmk) if index is None else index:
        views = np.flatnonzero(lifts.ok[:, k] & (w_all[:, k] > 0))
        if len(views) < max(min_views, 1):
            out["reason"][k] = f"lifted in {len(views)} views (needs {max(min_views, 1)})"
            continue
        cand, w = lifts.points[views, k], w_all[views, k]
        med = _weighted_median(cand, w)
        dist = np.linalg.norm(cand - med, axis=1)
        inl = dist <= max(outlier_k * _weighted_median(dist[:, None], w)[0], outlier_floor)
        if inl.sum() < min_views:
            out["reason"][k] = f"{int(inl.sum())} of {len(views)} views agree (needs {min_views})"
            continue
        kept.append((int(k), views[inl]))
    if not kept:
        return _done(out)
    # All fusing landmarks at once: their inliers padded to the same count (weight 0).
    X = np.zeros((len(kept), n_views, 3))
    W = np.zeros((len(kept), n_views))
    R = np.zeros((len(kept), 3))
    for i, (k, views) in enumerate(kept):
        X[i, : len(views)], W[i, : len(views)] = lifts.points[views, k], w_all[views, k]
        R[i] = (W[i, : len(views), None] * lifts.rays[views, k]).sum(0)
    fused = geometric_medians(X, W) if point == "median" else (W[..., None] * X).sum(1) / W.sum(1)[:, None]
    # Re-project onto the surface along the inliers' mean viewing direction.
    R /= np.linalg.norm(R, axis=1, keepdims=True)
    h = caster.cast(fused - backoff * R, R)
    for i, (k, views) in enumerate(kept):
        cand, w = X[i, : len(views)], W[i, : len(views)]
        out["used"][k, views] = True
        out["weight"][k, views] = w / w.sum()
        out["spread"][k] = float(np.sqrt(np.average(np.sum((cand - fused[i]) ** 2, axis=1), weights=w)))
        if h.hit[i] and abs(h.t[i] - backoff) <= backoff:
            fid, b = h.face_id[i], h.bary[i]
        else:
            j = int(np.argmin(np.linalg.norm(cand - fused[i], axis=1)))
            fid, b = lifts.face_id[views[j], k], lifts.bary[views[j], k]
        _set(out, k, caster, fid, b)
    return _done(out)


def fuse_contour(
    lifts: Lifts,
    caster: MeshRaycaster,
    index: np.ndarray,
    angles_deg: np.ndarray,
    max_deg: float,
    agree: float,
    min_views: int,
    into: Fused,
) -> Fused:
    """Fuse the contour landmarks ``index`` into ``into`` (module docstring): views within
    ``max_deg`` of the face's forward direction, ``min_views`` of them within ``agree``
    (scan units) of their median; the fused point is the inlier lift nearest to the
    inliers' mean (an exact surface point of one view)."""
    out = {
        f: np.array(getattr(into, f))
        for f in ("points", "valid", "spread", "face_id", "bary", "used", "weight")
    }
    out["reason"] = list(into.reason)
    frontal = angles_deg <= max_deg
    for k in index:
        views = np.flatnonzero(lifts.ok[:, k] & frontal)
        if len(views) < min_views:
            out["reason"][k] = (
                f"contour: lifted in {len(views)} views within {max_deg:g} deg of the face's front "
                f"(needs {min_views})"
            )
            continue
        cand = lifts.points[views, k]
        inl = np.linalg.norm(cand - np.median(cand, axis=0), axis=1) <= agree
        if inl.sum() < min_views:
            out["reason"][k] = (
                f"contour: {int(inl.sum())} of {len(views)} near-frontal lifts agree within "
                f"{agree:.3g} units (needs {min_views})"
            )
            continue
        views, cand = views[inl], cand[inl]
        mean = cand.mean(axis=0)
        j = int(np.argmin(np.linalg.norm(cand - mean, axis=1)))
        out["used"][k, views] = True
        out["weight"][k, views] = 1.0 / len(views)
        out["spread"][k] = float(np.sqrt(np.mean(np.sum((cand - mean) ** 2, axis=1))))
        _set(out, k, caster, lifts.face_id[views[j], k], lifts.bary[views[j], k])
    return _done(out)


def _empty(n_lmk: int, n_views: int) -> dict:
    return {
        "points": np.zeros((n_lmk, 3)),
        "valid": np.zeros(n_lmk, dtype=bool),
        "spread": np.zeros(n_lmk),
        "face_id": np.full(n_lmk, -1, dtype=np.int64),
        "bary": np.zeros((n_lmk, 3)),
        "used": np.zeros((n_lmk, n_views), dtype=bool),
        "weight": np.zeros((n_lmk, n_views)),
        "reason": ["not fused"] * n_lmk,
    }


def _set(out: dict, k: int, caster: MeshRaycaster, fid: int, b: np.ndarray) -> None:
    out["face_id"][k], out["bary"][k] = fid, b
    out["points"][k] = b @ caster.vertices[caster.faces[fid]]
    out["valid"][k] = True
    out["reason"][k] = ""


def _done(out: dict) -> Fused:
    return Fused(**{**out, "reason": tuple(out["reason"])})
