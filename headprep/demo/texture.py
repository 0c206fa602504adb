"""Texture atlas of the demo scans: a real face photo warped onto the stand-in's UV layout.

The photo is scikit-image's ``astronaut`` (public domain, NASA). dlib's frontal detector and
68-point predictor find its landmarks once (the top-scoring box); a piecewise-affine warp
then moves those points onto the stand-in landmarks' positions in the template's
cylindrical UV space (:func:`headprep.flame.standin.standin_uv`), and a feathered mask
blends the face into a skin tone taken from the photo's cheeks.

Atlas layout (``ATLAS_W`` x ``ATLAS_H`` pixels, row 0 at the top, UV v up): the head's UV
square occupies the top ``HEAD_H`` rows; the bottom ``STRIP_H`` rows hold three patches,
hair, clothing and mouth interior, left to right.

dlib goes through :mod:`headprep.imaging.face2d` (E619 when its 68-point model is not
installed). Errors: E691 dlib finds no face on the photo.
"""

from __future__ import annotations

import logging
from functools import lru_cache

import numpy as np
from scipy.ndimage import gaussian_filter

from headprep.errors import StageError
from headprep.imaging.face2d import detect, landmarks68

LOG = logging.getLogger("headprep")

ATLAS_W = 1024
HEAD_H = 576
STRIP_H = 64
ATLAS_H = HEAD_H + STRIP_H
PATCHES = ("hair", "clothing", "mouth")
HAIR_RGB = (52, 36, 26)
CLOTH_RGB = (38, 52, 88)
MOUTH_RGB = (96, 28, 34)


@lru_cache(maxsize=1)
def astronaut_landmarks() -> tuple[np.ndarray, np.ndarray]:
    """The astronaut photo (512, 512, 3) uint8 and its dlib 68 points (68, 2) (x, y) pixels."""
    from skimage import data

    photo = np.ascontiguousarray(data.astronaut())
    found = detect(photo)  # the top-scoring box (a second, weak one sits on the mission patch)
    if found is None:
        raise StageError(
            "E691",
            "demo: dlib found no face in skimage.data.astronaut()",
            "check the dlib / face_recognition_models installation",
        )
    LOG.debug("astronaut face score %.2f", found.score)
    return photo, landmarks68(photo, found.box, subpixel=1)


