"""Dense versions of the demo scans for the scan-size benchmarks: no T-junctions.

``trimesh.remesh.subdivide(face_index=...)`` splits the chosen faces only, so every edge a
split face shares with an unsplit one becomes a T-junction: a crack of two boundary edges.
At 1M faces that left ~28k "holes", ~75k non-manifold vertices and ~19k fragments for
``clean`` to repair, nothing like a scanner's mesh. Here whole midpoint rounds (conforming)
run while they fit, then one round of edge bisections: a random set of edges no two of which
share a face, each split at its midpoint together with both its faces (1 -> 2 each), so the
mesh stays conforming. Edges are matched by position, so both sides of a UV seam (separate
vertices with the same position) split together, each side keeping its own uv.
"""

from __future__ import annotations

import numpy as np


def refine_to(
    vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray, n_faces: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices, faces, uv) refined to about ``n_faces`` faces (module docstring)."""
    import trimesh

    v, f, uv = np.asarray(vertices, np.float64), np.asarray(faces, np.int64), np.asarray(uv, np.float64)
    while 4 * len(f) <= n_faces:
        v, f, attr = trimesh.remesh.subdivide(v, f, vertex_attributes={"uv": uv})
        uv = attr["uv"]
    while len(f) < 0.98 * n_faces:
        n_before = len(f)
        v, f, uv = _bisect(v, f, uv, (n_faces - len(f)) // 2, rng)
        if len(f) == n_before:
            break
    return v, f, uv


def _bisect(v, f, uv, n_splits: int, rng):
    """Split up to ``n_splits`` edges, no two in one face (greedy over a random order)."""
    _, weld = np.unique(v, axis=0, return_inverse=True)
    weld = weld.reshape(-1)
    corners = np.stack([f, np.roll(f, -1, axis=1)], axis=2)  # (F, 3, 2): edge k = (c_k, c_k+1)
    g = np.sort(weld[corners], axis=2).reshape(-1, 2)  # geometric edge of each (face, k)
    _, edge_id = np.unique(g, axis=0, return_inverse=True)
    edge_id = edge_id.reshape(-1)
    n_edges = int(edge_id.max()) + 1
    owner = np.repeat(np.arange(len(f)), 3)
    order = np.argsort(edge_id, kind="stable")
    bounds = np.searchsorted(edge_id[order], np.arange(n_edges + 1))
    used = np.zeros(len(f), dtype=bool)
    chosen = np.zeros(len(f) * 3, dtype=bool)  # (face, k) slots to split
    for e in rng.permutation(n_edges):
        if n_splits <= 0:
            break
        slots = order[bounds[e] : bounds[e + 1]]
        fs = owner[slots]
        if len(fs) > 2 or used[fs].any():  # non-manifold edges stay as they are
            continue
        used[fs] = True
        chosen[slots] = True
        n_splits -= 1
    slot = np.flatnonzero(chosen)
    fid, k = slot // 3, slot % 3
    a, b = f[fid, k], f[fid, (k + 1) % 3]
    c = f[fid, (k + 2) % 3]
    # one new vertex per index edge: the two sides of a seam get one each, same position
    key = np.sort(np.stack([a, b], axis=1), axis=1)
    ukey, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    m = len(v) + inv
    v = np.concatenate([v, 0.5 * (v[ukey[:, 0]] + v[ukey[:, 1]])])
    uv = np.concatenate([uv, 0.5 * (uv[ukey[:, 0]] + uv[ukey[:, 1]])])
    keep = np.ones(len(f), dtype=bool)
    keep[fid] = False
    new = np.concatenate([np.stack([a, m, c], axis=1), np.stack([m, b, c], axis=1)])
    return v, np.concatenate([f[keep], new]), uv
