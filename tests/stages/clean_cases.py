"""Corrupted copies of a scan for the clean tests (imported by name): debris components,
true duplicate vertices, unreferenced vertices, a non-manifold fan, a round hole, a second
head."""

import dataclasses

import numpy as np
import trimesh

from headprep.scan.load import Scan


def _append(scan: Scan, v: np.ndarray, f: np.ndarray, uv_of_new: np.ndarray | None = None) -> Scan:
    """``scan`` plus vertices ``v`` and faces ``f`` (indices into the new vertex list)."""
    n = len(scan.vertices)
    uv = None
    if scan.uv is not None:
        extra = np.full((len(v), 2), 0.5) if uv_of_new is None else uv_of_new
        uv = np.concatenate([scan.uv, extra])
    vc = None
    if scan.vertex_colors is not None:
        vc = np.concatenate([scan.vertex_colors, np.full((len(v), 3), 0.5)])
    return dataclasses.replace(
        scan,
        vertices=np.concatenate([scan.vertices, v]),
        faces=np.concatenate([scan.faces, f + n]),
        uv=uv,
        vertex_colors=vc,
    )


def add_debris(scan: Scan, centres: np.ndarray, radius: float) -> Scan:
    """A small icosphere (80 faces) at each centre: floating debris."""
    ball = trimesh.creation.icosphere(subdivisions=1, radius=radius)
    for c in np.atleast_2d(centres):
        scan = _append(scan, ball.vertices + c, ball.faces)
    return scan


def duplicate_vertices(scan: Scan, n: int, rng: np.random.Generator) -> tuple[Scan, int]:
    """Copies (position, uv, colour) of ``n`` used vertices, each taken over by one face that
    used the original: the file lists those vertices twice. Returns (scan, copies made)."""
    F = np.array(scan.faces)
    faces = rng.choice(len(F), size=n, replace=False)
    corners = F[faces, 0]
    _, first = np.unique(corners, return_index=True)
    faces, corners = faces[first], corners[first]
    n0 = len(scan.vertices)
    F[faces, 0] = n0 + np.arange(len(corners))
    cols = {}
    for name in ("uv", "vertex_colors"):
        a = getattr(scan, name)
        cols[name] = None if a is None else np.concatenate([a, a[corners]])
    out = dataclasses.replace(
        scan, vertices=np.concatenate([scan.vertices, scan.vertices[corners]]), faces=F, **cols
    )
    return out, len(corners)


def add_unreferenced(scan: Scan, n: int) -> Scan:
    return _append(scan, np.tile(scan.vertices.mean(0), (n, 1)), np.zeros((0, 3), dtype=np.int64))


def add_fan(scan: Scan, near: np.ndarray, n_fins: int = 3, height: float = 5.0) -> tuple[Scan, tuple]:
    """``n_fins`` triangles on the mesh edge nearest to ``near``, each to a new vertex sticking
    out along the face normal: that edge then has ``2 + n_fins`` faces (non-manifold)."""
    V, F = scan.vertices, scan.faces
    f = int(np.argmin(np.linalg.norm(V[F].mean(1) - near, axis=1)))
    a, b, c = F[f]
    n = np.cross(V[b] - V[a], V[c] - V[a])
    n /= np.linalg.norm(n)
    mid = 0.5 * (V[a] + V[b])
    tips = np.stack([mid + height * (k + 1) * n for k in range(n_fins)])
    n0 = len(V)  # _append offsets face indices by n0: existing vertices go in as index - n0
    out = _append(scan, tips, np.array([[a - n0, b - n0, k] for k in range(n_fins)]))
    return out, (int(a), int(b))


def punch_hole(scan: Scan, centre: np.ndarray, radius: float) -> Scan:
    """Remove the faces whose centroid lies within ``radius`` of ``centre`` (a round hole)."""
    c = scan.vertices[scan.faces].mean(1)
    keep = np.linalg.norm(c - centre, axis=1) > radius
    return dataclasses.replace(scan, faces=scan.faces[keep])


def second_head(scan: Scan, offset: np.ndarray) -> Scan:
    """The scan twice: a copy moved by ``offset`` (two heads in one file)."""
    uv = scan.uv
    return _append(scan, scan.vertices + offset, scan.faces, uv_of_new=uv)
