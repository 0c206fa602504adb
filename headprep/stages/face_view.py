"""The face view of the landmarks stage: one more render, aimed at the face.

The render stage's ring is fixed in the scan's axes (yaw -30 .. +30, pitch +-15 about the
declared or probed forward axis), so a head turned or tilted by 5-12 deg in its scan has no
view that sees it from the front, and dlib's 68-point predictor is at its best only on
near-frontal faces: on the 8 demo scans its inner-51 median in 2D is 1.2-3.0 % of the
inter-ocular distance in the ring's yaw 0 view and 1.4-1.8 % in a view aimed along the
face's own front (``benchmarks/RESULTS.md``, "The face view"). After the ring's first fusion the
landmarks stage therefore renders one view along the face's forward direction (the normal of
the eye-corner / mouth-corner plane) at the inner landmarks' centre, with the ring's
intrinsics, image size and camera distance (ray cast with embree, whatever rendered the ring),
and treats it as one more view (named ``face``).

:class:`ViewSet` is what the landmarks stage reads of a render: the ring's arrays, or the ring
with the face view appended.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from headprep.geometry.cameras import look_at
from headprep.geometry.frames import axis_vector
from headprep.imaging import backends as rb

FACE_VIEW = "face"


@dataclass(frozen=True)
class ViewSet:
    """V views as the landmarks stage uses them (scan frame, scan units)."""

    view_names: tuple[str, ...]
    K: np.ndarray  # (V, 3, 3)
    c2w: np.ndarray  # (V, 4, 4)
    mask: np.ndarray  # (V, S, S) bool
    depth: np.ndarray  # (V, S, S) float64, camera z, scan units, 0 = background
    images: np.ndarray  # (V, S, S, 3) uint8: the image dlib reads (lit or unlit)

    @classmethod
    def of_render(cls, rend, use_lit: bool) -> ViewSet:
        return cls(
            tuple(rend.view_names),
            np.asarray(rend.K, dtype=np.float64),
            np.asarray(rend.c2w, dtype=np.float64),
            rend.mask,
            rend.depth.astype(np.float64),
            rend.rgb_lit if use_lit else rend.rgb_unlit,
        )

    def appended(self, name: str, K, c2w, mask, depth, image) -> ViewSet:
        return ViewSet(
            (*self.view_names, name),
            np.concatenate([self.K, K[None]]),
            np.concatenate([self.c2w, c2w[None]]),
            np.concatenate([self.mask, mask[None]]),
            np.concatenate([self.depth, depth[None]]),
            np.concatenate([self.images, image[None]]),
        )


def face_camera(views: ViewSet, up_axis: str, target: np.ndarray, forward: np.ndarray):
    """K (3, 3) and c2w (4, 4) of a camera on ``forward`` (unit) from ``target``, at the
    ring's median camera distance, with the ring's intrinsics and the scan's up axis up;
    None when the face looks along the up axis (no image up)."""
    dist = float(np.median(np.linalg.norm(views.c2w[:, :3, 3] - target, axis=1)))
    up = axis_vector(up_axis)
    if abs(float(forward @ up)) > 0.95:
        return None
    return views.K[0].copy(), look_at(target + dist * forward, target, up)


def render_face_view(scan, caster, rend, views: ViewSet, target, forward, use_lit: bool) -> ViewSet | None:
    """``views`` with the face view appended (module docstring); None without a camera or
    when the face view sees nothing of the scan."""
    cam = face_camera(views, rend.up, target, forward)
    if cam is None:
        return None
    K, c2w = cam
    size = views.images.shape[1]
    sd = rb.SceneData(scan, caster)
    # embree whatever rendered the ring: it reuses the stage's ray caster, where a GL backend
    # would upload the whole mesh again for one view (0.8 s at 1M faces).
    backend = rb.make_backend(sd, "embree")
    try:
        # Unlit (textured scans): no shading, so no vertex normals (0.65 s at 1M faces).
        ambient = rend.ambient if rend.ambient is not None else 0.0
        buf = backend.render(K, c2w, size, size, ambient, shaded=use_lit)
    finally:
        backend.close()
    if not buf.mask.any():
        return None
    image = buf.lit if use_lit else buf.albedo
    return views.appended(FACE_VIEW, K, c2w, buf.mask, np.asarray(buf.depth, dtype=np.float64), image)
