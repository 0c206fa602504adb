"""QA picture of a fit: the fitted FLAME mesh over the scan and an error heat map, front and
side, drawn by an orthographic numpy z-buffer point splat (no OpenGL, deterministic).

Layout (two rows: front view from +z, side view from the subject's left, +x)::

    scan (grey) | fitted FLAME (blue) | overlay (nearest surface wins) | scan-to-model error

The heat map colours scan points by their distance to the fitted surface, 0 (dark blue) to
``vmax_mm`` (red); points the fit gated out (hair, shoulders, mouth interior) are grey.
"""

from __future__ import annotations

import numpy as np

from headprep.fit.correspond import triangle_normals

# Camera rotations (rows: image right, image up, toward the viewer) in the FLAME frame.
VIEWS = {
    "front": np.eye(3),
    "side": np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]),
}
LIGHT = np.array([0.3, 0.4, 1.0]) / np.linalg.norm([0.3, 0.4, 1.0])


def surface_points(
    V: np.ndarray, F: np.ndarray, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` area-uniform points on a mesh with their face normals."""
    tri = V[F]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    area = np.where(np.isfinite(area), area, 0.0)
    fid = rng.choice(len(F), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    sq = np.sqrt(r1)
    bary = np.stack([1 - sq, sq * (1 - r2), sq * r2], axis=1)
    return np.einsum("nk,nkd->nd", bary, tri[fid]), triangle_normals(V, F)[fid]


def heat(values: np.ndarray, vmax: float) -> np.ndarray:
    """Blue -> cyan -> yellow -> red colour map of ``values / vmax`` clipped to [0, 1]."""
    t = np.clip(values / vmax, 0.0, 1.0)[:, None]
    stops = np.array([[0.1, 0.1, 0.6], [0.0, 0.8, 0.9], [1.0, 0.9, 0.0], [0.9, 0.05, 0.05]])
    pos = t * (len(stops) - 1)
    i = np.minimum(pos.astype(int)[:, 0], len(stops) - 2)
    f = pos - i[:, None]
    return stops[i] * (1 - f) + stops[i + 1] * f


def splat(points: np.ndarray, colors: np.ndarray, view: np.ndarray, size: int, box: tuple, radius: int = 1):
    """Orthographic z-buffer splat -> (size, size, 3) float image (white background).

    Args:
        points: (n, 3) FLAME frame.
        colors: (n, 3) in [0, 1].
        view: (3, 3) rotation rows = image right, image up, toward the viewer.
        size: image side in pixels.
        box: (cx, cy, half) image-plane square to show.
        radius: splat half-width in pixels.
    """
    q = points @ view.T
    cx, cy, half = box
    px = ((q[:, 0] - cx) / (2 * half) + 0.5) * size
    py = (0.5 - (q[:, 1] - cy) / (2 * half)) * size
    depth = q[:, 2]
    img = np.ones((size * size, 3))
    zbuf = np.full(size * size, -np.inf)
    fin = np.isfinite(depth) & np.isfinite(px) & np.isfinite(py)
    ix0 = np.floor(np.where(fin, px, -1e9)).astype(np.int64)
    iy0 = np.floor(np.where(fin, py, -1e9)).astype(np.int64)
    # One sort by (pixel, depth) serves every offset: a shift adds the same constant to the
    # pixel index of every point that stays inside the image.
    rank = np.argsort(np.argsort(depth)) / (2.0 * max(len(depth), 1))
    order = np.argsort(iy0 * size + ix0 + rank)
    ix0, iy0, depth_s, col_s = ix0[order], iy0[order], depth[order], colors[order]
    for dx in range(-radius, radius + 1):
        for dy in range(-radius, radius + 1):
            ix, iy = ix0 + dx, iy0 + dy
            ok = (ix >= 0) & (ix < size) & (iy >= 0) & (iy < size)
            pix = (iy * size + ix)[ok]
            last = np.r_[pix[1:] != pix[:-1], True]  # the nearest point of each pixel
            pix_l, d_l = pix[last], depth_s[ok][last]
            better = d_l > zbuf[pix_l]
            zbuf[pix_l[better]] = d_l[better]
            img[pix_l[better]] = col_s[ok][last][better]
    return img.reshape(size, size, 3)


def shade(normals: np.ndarray, view: np.ndarray, base) -> np.ndarray:
    """Two-sided Lambert shading with a head light fixed to the camera."""
    lam = np.abs(normals @ view.T @ LIGHT)
    return np.clip(np.asarray(base)[None] * (0.25 + 0.75 * lam[:, None]), 0.0, 1.0)


def _blend(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Half-transparent overlay of two panels (white = empty)."""
    ea, eb = (a == 1.0).all(-1, keepdims=True), (b == 1.0).all(-1, keepdims=True)
    return np.where(ea, b, np.where(eb, a, 0.5 * a + 0.5 * b))


def render_qa(
    scan_pts: np.ndarray,
    scan_nrm: np.ndarray,
    err_mm: np.ndarray,
    kept: np.ndarray,
    flame_V: np.ndarray,
    flame_F: np.ndarray,
    *,
    size: int = 256,
    vmax_mm: float = 5.0,
    rng: np.random.Generator,
) -> np.ndarray:
    """The QA image, (2 size, 4 size, 3) uint8.

    Args:
        scan_pts, scan_nrm: (n, 3) scan surface samples and normals, FLAME frame.
        err_mm: (n,) their distance to the fitted surface in mm.
        kept: (n,) bool, the samples the fit used (others are drawn grey in the heat map).
        flame_V, flame_F: the fitted mesh, FLAME frame.
        size: panel side in pixels.
        vmax_mm: heat map top.
        rng: sampler of the mesh surface points.
    """
    fpts, fnrm = surface_points(flame_V, flame_F, max(20000, 2 * size * size // 3), rng)
    rows = []
    for view in VIEWS.values():
        q = flame_V @ view.T
        lo, hi = q.min(0), q.max(0)
        box = ((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.6 * float(max(hi[0] - lo[0], hi[1] - lo[1])))
        grey = shade(scan_nrm, view, (0.8, 0.8, 0.8))
        blue = shade(fnrm, view, (0.35, 0.55, 0.95))
        hot = np.where(kept[:, None], heat(err_mm, vmax_mm), 0.75) * (0.5 + 0.5 * grey)
        scan_img, flame_img = splat(scan_pts, grey, view, size, box), splat(fpts, blue, view, size, box)
        panels = [
            scan_img,
            flame_img,
            _blend(scan_img, flame_img),
            splat(scan_pts, np.clip(hot, 0, 1), view, size, box),
        ]
        rows.append(np.concatenate(panels, axis=1))
    img = (np.concatenate(rows, axis=0) * 255 + 0.5).astype(np.uint8)
    return _colour_bar(img, x0=4 * size - 18, size=size, vmax_mm=vmax_mm)


def _colour_bar(img: np.ndarray, x0: int, size: int, vmax_mm: float) -> np.ndarray:
    """Draw the heat map's scale (0 at the bottom, ``vmax_mm`` at the top) into the top-right panel."""
    from PIL import Image, ImageDraw

    h = size // 3
    bar = (heat(np.linspace(vmax_mm, 0.0, h), vmax_mm) * 255 + 0.5).astype(np.uint8)
    img[8 : 8 + h, x0 : x0 + 8] = bar[:, None, :]
    pil = Image.fromarray(img)
    draw = ImageDraw.Draw(pil)
    draw.text((x0 - 36, 4), f"{vmax_mm:g} mm", fill=(0, 0, 0))
    draw.text((x0 - 10, 2 + h), "0", fill=(0, 0, 0))
    return np.asarray(pil, dtype=np.uint8).copy()
