"""dlib face detection and 68-point landmarks on rendered images.

- Detector: dlib's HOG frontal face detector; the top-scoring box is kept (dlib can return
  a second, weak box, e.g. on the astronaut's mission patch).
- Fallback detector (:func:`detect_cnn`): dlib's CNN (MMOD) face detector
  ``mmod_human_face_detector.dat`` from the same package. It finds faces HOG misses
  (oblique, low contrast) but costs ~1.5-1.8 s per 512 px view on one core (HOG: ~0.1 s),
  so the landmarks stage calls it only when HOG finds no face in any view.
- Predictor: the 68-point iBUG model shipped by the PyPI package
  ``face-recognition-models`` (found without importing it: its import needs
  ``pkg_resources``).
- dlib returns integer points. For sub-pixel positions the face crop is upsampled
  bilinearly by ``subpixel`` and the predictor runs on the crop; points map back with the
  pixel-centre rule ``x = (x' + 0.5) / s - 0.5``.
- Pixel coordinates: ``(u, v)`` = (column, row), pixel centres at integers (see
  :mod:`headprep.geometry.cameras`).
- Every image handed to dlib is made C-contiguous first: on negative-stride arrays (what
  pyrender returns) dlib's detector silently finds nothing.
"""

from __future__ import annotations

import functools
import importlib.util
import os
from dataclasses import dataclass

import numpy as np

from headprep.errors import StageError


@dataclass(frozen=True)
class Detection:
    """The top face box of an image: (left, top, right, bottom) pixels and dlib's score."""

    box: tuple[int, int, int, int]
    score: float


def model_path(name: str = "shape_predictor_68_face_landmarks.dat") -> str:
    """Path of one of dlib's models shipped by ``face-recognition-models`` (default: the
    68-point predictor)."""
    spec = importlib.util.find_spec("face_recognition_models")
    if spec is None or not spec.submodule_search_locations:
        raise StageError(
            "E619",
            "dlib's 68-point landmark model is not installed",
            "pip install face-recognition-models==0.3.0",
        )
    return os.path.join(spec.submodule_search_locations[0], "models", name)


def predictor_path() -> str:
    """Path of ``shape_predictor_68_face_landmarks.dat``."""
    return model_path()


@functools.lru_cache(maxsize=1)
def _cnn():
    import dlib

    return dlib.cnn_face_detection_model_v1(model_path("mmod_human_face_detector.dat"))


def detect_cnn(image: np.ndarray, threshold: float = 0.5, upsample: int = 0) -> Detection | None:
    """The most confident face of dlib's CNN detector, or None below ``threshold``."""
    found = _cnn()(np.ascontiguousarray(image, dtype=np.uint8), int(upsample))
    if len(found) == 0:
        return None
    best = max(found, key=lambda d: d.confidence)
    if best.confidence < threshold:
        return None
    r = best.rect
    return Detection((r.left(), r.top(), r.right(), r.bottom()), float(best.confidence))


@functools.lru_cache(maxsize=1)
def _detector():
    import dlib

    return dlib.get_frontal_face_detector()


@functools.lru_cache(maxsize=1)
def _predictor():
    import dlib

    return dlib.shape_predictor(predictor_path())


def detect(image: np.ndarray, upsample: int = 1, threshold: float = 0.0) -> Detection | None:
    """Top-scoring frontal face of an RGB uint8 image, or None when no box scores above
    ``threshold``."""
    return _run(np.ascontiguousarray(image, dtype=np.uint8), upsample, threshold)


def _run(img: np.ndarray, upsample: int, threshold: float) -> Detection | None:
    rects, scores, _ = _detector().run(img, int(upsample), float(threshold))
    if len(rects) == 0:
        return None
    best = int(np.argmax(scores))
    r = rects[best]
    return Detection((r.left(), r.top(), r.right(), r.bottom()), float(scores[best]))


def landmarks68(image: np.ndarray, box: tuple[int, int, int, int], subpixel: int = 4) -> np.ndarray:
    """68 iBUG points (68, 2) float64 (u, v) for the face in ``box``.

    Args:
        image: (H, W, 3) uint8 RGB.
        box: (left, top, right, bottom) from :func:`detect`.
        subpixel: upsampling factor of the face crop (1 = dlib's integer points).
    """
    import cv2
    import dlib

    img = np.ascontiguousarray(image, dtype=np.uint8)
    left, top, right, bottom = box
    if subpixel <= 1:
        shape = _predictor()(img, dlib.rectangle(left, top, right, bottom))
        return np.array([[p.x, p.y] for p in shape.parts()], dtype=np.float64)
    h, w = img.shape[:2]
    pad = int(0.25 * max(right - left, bottom - top)) + 2
    x0, y0 = max(left - pad, 0), max(top - pad, 0)
    x1, y1 = min(right + pad + 1, w), min(bottom + pad + 1, h)
    crop = img[y0:y1, x0:x1]
    s = int(subpixel)
    big = np.ascontiguousarray(
        cv2.resize(crop, (crop.shape[1] * s, crop.shape[0] * s), interpolation=cv2.INTER_LINEAR)
    )

    def up(c: float, off: int) -> int:
        return int(round((c - off + 0.5) * s - 0.5))

    rect = dlib.rectangle(up(left, x0), up(top, y0), up(right, x0), up(bottom, y0))
    shape = _predictor()(big, rect)
    pts = np.array([[p.x, p.y] for p in shape.parts()], dtype=np.float64)
    pts = (pts + 0.5) / s - 0.5
    pts[:, 0] += x0
    pts[:, 1] += y0
    return pts
