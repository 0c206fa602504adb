"""Exact ray casting onto a triangle mesh with embree (``embreex``, the engine behind
``trimesh.ray.ray_pyembree``).

Embree works in float32; the mesh is shifted to its bounding-box centre before it is
handed over, so precision is about 1e-7 of the mesh size. Hit points are recomputed in
float64 from the face id and barycentrics, so a hit lies exactly on its triangle.

Barycentrics follow the convention ``p = b0 * v0 + b1 * v1 + b2 * v2`` with
``(v0, v1, v2) = vertices[faces[face_id]]`` (embree's ``u, v`` are ``b1, b2``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Hits:
    """Result of a cast. Rays that miss have ``face_id == -1`` and zero bary / point / t."""

    face_id: np.ndarray  # (N,) int64, -1 on a miss
    bary: np.ndarray  # (N, 3) float64 barycentrics of the hit on its face
    points: np.ndarray  # (N, 3) float64 hit points, mesh coordinates
    t: np.ndarray  # (N,) float64 distance along the (unit) ray

    @property
    def hit(self) -> np.ndarray:
        return self.face_id >= 0


class MeshRaycaster:
    """First-hit ray queries on a fixed mesh (builds the BVH once)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.vertices = np.ascontiguousarray(vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(faces, dtype=np.int64)
        self.origin = 0.5 * (self.vertices.min(0) + self.vertices.max(0))
        self._scene = rtcore_scene.EmbreeScene()
        TriangleMesh(
            scene=self._scene,
            vertices=(self.vertices - self.origin).astype(np.float32),
            indices=self.faces.astype(np.int32),
        )

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        """First hits of rays ``origins + t * directions`` (directions need not be unit)."""
        origins = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        directions = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        directions = directions / np.linalg.norm(directions, axis=1, keepdims=True)
        n = len(origins)
        face_id = np.full(n, -1, dtype=np.int64)
        bary = np.zeros((n, 3))
        points = np.zeros((n, 3))
        t = np.zeros(n)
        if n == 0:
            return Hits(face_id, bary, points, t)
        out = self._scene.run(
            np.ascontiguousarray(origins - self.origin, dtype=np.float32),
            np.ascontiguousarray(directions, dtype=np.float32),
            output=1,
        )
        prim = out["primID"].astype(np.int64)
        ok = prim >= 0
        face_id[ok] = prim[ok]
        b1 = out["u"][ok].astype(np.float64)
        b2 = out["v"][ok].astype(np.float64)
        bary[ok] = np.stack([1.0 - b1 - b2, b1, b2], axis=1)
        tri = self.vertices[self.faces[face_id[ok]]]  # (M, 3 corners, 3)
        points[ok] = np.einsum("mk,mkd->md", bary[ok], tri)
        # Distance from the float64 hit point, projected on the ray (exact for points on it).
        t[ok] = np.einsum("md,md->m", points[ok] - origins[ok], directions[ok])
        return Hits(face_id, bary, points, t)
