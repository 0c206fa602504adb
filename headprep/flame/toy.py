"""A small random FLAME-format model for fast tests and benchmarks (642 vertices).

``random_flame_model(seed)`` builds a FLAME-format model (FLAME frame, metres; 5 joints with
FLAME parents; 100 identity / 50 expression / 36 pose components as smooth random fields;
smooth skinning weights) from an icosphere head with a neck. It is a toy next to the
stand-in (:func:`headprep.flame.standin.make_standin`, 5.2k vertices, anatomical landmarks):
small enough that a tiny GANHead trains on it in seconds, with no claim to look like a head.
"""

import numpy as np
import trimesh

from headprep.flame.model import FLAME_PARENTS, FlameModel

# designed joint positions (FLAME frame, metres): root, neck, jaw, left eye, right eye
_JOINTS = np.array(
    [[0, -0.12, -0.01], [0, -0.07, -0.015], [0, -0.03, 0.0], [0.032, 0.03, 0.055], [-0.032, 0.03, 0.055]]
)


def _bumps(
    u: np.ndarray,
    rng: np.random.Generator,
    n_fields: int,
    centres_from: np.ndarray | None,
    width: float,
    scales: np.ndarray,
) -> np.ndarray:
    """n_fields smooth scalar fields on the unit sphere: sum of 3 signed Gaussian bumps each."""
    if centres_from is None:
        c = rng.normal(size=(n_fields, 3, 3))
        c /= np.linalg.norm(c, axis=-1, keepdims=True)
    else:
        c = centres_from[rng.integers(0, len(centres_from), size=(n_fields, 3))]
    a = rng.normal(size=(n_fields, 3))
    d2 = ((u[:, None, None, :] - c[None]) ** 2).sum(-1)  # (V, K, 3)
    return (np.exp(-d2 / (2 * width**2)) * a[None]).sum(-1) * scales[None]  # (V, K)


def random_flame_model(seed: int = 0, subdivisions: int = 3) -> FlameModel:
    """A small random FLAME-format model (642 vertices at ``subdivisions=3``)."""
    rng = np.random.default_rng(seed)
    ico = trimesh.creation.icosphere(subdivisions=subdivisions)
    u = np.asarray(ico.vertices, dtype=np.float64)
    # 1. template: ellipsoid head, a narrowing neck below u_y = -0.5, a nose bump
    s = np.clip((-0.5 - u[:, 1]) / 0.5, 0.0, 1.0)
    taper = 1.0 - 0.45 * (3 * s**2 - 2 * s**3)
    v = np.stack([0.078 * u[:, 0] * taper, 0.105 * u[:, 1] - 0.07 * s, 0.095 * u[:, 2] * taper - 0.01 * s], 1)
    v[:, 1] += 0.01
    nose = np.exp(-((u - np.array([0.0, -0.05, 1.0])) ** 2).sum(1) / (2 * 0.12**2))
    v[:, 2] += 0.02 * nose
    mesh = trimesh.Trimesh(v, ico.faces, process=False)
    normals = np.asarray(mesh.vertex_normals)
    V = len(v)
    # 2. joint regressor: ring slabs for the spine joints, nearest vertices for the eyes
    J = np.zeros((5, V))
    for j in range(3):
        ring = np.flatnonzero(np.abs(v[:, 1] - _JOINTS[j, 1]) < 0.012)
        J[j, ring] = 1.0 / ring.size
    for j in (3, 4):  # 0.6 x the nearest surface patch + 0.4 x the ring at that height: inside
        near = np.argsort(((v - _JOINTS[j]) ** 2).sum(1))[:8]
        ring = np.flatnonzero(np.abs(v[:, 1] - _JOINTS[j, 1]) < 0.012)
        J[j, near] += 0.6 / near.size
        J[j, ring] += 0.4 / ring.size
    # 3. skinning weights: smooth regions (root below the neck, jaw front-bottom, eyes)
    sig = lambda x: 1.0 / (1.0 + np.exp(-x))  # noqa: E731
    root = sig((-0.115 - v[:, 1]) / 0.01)
    jaw = sig((-0.005 - v[:, 1]) / 0.01) * sig((v[:, 2] - 0.02) / 0.01) * (1 - root)
    eyes = [np.exp(-((v - _JOINTS[j]) ** 2).sum(1) / (2 * 0.015**2)) for j in (3, 4)]
    neck = np.clip(1.0 - root - jaw - eyes[0] - eyes[1], 1e-3, None)
    W = np.stack([root, neck, jaw, *eyes], 1) + 1e-6
    W /= W.sum(1, keepdims=True)
    # 4. bases: identity / expression along the normal, pose correctives in random directions
    shape = _bumps(u, rng, 100, None, 0.5, 0.006 / (1 + 0.3 * np.arange(100)))
    front = u[(u[:, 2] > 0.5) & (np.abs(u[:, 1]) < 0.6)]
    expr = _bumps(u, rng, 50, front, 0.25, 0.004 / (1 + 0.2 * np.arange(50)))
    pose = _bumps(u, rng, 36, None, 0.5, np.full(36, 1e-3))
    pdirs = rng.normal(size=(36, 3))
    pdirs /= np.linalg.norm(pdirs, axis=1, keepdims=True)
    masks = {
        "face": np.flatnonzero((u[:, 2] > 0.3) & (np.abs(u[:, 1]) < 0.6)),
        "scalp": np.flatnonzero(u[:, 1] > 0.45),
        "neck": np.flatnonzero(u[:, 1] < -0.5),
        "boundary": np.flatnonzero(u[:, 1] < -0.95),
        "left_eyeball": np.flatnonzero(eyes[0] > 0.5),
        "right_eyeball": np.flatnonzero(eyes[1] > 0.5),
    }
    faces = np.asarray(ico.faces, dtype=np.int64)
    bary = rng.dirichlet(np.ones(3), size=68)
    return FlameModel(
        v_template=v,
        faces=faces,
        shapedirs=normals[:, :, None] * shape[:, None, :],
        exprdirs=normals[:, :, None] * expr[:, None, :],
        posedirs=pose[:, None, :] * pdirs.T[None],
        J_regressor=J,
        weights=W,
        parents=FLAME_PARENTS.copy(),
        lmk_faces=rng.choice(len(faces), size=68, replace=False).astype(np.int64),
        lmk_bary=bary,
        masks=masks,
        name=f"random-flame-seed{seed}",
    )
