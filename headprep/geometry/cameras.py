"""Pinhole cameras in the OpenCV convention (pure numpy functions).

Conventions used by every artifact that stores a camera:

- **Camera frame (OpenCV)**: +x image right, +y image down, +z the viewing direction (into
  the scene). A point X_cam projects to pixel ``(u, v) = (fx x/z + cx, fy y/z + cy)``.
- **Pixel coordinates**: ``u`` is the column, ``v`` the row (row 0 at the top); the
  **centre** of pixel ``(row i, column j)`` is at ``(u, v) = (j, i)`` (OpenCV / dlib). So the
  image centre of a ``W x H`` image is ``((W - 1) / 2, (H - 1) / 2)``.
- **camera-to-world** ``c2w`` (4x4): maps camera-frame points to the world (here: the scan
  frame, in scan units); its columns 0-2 are the camera axes in world coordinates and
  column 3 is the camera centre. ``w2c = inv(c2w)``.
- **Depth** is the camera-frame ``z`` of the surface point (not the ray length).

OpenGL (pyrender) cameras look along -z with +y up: ``c2w_gl = c2w_cv @ diag(1, -1, -1, 1)``,
and OpenGL puts the centre of pixel ``j`` at ``j + 0.5``, hence ``cx_gl = cx + 0.5``.
"""

from __future__ import annotations

import numpy as np

CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def intrinsics(focal: float, width: int, height: int) -> np.ndarray:
    """3x3 K with square pixels and the principal point at the image centre."""
    return np.array(
        [[focal, 0.0, (width - 1) / 2.0], [0.0, focal, (height - 1) / 2.0], [0.0, 0.0, 1.0]],
        dtype=np.float64,
    )


def focal_from_fov(fov_deg: float, size: int) -> float:
    """Focal length in pixels for a horizontal field of view over ``size`` pixels."""
    return 0.5 * size / np.tan(np.deg2rad(fov_deg) / 2.0)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """OpenCV camera-to-world at ``eye`` looking at ``target``; ``up`` appears up in the image.

    Returns:
        (4, 4) float64: columns x (image right), y (image down), z (view direction), centre.
    """
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    nx = np.linalg.norm(x)
    if nx < 1e-9:
        raise ValueError("look_at: up is parallel to the viewing direction")
    x /= nx
    y = np.cross(z, x)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = x, y, z, eye
    return c2w


def orbit_direction(up: np.ndarray, forward: np.ndarray, yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """Unit vector from the target towards the camera.

    Yaw turns about ``up``; positive yaw moves the camera towards the subject's left
    (``left = up x forward``). Positive pitch moves the camera up (it looks down).
    """
    up = np.asarray(up, dtype=np.float64)
    forward = np.asarray(forward, dtype=np.float64)
    left = np.cross(up, forward)
    yaw, pitch = np.deg2rad(yaw_deg), np.deg2rad(pitch_deg)
    horiz = np.cos(yaw) * forward + np.sin(yaw) * left
    d = np.cos(pitch) * horiz + np.sin(pitch) * up
    return d / np.linalg.norm(d)


def project(K: np.ndarray, c2w: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project world points; returns (N, 2) pixel coordinates and (N,) depths."""
    w2c = np.linalg.inv(c2w)
    cam = points @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[:, 2]
    uv = np.stack([K[0, 0] * cam[:, 0] / z + K[0, 2], K[1, 1] * cam[:, 1] / z + K[1, 2]], axis=1)
    return uv, z


def pixel_rays(K: np.ndarray, c2w: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-frame rays through pixel coordinates ``uv`` (N, 2), OpenCV pixel centres.

    Returns:
        origins (N, 3) (the camera centre), unit directions (N, 3), and implicitly the
        depth of a hit at distance t is ``t * (dir . z_cam)``.
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    d_cam = np.stack(
        [(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(uv))], axis=1
    )
    d = d_cam @ c2w[:3, :3].T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    origins = np.broadcast_to(c2w[:3, 3], d.shape).copy()
    return origins, d


def pixel_grid(width: int, height: int, box: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """(N, 2) pixel-centre coordinates (u, v), row-major, optionally inside ``box``
    = (u0, v0, u1, v1) (end exclusive)."""
    u0, v0, u1, v1 = box if box is not None else (0, 0, width, height)
    vv, uu = np.mgrid[v0:v1, u0:u1]
    return np.stack([uu.ravel(), vv.ravel()], axis=1).astype(np.float64)


def projected_box(
    K: np.ndarray, c2w: np.ndarray, lo: np.ndarray, hi: np.ndarray, width: int, height: int, pad: int = 2
) -> tuple[int, int, int, int]:
    """Pixel box (u0, v0, u1, v1) covering the projection of an axis-aligned world box.

    Falls back to the whole image when part of the box lies behind the camera.
    """
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    uv, z = project(K, c2w, corners)
    if (z <= 0).any():
        return 0, 0, width, height
    u0 = int(np.clip(np.floor(uv[:, 0].min()) - pad, 0, width))
    v0 = int(np.clip(np.floor(uv[:, 1].min()) - pad, 0, height))
    u1 = int(np.clip(np.ceil(uv[:, 0].max()) + pad + 1, 0, width))
    v1 = int(np.clip(np.ceil(uv[:, 1].max()) + pad + 1, 0, height))
    return u0, v0, u1, v1
