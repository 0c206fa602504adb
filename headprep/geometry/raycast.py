"""Exact ray casting onto a triangle mesh with embree (``embreex``, the engine behind
``trimesh.ray.ray_pyembree``).

Embree works in float32; the mesh is shifted to its bounding-box centre and scaled to a
unit diagonal before it is handed over, so precision is about 1e-7 of the mesh size and
does not depend on the unit. Hit points are recomputed in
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

    _last: tuple | None = None  # (vertices, faces, caster) of the last :meth:`shared` call

    @classmethod
    def shared(cls, vertices: np.ndarray, faces: np.ndarray) -> MeshRaycaster:
        """The caster of these arrays, built once while the same read-only arrays come back
        (the stages of one scan's chain get the same frozen scan: render and landmarks
        then share one BVH, ~0.8 s at 1M faces). Writable arrays always get a new caster:
        their contents could have changed since."""
        frozen = all(isinstance(a, np.ndarray) and not a.flags.writeable for a in (vertices, faces))
        last = cls._last
        if frozen and last is not None and last[0] is vertices and last[1] is faces:
            return last[2]
        caster = cls(vertices, faces)
        cls._last = (vertices, faces, caster) if frozen else None
        return caster

    @classmethod
    def clear_shared(cls) -> None:
        """Drop the caster :meth:`shared` keeps (the runner does at the end of a scan's chain)."""
        cls._last = None

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.vertices = np.ascontiguousarray(vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(faces, dtype=np.int64)
        lo, hi = self.vertices.min(0), self.vertices.max(0)
        self.origin = 0.5 * (lo + hi)
        # Normalised coordinates (centre 0, diagonal 1): the same float32 numbers reach
        # embree whatever the scan's unit.
        self.scale = 1.0 / max(float(np.linalg.norm(hi - lo)), 1e-300)
        self._scene = rtcore_scene.EmbreeScene()
        # embree may keep pointers to these buffers: hold them as long as the scene lives.
        self._v32 = np.ascontiguousarray((self.vertices - self.origin) * self.scale, dtype=np.float32)
        self._f32 = np.ascontiguousarray(self.faces, dtype=np.int32)
        TriangleMesh(scene=self._scene, vertices=self._v32, indices=self._f32)

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        """First hits of rays ``origins + t * directions`` (directions need not be unit).

        ``origins`` may be a single (3,) point shared by all rays.
        """
        directions = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        directions = directions / np.linalg.norm(directions, axis=1, keepdims=True)
        origins = np.broadcast_to(np.asarray(origins, dtype=np.float64), directions.shape)
        face_id, b1, b2, _ = self.cast_raw(origins, directions)
        ok = face_id >= 0
        bary = np.zeros((len(face_id), 3))
        bary[ok] = np.stack([1.0 - b1[ok] - b2[ok], b1[ok], b2[ok]], axis=1)
        points = np.zeros((len(face_id), 3))
        points[ok] = np.einsum("mk,mkd->md", bary[ok], self.vertices[self.faces[face_id[ok]]])
        t = np.zeros(len(face_id))
        # Distance from the float64 hit point, projected on the ray (exact for points on it).
        t[ok] = np.einsum("md,md->m", points[ok] - origins[ok], directions[ok])
        return Hits(face_id, bary, points, t)

    def cast_raw(self, origins: np.ndarray, directions: np.ndarray):
        """Embree's float32 answer: face id (-1 miss), b1, b2 (float64) and the distance
        ``tfar`` in units of the direction's length. For many rays (render buffers)."""
        n = len(directions)
        if n == 0:
            z = np.zeros(0)
            return np.zeros(0, dtype=np.int64), z, z, z
        o = (np.broadcast_to(origins, (n, 3)) - self.origin) * self.scale
        out = self._scene.run(
            np.ascontiguousarray(o, dtype=np.float32),
            np.ascontiguousarray(directions, dtype=np.float32),
            output=1,
        )
        return (
            out["primID"].astype(np.int64),
            out["u"].astype(np.float64),
            out["v"].astype(np.float64),
            out["tfar"].astype(np.float64) / self.scale,
        )
