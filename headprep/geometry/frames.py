"""Frame conversions between the scan, FLAME and training (GANHead "FLAME6") frames.

- FLAME frame: metres, +y up, face along +z, +x the subject's left.
- Training frame: ``x_train = 6 x_flame + (0, 0, tz)`` with ``tz = -(zmax + zmin) / 2`` of
  ``6 * v_template`` (the template's z-range centred), GANHead's FLAME6 space.
"""

from __future__ import annotations

import numpy as np

TRAIN_SCALE = 6.0


def flame_to_train(v_template: np.ndarray) -> np.ndarray:
    """4x4 similarity mapping FLAME-frame metres to the training frame."""
    z = TRAIN_SCALE * v_template[:, 2]
    T = np.eye(4)
    T[:3, :3] *= TRAIN_SCALE
    T[2, 3] = -(z.max() + z.min()) / 2.0
    return T


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 (similarity) transform to (N, 3) points."""
    return points @ T[:3, :3].T + T[:3, 3]


def similarity(s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 matrix of x -> s R x + t."""
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = t
    return T


def axis_vector(name: str) -> np.ndarray:
    """``"+y"`` -> (0, 1, 0)."""
    sign = -1.0 if name[0] == "-" else 1.0
    v = np.zeros(3)
    v["xyz".index(name[-1])] = sign
    return v


def axes_rotation(up: str, forward: str) -> np.ndarray:
    """Rotation R with R @ up = +y and R @ forward = +z (scan axes -> FLAME axes)."""
    u, f = axis_vector(up), axis_vector(forward)
    if abs(u @ f) > 0.5:
        raise ValueError(f"up {up} and forward {forward} are not perpendicular")
    x = np.cross(u, f)  # FLAME: x = y cross z
    return np.stack([x, u, f])  # rows: images of the FLAME axes in scan coordinates
