"""Closed-form similarity alignment (Umeyama) with trimmed outlier rejection.

The fit maps FLAME mean-shape landmarks (source, metres) onto lifted scan landmarks
(target, scan units): ``target ~ s R source + t``. The scale is either estimated or held
at a known value (the declared scan unit): the rotation of the weighted Procrustes problem
does not depend on the scale, so a fixed scale only changes ``t``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Similarity:
    """``y = s R x + t``.

    Attributes:
        s: scale (target units per source unit).
        R: (3, 3) rotation, det +1.
        t: (3,) translation in target units.
        inliers: (n,) bool, the pairs kept by the trimming (all True without trimming).
        rms: RMS residual of the inliers, in target units.
        iterations: trimming rounds run.
    """

    s: float
    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray
    rms: float
    iterations: int = 1

    def apply(self, x: np.ndarray) -> np.ndarray:
        return self.s * x @ self.R.T + self.t

    def matrix(self) -> np.ndarray:
        """4x4 matrix of ``x -> s R x + t``."""
        T = np.eye(4)
        T[:3, :3] = self.s * self.R
        T[:3, 3] = self.t
        return T

    def inverse_matrix(self) -> np.ndarray:
        """4x4 matrix of ``y -> R^T (y - t) / s``."""
        T = np.eye(4)
        T[:3, :3] = self.R.T / self.s
        T[:3, 3] = -self.R.T @ self.t / self.s
        return T


def umeyama(
    src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None, scale: float | None = None
) -> tuple[float, np.ndarray, np.ndarray]:
    """Weighted least-squares similarity ``dst ~ s R src + t`` (Umeyama 1991).

    Args:
        src: (n, 3) source points.
        dst: (n, 3) target points.
        weights: (n,) non-negative weights (uniform when None).
        scale: hold the scale at this value instead of estimating it.

    Returns:
        (s, R, t) with R a proper rotation (the reflection guard flips the smallest axis).
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    mu_x = w @ src
    mu_y = w @ dst
    xc = src - mu_x
    yc = dst - mu_y
    # cov[i, j] = sum_n w_n yc[n, i] xc[n, j]
    cov = np.einsum("n,ni,nj->ij", w, yc, xc)
    U, D, Vt = np.linalg.svd(cov)
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2] = -1.0
    R = (U * S) @ Vt
    if scale is None:
        var_x = float(w @ (xc**2).sum(1))
        scale = float((D * S).sum() / var_x)
    t = mu_y - scale * R @ mu_x
    return float(scale), R, t


def robust_similarity(
    src: np.ndarray,
    dst: np.ndarray,
    weights: np.ndarray | None = None,
    *,
    scale: float | None = None,
    trim: float = 2.5,
    max_iter: int = 10,
    min_inliers: int = 6,
) -> Similarity:
    """Umeyama with iterative trimming: drop pairs whose residual exceeds ``trim`` x the
    median residual, refit, repeat until the inlier set is stable.

    Args:
        src, dst: (n, 3) corresponding points (only valid pairs).
        weights: (n,) confidences.
        scale: fixed scale, or None to estimate it.
        trim: residual threshold as a multiple of the median residual.
        max_iter: trimming rounds at most.
        min_inliers: never keep fewer pairs than this (the best ones are kept).
    """
    n = len(src)
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64)
    inliers = np.ones(n, dtype=bool)
    s, R, t = umeyama(src, dst, w, scale)
    rounds = 0
    for _ in range(max_iter):
        rounds += 1
        res = np.linalg.norm(s * src @ R.T + t - dst, axis=1)
        med = float(np.median(res[inliers]))
        new = res <= trim * max(med, 1e-12)
        if new.sum() < min_inliers:
            new = np.zeros(n, dtype=bool)
            new[np.argsort(res)[:min_inliers]] = True
        if np.array_equal(new, inliers):
            break
        inliers = new
        s, R, t = umeyama(src[inliers], dst[inliers], w[inliers], scale)
    res = np.linalg.norm(s * src @ R.T + t - dst, axis=1)
    rms = float(np.sqrt(np.mean(res[inliers] ** 2)))
    return Similarity(s, R, t, inliers, rms, rounds)
