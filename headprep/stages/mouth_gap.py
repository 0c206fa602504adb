"""Inner-lip landmarks that fall into the gap between the lips (a helper of ``landmarks``).

The iBUG inner-lip points (60-67) lie on the rim of the mouth opening. dlib's 2D error
(2-10 px at the demo's scale) often puts them a pixel or two inside the dark gap between
the lips, and the ray through such a point passes the rim and hits the mouth's inside or
the far lip, 5-10 mm behind the rim. Averaging such lifts over views does not help: every
view makes the same mistake.

Rule, per view: the rendered depth is opened (a grey-scale erosion then dilation with a
square of side ``2r + 1`` px, ``r`` the gap half width in pixels at the face's depth). A
pixel more than ``depth_tol`` behind the opened depth is *in a gap*: a narrow hollow the
opening bridges. An inner-lip point on a gap pixel moves along the segment towards its
outer-lip partner (61 -> 50, 62 -> 51, 63 -> 52, 65 -> 56, 66 -> 57, 67 -> 58; the corners
60 -> 48 and 64 -> 54) to the first pixel that is covered and not in a gap: the rim of its
own lip. Its ray is cast from there (``lift.RIM``). Points off the gap are left alone; a
walk that finds no rim leaves the point where it was.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

PARTNER = {60: 48, 61: 50, 62: 51, 63: 52, 64: 54, 65: 56, 66: 57, 67: 58}  # inner -> outer lip
LIPS = np.arange(48, 68)


def gap_mask(depth: np.ndarray, mask: np.ndarray, radius_px: int, depth_tol: float) -> np.ndarray:
    """(H, W) bool: covered pixels more than ``depth_tol`` behind the opened depth."""
    d = np.where(mask, depth, np.inf)
    opened = ndimage.grey_opening(d, size=2 * radius_px + 1)
    with np.errstate(invalid="ignore"):
        return mask & (d - opened > depth_tol)


def bridge(
    pts2d: np.ndarray,
    detected: np.ndarray,
    depth: np.ndarray,
    mask: np.ndarray,
    K: np.ndarray,
    half_width: float,
    depth_tol: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Move inner-lip points that sit in a mouth gap to their lip's rim (module docstring).

    Args:
        pts2d: (V, 68, 2) pixels; detected: (V,) views with points; depth: (V, H, W) z-depth
        in scan units; mask: (V, H, W); K: (V, 3, 3); half_width, depth_tol: scan units.

    Returns:
        (V, 68, 2) the points to cast (a copy) and (V, 68) bool, the points moved.
    """
    out = np.array(pts2d, dtype=np.float64, copy=True)
    moved = np.zeros(out.shape[:2], dtype=bool)
    if half_width <= 0:
        return out, moved
    h, w = depth.shape[1:]
    for v in np.flatnonzero(detected):
        lips = out[v, LIPS]
        if not np.isfinite(lips).all() or not mask[v].any():
            continue
        z = float(np.median(depth[v][mask[v]]))
        r = max(1, int(np.ceil(half_width * K[v][0, 0] / z)))
        # Work on a crop around the lips (the opening is local).
        u0, v0 = np.maximum(np.floor(lips.min(0)).astype(int) - 3 * r, 0)
        u1 = min(int(np.ceil(lips[:, 0].max())) + 3 * r + 1, w)
        v1 = min(int(np.ceil(lips[:, 1].max())) + 3 * r + 1, h)
        if u1 <= u0 or v1 <= v0:
            continue
        m = mask[v, v0:v1, u0:u1]
        gap = gap_mask(depth[v, v0:v1, u0:u1], m, r, depth_tol)
        for k, p in PARTNER.items():
            a, b = out[v, k], out[v, p]
            uu, vv = np.rint(a).astype(int) - (u0, v0)
            if not (0 <= vv < gap.shape[0] and 0 <= uu < gap.shape[1]) or not gap[vv, uu]:
                continue
            n = int(np.ceil(np.linalg.norm(b - a))) + 1
            for t in np.linspace(0.0, 1.0, n + 1)[1:]:
                q = a + t * (b - a)
                qu, qv = np.rint(q).astype(int) - (u0, v0)
                if not (0 <= qv < gap.shape[0] and 0 <= qu < gap.shape[1]):
                    break
                if m[qv, qu] and not gap[qv, qu]:
                    # That pixel's centre: the rendered depth judged the centre, and a ray
                    # off it, at the gap's edge, can still slip in.
                    out[v, k] = (qu + u0, qv + v0)
                    moved[v, k] = True
                    break
    return out, moved
