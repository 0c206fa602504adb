"""QA picture of a fit: the fitted FLAME mesh over the scan and an error heat map, front and
side, orthographic and deterministic (no OpenGL).

The fitted mesh is ray-cast with the project's embree caster
(:class:`headprep.geometry.raycast.MeshRaycaster`, one ray per pixel centre), shaded with
its interpolated vertex normals. The scan arrives as surface samples (the fit's points),
so it is drawn by a numpy z-buffer point splat; the overlay is a depth test between the
two (the nearer surface wins, the other shows through a quarter).

Layout (two rows: front view from +z, side view from the subject's left, +x), with the
column titles drawn into the top row::

    scan (grey) | fitted FLAME (blue) | overlay (nearer wins) | scan-to-model error

The heat map colours scan points by their distance to the fitted surface, 0 (dark blue) to
``vmax_mm`` (red); points the fit gated out (hair, shoulders, mouth interior) are grey.
"""

from __future__ import annotations

import numpy as np

from headprep.geometry.mesh_sampling import vertex_normals

# Camera rotations (rows: image right, image up, toward the viewer) in the FLAME frame.
VIEWS = {
    "front": np.eye(3),
    "side": np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]),
}
LIGHT = np.array([0.3, 0.4, 1.0]) / np.linalg.norm([0.3, 0.4, 1.0])
COLUMNS = ("scan", "FLAME fit", "overlay: nearer wins", "scan-to-model error")
SCAN_GREY = (0.8, 0.8, 0.8)
FLAME_BLUE = (0.35, 0.55, 0.95)
SHOW_THROUGH = 0.25  # overlay: weight of the farther surface where both cover a pixel


def heat(values: np.ndarray, vmax: float) -> np.ndarray:
    """Blue -> cyan -> yellow -> red colour map of ``values / vmax`` clipped to [0, 1]."""
    t = np.clip(values / vmax, 0.0, 1.0)[:, None]
    stops = np.array([[0.1, 0.1, 0.6], [0.0, 0.8, 0.9], [1.0, 0.9, 0.0], [0.9, 0.05, 0.05]])
    pos = t * (len(stops) - 1)
    i = np.minimum(pos.astype(int)[:, 0], len(stops) - 2)
    f = pos - i[:, None]
    return stops[i] * (1 - f) + stops[i + 1] * f