def _skin_tone(photo: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Median colour (3,) float in [0, 255] of the cheeks (triangles jaw-nose-mouth)."""
    from skimage.draw import polygon

    samples = []
    for tri in ((1, 36, 31), (15, 45, 35), (2, 31, 48), (14, 35, 54)):
        rr, cc = polygon(pts[list(tri), 1], pts[list(tri), 0], photo.shape[:2])
        samples.append(photo[rr, cc])
    return np.median(np.vstack(samples).astype(np.float64), axis=0)


def _ring(centre: np.ndarray, radii: np.ndarray, scale: float, n: int = 20) -> np.ndarray:
    a = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    return centre + scale * radii * np.stack([np.cos(a), np.sin(a)], axis=1)


def _face_alpha(shape: tuple[int, int], pts: np.ndarray) -> np.ndarray:
    """Feathered face mask in photo space: jaw line, then just above the brows."""
    from skimage.draw import polygon

    brow_lift = 0.2 * np.linalg.norm(pts[27] - pts[30])
    brows = pts[26:16:-1] - np.array([0.0, brow_lift])
    mid = 0.5 * (pts[21] + pts[22])
    brows[[0, -1]] = mid + 0.85 * (brows[[0, -1]] - mid)  # keep the temples' hair out
    outline = np.vstack([pts[0:17], brows])
    mask = np.zeros(shape)
    rr, cc = polygon(outline[:, 1], outline[:, 0], shape)
    mask[rr, cc] = 1.0
    return np.clip(gaussian_filter(mask, 3.0) * 1.6 - 0.3, 0.0, 1.0)


@lru_cache(maxsize=4)
def _head_texture_cached(lmk_uv_bytes: bytes) -> np.ndarray:
    from scipy.ndimage import map_coordinates
    from skimage.transform import PiecewiseAffineTransform, SimilarityTransform

    lmk_uv = np.frombuffer(lmk_uv_bytes, dtype=np.float64).reshape(68, 2)
    photo, src = astronaut_landmarks()
    # Landmark targets in head-texture pixels (x = column, y = row; texel centres at +0.5).
    dst = np.stack([lmk_uv[:, 0] * ATLAS_W - 0.5, (1.0 - lmk_uv[:, 1]) * HEAD_H - 0.5], axis=1)
    # Rings of extra anchors around the face, mapped by the best similarity, extend the
    # warp smoothly beyond the landmarks' hull (forehead, temples, neck).
    sim = SimilarityTransform.from_estimate(src, dst)
    centre = 0.5 * (src.min(0) + src.max(0))
    radii = 0.5 * (src.max(0) - src.min(0))
    extra_src = np.vstack([_ring(centre, radii, 1.35), _ring(centre, radii, 2.2, 24)])
    tform = PiecewiseAffineTransform.from_estimate(
        np.vstack([dst, sim(extra_src)]), np.vstack([src, extra_src])
    )
    # The face mask lies inside the first ring: warp only that ring's bounding box.
    box = sim(_ring(centre, radii, 1.35))
    x0, y0 = np.maximum(np.floor(box.min(0)).astype(int) - 4, 0)
    x1 = min(int(np.ceil(box[:, 0].max())) + 4, ATLAS_W)
    y1 = min(int(np.ceil(box[:, 1].max())) + 4, HEAD_H)
    yy, xx = np.mgrid[y0:y1, x0:x1]
    src_xy = tform(np.stack([xx.ravel(), yy.ravel()], axis=1).astype(np.float64))
    coords = [src_xy[:, 1], src_xy[:, 0]]
    alpha_photo = _face_alpha(photo.shape[:2], src)
    a = map_coordinates(alpha_photo, coords, order=1, mode="constant", cval=0.0).reshape(xx.shape)
    rgb = np.stack(
        [
            map_coordinates(photo[..., c].astype(np.float64) / 255.0, coords, order=1, mode="nearest")
            for c in range(3)
        ],
        axis=-1,
    ).reshape(*xx.shape, 3)
    # Skin tone: the median colour of the warped face (a robust mean of its skin).
    inner = a > 0.9
    skin = np.median(rgb[inner], axis=0) if inner.sum() > 100 else _skin_tone(photo, src) / 255.0
    rng = np.random.default_rng(7)
    noise = gaussian_filter(
        rng.standard_normal((HEAD_H, ATLAS_W)), 12.0, mode=("nearest", "wrap")
    )  # seamless in u
    mottling = 1.0 + 0.015 * noise / max(noise.std(), 1e-12)
    out = np.clip(skin[None, None, :] * mottling[..., None], 0.0, 1.0)
    region = out[y0:y1, x0:x1]
    out[y0:y1, x0:x1] = rgb * a[..., None] + region * (1.0 - a[..., None])
    return np.clip(np.round(out * 255.0), 0, 255).astype(np.uint8)


def head_texture(lmk_uv: np.ndarray) -> np.ndarray:
    """(HEAD_H, ATLAS_W, 3) uint8 head texture for landmarks at ``lmk_uv`` (68, 2) (v up)."""
    return _head_texture_cached(np.ascontiguousarray(lmk_uv, dtype=np.float64).tobytes()).copy()


def _patch(rgb: tuple[int, int, int], h: int, w: int, rng: np.random.Generator, streaks: float) -> np.ndarray:
    """A noisy colour patch; ``streaks`` > 0 stretches the noise vertically (hair)."""
    noise = gaussian_filter(rng.standard_normal((h, w)), (3.0 + streaks, 1.0))
    noise /= max(noise.std(), 1e-12)
    img = np.asarray(rgb, dtype=np.float64)[None, None, :] * (1.0 + 0.12 * noise[..., None])
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def build_atlas(lmk_uv: np.ndarray) -> np.ndarray:
    """(ATLAS_H, ATLAS_W, 3) uint8 atlas: head texture above, hair / clothing / mouth below."""
    atlas = np.zeros((ATLAS_H, ATLAS_W, 3), dtype=np.uint8)
    atlas[:HEAD_H] = head_texture(lmk_uv)
    rng = np.random.default_rng(11)
    w = ATLAS_W // len(PATCHES)
    colours = {"hair": (HAIR_RGB, 6.0), "clothing": (CLOTH_RGB, 0.0), "mouth": (MOUTH_RGB, 0.0)}
    for k, name in enumerate(PATCHES):
        rgb, streaks = colours[name]
        x1 = ATLAS_W if k == len(PATCHES) - 1 else (k + 1) * w
        atlas[HEAD_H:, k * w : x1] = _patch(rgb, STRIP_H, x1 - k * w, rng, streaks)
    return atlas


def head_uv_to_atlas(uv: np.ndarray) -> np.ndarray:
    """Map head UVs in [0, 1]^2 into the atlas's head region."""
    out = np.array(uv, dtype=np.float64)
    out[:, 1] = STRIP_H / ATLAS_H + out[:, 1] * (HEAD_H / ATLAS_H)
    return out


def patch_uv(name: str, local: np.ndarray) -> np.ndarray:
    """Map local coordinates in [0, 1]^2 into the named strip patch (inset by 4 texels)."""
    k = PATCHES.index(name)
    w = ATLAS_W // len(PATCHES)
    x0, x1 = k * w + 4, (ATLAS_W if k == len(PATCHES) - 1 else (k + 1) * w) - 4
    y0, y1 = 4, STRIP_H - 4  # rows from the bottom of the atlas
    loc = np.clip(np.asarray(local, dtype=np.float64), 0.0, 1.0)
    u = (x0 + loc[:, 0] * (x1 - x0)) / ATLAS_W
    v = (y0 + loc[:, 1] * (y1 - y0)) / ATLAS_H
    return np.stack([u, v], axis=1)
