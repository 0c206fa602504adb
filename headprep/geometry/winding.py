"""Inside/outside labels from the generalised winding number (libigl's fast approximation).

Raw scans are not watertight (holes at the neck, eyes, hair), so a ray-parity inside test
(GANHead's kaolin ``check_sign``) flips labels along every ray that slips through a hole.
The generalised winding number ``w(q) = (1 / 4 pi) sum_f solid_angle_f(q)`` is 1 inside and
0 outside a closed surface and degrades gracefully on open ones: a point below an isolated
hole of radius a at distance d still sees ``w = 1/2 + d / (2 sqrt(d^2 + a^2)) > 1/2``.
``igl.fast_winding_number`` evaluates it with a Barnes-Hut tree (exact in the near field).

Orientation: w is +1 inside for outward-facing triangles. A scan whose triangles all face
inwards gives -1; :func:`orientation_sign` detects that from the signed volume about the
vertex centroid and :func:`inside_labels` corrects for it.
"""

from __future__ import annotations

import numpy as np

from headprep.geometry.closest import morton_order

WINDING_THRESHOLD = 0.5  # inside where the (orientation-corrected) winding number exceeds this
# Labels by a cheaper tree walk, re-evaluated where they are close to the threshold
# (:meth:`WindingTree.for_labels`): libigl's far-field criterion at 1.5 instead of its default
# 2.0 is ~1.8x faster and moved no winding number by more than 0.021 on 11 scans (14k-100k
# faces, 200k points each: benchmarks/RESULTS.md), 12x less than the band.
FAST_ACCURACY = 1.5
DEFAULT_ACCURACY = 2.0  # libigl's default: what ``igl.fast_winding_number`` uses
LABEL_BAND = 0.25  # re-evaluated at the default where | |w| - threshold | < this


def orientation_sign(vertices: np.ndarray, faces: np.ndarray) -> float:
    """+1 when the mesh encloses positive signed volume (outward normals), else -1.

    The signed volume is summed over tetrahedra (centroid, v0, v1, v2); for an open scan it
    is still dominated by the closed part of the head, so the sign is meaningful.
    """
    c = vertices.mean(axis=0)
    a = vertices[faces[:, 0]] - c
    b = vertices[faces[:, 1]] - c
    d = vertices[faces[:, 2]] - c
    vol = np.einsum("ij,ij->i", a, np.cross(b, d)).sum() / 6.0
    return 1.0 if vol >= 0 else -1.0


class WindingTree:
    """libigl's fast-winding-number tree of one mesh, built once for several query sets
    (``igl.FastWindingNumberBVH``: the same numbers as ``igl.fast_winding_number``, bit for
    bit, without rebuilding the tree per call; the build is ~0.8 s of a 1M-face scan)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        import igl

        self._bvh = igl.FastWindingNumberBVH()
        self._bvh.init(
            np.ascontiguousarray(vertices, dtype=np.float64), np.ascontiguousarray(faces, dtype=np.int64)
        )

    def __call__(self, queries: np.ndarray, accuracy: float = DEFAULT_ACCURACY) -> np.ndarray:
        """(Q,) fast generalised winding numbers of ``queries`` (float64); ``accuracy`` is
        libigl's far-field criterion (larger: more exact evaluations)."""
        Q = np.ascontiguousarray(queries, dtype=np.float64)
        if len(Q) == 0:
            return np.zeros(0)
        # Queries in Morton order: the tree walks of neighbouring queries share cache lines
        # (2.8x faster on 200k sample points against a 100k-face scan; each query's number is
        # computed on its own, so the values are bit-identical to the unordered call).
        order = morton_order(Q)
        out = np.zeros(len(Q))
        out[order] = self._bvh.winding_number(np.ascontiguousarray(Q[order]), float(accuracy))
        return out

    def for_labels(self, queries: np.ndarray, threshold: float = WINDING_THRESHOLD) -> np.ndarray:
        """Winding numbers whose labels (``|w| > threshold`` on either orientation) are those
        of the default evaluation: a walk at ``FAST_ACCURACY``, then the default one where
        ``| |w| - threshold | < LABEL_BAND``. Elsewhere a number may differ from the
        default's by the cheaper walk's error (<= 0.021 measured; module constants)."""
        w = self(queries, FAST_ACCURACY)
        near = np.flatnonzero(np.abs(np.abs(w) - threshold) < LABEL_BAND)
        if len(near):
            w[near] = self(np.asarray(queries)[near])
        return w


def winding_numbers(vertices: np.ndarray, faces: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """(Q,) fast generalised winding numbers of ``queries`` w.r.t. the mesh (float64)."""
    return WindingTree(vertices, faces)(queries)


def inside_labels(
    vertices: np.ndarray,
    faces: np.ndarray,
    queries: np.ndarray,
    threshold: float = WINDING_THRESHOLD,
    sign: float | None = None,
    tree: WindingTree | None = None,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Inside test by winding number.

    Args:
        vertices, faces: the mesh (need not be watertight).
        queries: (Q, 3) points.
        threshold: inside where ``sign * w > threshold``.
        sign: orientation sign; ``None`` detects it with :func:`orientation_sign`.
        tree: the mesh's :class:`WindingTree` when the caller queries it again (else built here).

    Returns:
        (inside (Q,) bool, orientation-corrected winding numbers (Q,), sign used). The labels
        are those of libigl's default evaluation; the numbers come from
        :meth:`WindingTree.for_labels`.
    """
    if sign is None:
        sign = orientation_sign(vertices, faces)
    tree = tree if tree is not None else WindingTree(vertices, faces)
    w = sign * tree.for_labels(queries, threshold)
    return w > threshold, w, sign