def splat_depth(
    points: np.ndarray, colors: np.ndarray, view: np.ndarray, size: int, box: tuple, radius: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Orthographic z-buffer splat -> ((size, size, c) float image on white, (size, size)
    depth toward the viewer, -inf where empty).

    Args:
        points: (n, 3) FLAME frame.
        colors: (n, c) in [0, 1]; c = 3, or 3 k for k pictures of the same points at once.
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
    img = np.ones((size * size, colors.shape[1]))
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
    return img.reshape(size, size, -1), zbuf.reshape(size, size)


def splat(points: np.ndarray, colors: np.ndarray, view: np.ndarray, size: int, box: tuple, radius: int = 1):
    """The image of :func:`splat_depth` alone."""
    return splat_depth(points, colors, view, size, box, radius)[0]


def raycast_mesh(
    caster, vnormals: np.ndarray, view: np.ndarray, size: int, box: tuple, base
) -> tuple[np.ndarray, np.ndarray]:
    """Orthographic ray-cast picture of a mesh -> ((size, size, 3) shaded image on white,
    (size, size) depth toward the viewer, -inf where no triangle is hit).

    Pixel (row i, column j) casts one ray through its centre, image-plane point
    ``(cx + half (2 (j + 0.5) / size - 1), cy + half (1 - 2 (i + 0.5) / size))``, along
    ``-view[2]`` (the same pixel grid as :func:`splat_depth`).

    Args:
        caster: :class:`~headprep.geometry.raycast.MeshRaycaster` of the mesh (FLAME frame).
        vnormals: (V, 3) unit vertex normals of the mesh.
        view, size, box: as :func:`splat_depth`.
        base: RGB in [0, 1] of the surface before shading.
    """
    cx, cy, half = box
    k = (np.arange(size) + 0.5) / size
    uu, vv = np.meshgrid(cx + (2 * k - 1) * half, cy + (1 - 2 * k) * half)  # (row, column)
    q = caster.vertices @ view.T
    z0 = float(q[:, 2].max()) + 1.0  # start every ray in front of the mesh
    # 1. rays in the view frame q = (u, v, z0), d = -z; to the FLAME frame by p = view^T q
    origins = np.stack([uu.ravel(), vv.ravel(), np.full(size * size, z0)], axis=1) @ view
    hits = caster.cast(origins, np.broadcast_to(-view[2], origins.shape))
    ok = hits.hit
    # 2. interpolated vertex normals at the hits, two-sided Lambert under the head light
    n = np.einsum("nk,nkd->nd", hits.bary[ok], vnormals[caster.faces[hits.face_id[ok]]])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    img = np.ones((size * size, 3))
    img[ok] = shade(n, view, base)
    depth = np.full(size * size, -np.inf)
    depth[ok] = z0 - hits.t[ok]
    return img.reshape(size, size, 3), depth.reshape(size, size)


def shade(normals: np.ndarray, view: np.ndarray, base) -> np.ndarray:
    """Two-sided Lambert shading with a head light fixed to the camera."""
    lam = np.abs(normals @ view.T @ LIGHT)
    return np.clip(np.asarray(base)[None] * (0.25 + 0.75 * lam[:, None]), 0.0, 1.0)


def _overlay(a: np.ndarray, za: np.ndarray, b: np.ndarray, zb: np.ndarray) -> np.ndarray:
    """Depth-tested overlay of two panels: the nearer surface wins, the farther one shows
    through by :data:`SHOW_THROUGH` (white = empty)."""
    a_front = (za >= zb)[..., None]
    near, far = np.where(a_front, a, b), np.where(a_front, b, a)
    both = (np.isfinite(za) & np.isfinite(zb))[..., None]
    return np.where(both, (1 - SHOW_THROUGH) * near + SHOW_THROUGH * far, near)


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
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """The QA image, (2 size, 4 size, 3) uint8; the same inputs give the same bytes.

    Args:
        scan_pts, scan_nrm: (n, 3) scan surface samples and normals, FLAME frame.
        err_mm: (n,) their distance to the fitted surface in mm.
        kept: (n,) bool, the samples the fit used (others are drawn grey in the heat map).
        flame_V, flame_F: the fitted mesh, FLAME frame.
        size: panel side in pixels.
        vmax_mm: heat map top.
        rng: unused (the mesh is ray-cast, not sampled); kept for the callers' signature.
    """
    from headprep.geometry.raycast import MeshRaycaster

    flame_V = np.asarray(flame_V, dtype=np.float64)
    flame_F = np.asarray(flame_F, dtype=np.int64)
    caster = MeshRaycaster(flame_V, flame_F)
    vn = vertex_normals(flame_V, flame_F)
    rows = []
    for view in VIEWS.values():
        q = flame_V @ view.T
        lo, hi = q.min(0), q.max(0)
        box = ((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.6 * float(max(hi[0] - lo[0], hi[1] - lo[1])))
        grey = shade(scan_nrm, view, SCAN_GREY)
        hot = np.where(kept[:, None], heat(err_mm, vmax_mm), 0.75) * (0.5 + 0.5 * grey)
        both, scan_z = splat_depth(scan_pts, np.hstack([grey, np.clip(hot, 0, 1)]), view, size, box)
        scan_img, hot_img = both[..., :3], both[..., 3:]
        flame_img, flame_z = raycast_mesh(caster, vn, view, size, box, FLAME_BLUE)
        panels = [scan_img, flame_img, _overlay(scan_img, scan_z, flame_img, flame_z), hot_img]
        rows.append(np.concatenate(panels, axis=1))
    img = (np.concatenate(rows, axis=0) * 255 + 0.5).astype(np.uint8)
    img = _colour_bar(img, x0=4 * size - 18, size=size, vmax_mm=vmax_mm)
    return _titles(img, size)


def _titles(img: np.ndarray, size: int) -> np.ndarray:
    """Column titles in the top row's corners and the view name in each row's first panel."""
    from PIL import Image, ImageDraw

    pil = Image.fromarray(img)
    draw = ImageDraw.Draw(pil)
    for c, title in enumerate(COLUMNS):
        draw.text((c * size + 4, 3), title, fill=(0, 0, 0))
    for r, name in enumerate(VIEWS):
        draw.text((4, (r + 1) * size - 14), name, fill=(60, 60, 60))
    return np.asarray(pil, dtype=np.uint8).copy()


def _colour_bar(img: np.ndarray, x0: int, size: int, vmax_mm: float) -> np.ndarray:
    """Draw the heat map's scale (0 at the bottom, ``vmax_mm`` at the top) into the top-right panel."""
    from PIL import Image, ImageDraw

    h = size // 3
    top = 20  # below the column title
    bar = (heat(np.linspace(vmax_mm, 0.0, h), vmax_mm) * 255 + 0.5).astype(np.uint8)
    img[top : top + h, x0 : x0 + 8] = bar[:, None, :]
    pil = Image.fromarray(img)
    draw = ImageDraw.Draw(pil)
    draw.text((x0 - 36, top - 4), f"{vmax_mm:g} mm", fill=(0, 0, 0))
    draw.text((x0 - 10, top - 6 + h), "0", fill=(0, 0, 0))
    return np.asarray(pil, dtype=np.uint8).copy()
