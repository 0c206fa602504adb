"""``qa_sample.png`` for the sample stage: views, normal maps and an occupancy slice.

Row 1: the RGB training views and the winding-number slice on the sagittal plane through
the root joint (horizontal axis z from -1 to 1, the face to the right; vertical axis y,
up; white = outside, dark = inside, red line = the 0.5 level). Row 2: the normal maps and
the near-surface occupancy points within 0.02 of that plane (red = inside, blue =
outside), same axes.
"""

from __future__ import annotations

import numpy as np

SLICE_HALF_WIDTH = 0.02  # training units: near-surface points this close to the plane are drawn
TILE = 160


def _slice_image(w: np.ndarray, threshold: float) -> np.ndarray:
    grey = np.clip(1.0 - w, 0.0, 1.0)
    img = np.repeat((80 + 175 * grey)[..., None], 3, axis=2)
    inside = w > threshold
    edge = np.zeros_like(inside)
    edge[:, 1:] |= inside[:, 1:] != inside[:, :-1]
    edge[1:, :] |= inside[1:, :] != inside[:-1, :]
    img[edge] = (220, 30, 30)
    return img.astype(np.uint8)


def _points_image(out, size: int = 256) -> np.ndarray:
    from headprep.imaging.qa import draw_points

    img = np.full((size, size, 3), 255, dtype=np.uint8)
    n_near = out.n_near_face + out.n_near_rest
    pts = np.asarray(out.occ_points[:n_near], dtype=np.float64)
    lab = np.asarray(out.occ_labels[:n_near]).astype(bool)
    keep = np.abs(pts[:, 0] - out.root_joint[0]) < SLICE_HALF_WIDTH
    pts, lab = pts[keep], lab[keep]
    if len(pts) > 6000:  # drawing cost; every k-th point is enough for a preview
        step = len(pts) // 6000 + 1
        pts, lab = pts[::step], lab[::step]
    uv = np.stack([(pts[:, 2] + 1.0) * 0.5 * size, (1.0 - pts[:, 1]) * 0.5 * size], axis=1)
    return draw_points(img, uv, color=(40, 70, 230), radius=0.8, highlight=lab, highlight_color=(220, 30, 30))


def qa_sample_image(out) -> np.ndarray:
    """uint8 RGB preview of a sample :class:`~headprep.stages.sample.Output`."""
    from headprep.imaging.qa import contact_sheet

    k = len(out.view_yaw)
    deg = np.degrees(out.view_yaw)
    images = [
        *out.view_rgb,
        _slice_image(np.asarray(out.qa_slice), out.inside_threshold),
        *out.view_normal,
        _points_image(out),
    ]
    labels = (
        [f"rgb {i} yaw {deg[i]:.0f}" for i in range(k)]
        + ["winding, x = J0"]
        + [f"normal {i}" for i in range(k)]
        + [f"near pts |x-J0|<{SLICE_HALF_WIDTH}"]
    )
    return contact_sheet(images, labels, tile=TILE, cols=k + 1)
