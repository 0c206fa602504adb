"""Geometry beyond FLAME for the demo scans: hair cap, shoulders, mouth interior, holes.

Every function works in the FLAME frame in millimetres on one posed stand-in head and
returns plain arrays; :mod:`headprep.demo.build` merges the parts, adds noise and writes the scan.
"""

from __future__ import annotations

import numpy as np
import trimesh

from headprep.demo.texture import head_uv_to_atlas, patch_uv
from headprep.flame.model import FlameModel
from headprep.flame.standin import cylindrical_uv
from headprep.flame.standin_rig import hair_height
from headprep.flame.standin_template import MOUTH_Y, smoothstep
from headprep.geometry.mesh_sampling import vertex_normals

HAIR_THICKNESS_MM = 10.0  # offset range of the hair shell over the skin
HAIR_SINK_MM = 1.5  # the shell's edge lies this far under the skin (hidden)
HAIR_MARGIN_MM = 12.0  # the shell starts this far below the hairline
HAIR_TAPER_MM = 35.0  # height over which the shell reaches full thickness
MOUTH_SAC_CENTRE_MM = (0.0, MOUTH_Y - 1.0, 25.0)
MOUTH_SAC_RADII_MM = (34.0, 15.0, 16.0)
TORSO_CENTRE_MM = (0.0, -265.0, -75.0)
TORSO_RADII_MM = (190.0, 80.0, 110.0)


def head_part(model: FlameModel, verts_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The posed stand-in (skin and eyeballs) with atlas UVs, split along the UV seam.

    Faces that straddle the seam at the back of the head (u jumping from ~1 to ~0) get
    copies of their small-u vertices at u = 1, so no face interpolates across the atlas.

    Returns:
        (vertices (N, 3) mm, faces (F, 3), uv (N, 2)); the first V vertices are the model's.
    """
    uv = cylindrical_uv(model.v_template)
    faces = model.faces.copy()
    low = _seam_corners(model)
    src = seam_sources(model)
    new_id = np.full(len(uv), -1, dtype=np.int64)
    new_id[src] = len(uv) + np.arange(len(src))
    faces[low] = new_id[faces[low]]
    dup_uv = uv[src].copy()
    dup_uv[:, 0] = 1.0
    verts = np.vstack([verts_mm, verts_mm[src]])
    return verts, faces, head_uv_to_atlas(np.vstack([uv, dup_uv]))


def _seam_corners(model: FlameModel) -> np.ndarray:
    """(F, 3) bool: corners with u < 0.5 of the faces that straddle the UV seam."""
    fu = cylindrical_uv(model.v_template)[model.faces, 0]
    straddle = (fu.max(axis=1) - fu.min(axis=1)) > 0.5
    return straddle[:, None] & (fu < 0.5)


def seam_sources(model: FlameModel) -> np.ndarray:
    """Sorted model vertex ids that :func:`head_part` copies along the UV seam."""
    return np.unique(model.faces[_seam_corners(model)])


def hair_cap(model: FlameModel, verts_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An open shell over the scalp: skin faces above the hairline offset along the normals.

    The offset is a smooth function of the height above the hairline
    (:func:`~headprep.flame.standin_rig.hair_height` on the template): it grows from
    ``-HAIR_SINK_MM`` (under the skin, hidden) to ``HAIR_THICKNESS_MM`` over ``HAIR_TAPER_MM``,
    so the visible hairline is a smooth curve where the shell crosses the skin.
    """
    s = hair_height(model.v_template * 1000.0)
    keep = s > -HAIR_MARGIN_MM
    keep[model.region_vertices("left_eyeball", "right_eyeball", "left_ear", "right_ear")] = False
    faces = model.faces[keep[model.faces].all(axis=1)]
    used = np.unique(faces)
    remap = np.full(model.n_vertices, -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    offset = HAIR_THICKNESS_MM * smoothstep((s[used] + HAIR_MARGIN_MM) / HAIR_TAPER_MM) - HAIR_SINK_MM
    normals = vertex_normals(verts_mm, model.faces, "angle")[used]
    v = verts_mm[used] + offset[:, None] * normals
    cyl = cylindrical_uv(model.v_template[used])
    return v, remap[faces], patch_uv("hair", cyl)


def torso(root_transform: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A rounded shoulder block below the neck, raised in the middle to take the neck cut.

    Args:
        root_transform: (4, 4) the root joint's posed transform (mm translation), so the
            shoulders follow the global pose but not the neck.
    """
    sphere = trimesh.creation.icosphere(subdivisions=3)
    d = np.asarray(sphere.vertices, dtype=np.float64)
    boxy = np.sign(d) * np.abs(d) ** 0.6  # superellipsoid-like: flatter sides and top
    p = np.asarray(TORSO_CENTRE_MM) + boxy * np.asarray(TORSO_RADII_MM)
    # Trapezius: lift the top towards the neck so the neck's open cut sits inside.
    lift = 75.0 * np.exp(-0.5 * ((p[:, 0] / 70.0) ** 2 + ((p[:, 2] + 75.0) / 70.0) ** 2))
    p[:, 1] += lift * np.clip(d[:, 1] * 2.0, 0.0, 1.0)
    p = p @ root_transform[:3, :3].T + root_transform[:3, 3]
    local = np.stack([0.5 + 0.5 * d[:, 0], 0.5 + 0.5 * d[:, 1]], axis=1)
    return p, np.asarray(sphere.faces, dtype=np.int64), patch_uv("clothing", local)


def mouth_sac(transforms: np.ndarray, offset_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A closed pocket behind the lips; its lower half moves with the jaw.

    Args:
        transforms: (5, 4, 4) posed joint transforms A (mm translations) of the head.
        offset_mm: (3,) identity/expression displacement of the mouth region, added to the
            rest pocket before skinning.
    """
    sphere = trimesh.creation.icosphere(subdivisions=2)
    d = np.asarray(sphere.vertices, dtype=np.float64)
    rest = np.asarray(MOUTH_SAC_CENTRE_MM) + d * np.asarray(MOUTH_SAC_RADII_MM) + offset_mm
    jaw = smoothstep(0.5 - d[:, 1] * 1.5)
    T = (1.0 - jaw)[:, None, None] * transforms[1] + jaw[:, None, None] * transforms[2]
    p = np.einsum("nij,nj->ni", T[:, :3, :3], rest) + T[:, :3, 3]
    local = np.stack([0.5 + 0.5 * d[:, 0], 0.5 + 0.5 * d[:, 1]], axis=1)
    return p, np.asarray(sphere.faces, dtype=np.int64), patch_uv("mouth", local)


def punch_holes(
    vertices: np.ndarray,
    faces: np.ndarray,
    centres: np.ndarray,
    radii: np.ndarray,
) -> np.ndarray:
    """Faces kept after removing every face with a vertex within a radius of a centre."""
    drop = np.zeros(len(faces), dtype=bool)
    for c, r in zip(centres, radii):
        near = np.linalg.norm(vertices - c, axis=1) < r
        drop |= near[faces].any(axis=1)
    return faces[~drop]


def hole_centres(
    model: FlameModel,
    verts_mm: np.ndarray,
    landmarks_mm: np.ndarray,
    n: int,
    rng: np.random.Generator,
    min_landmark_dist_mm: float = 25.0,
) -> np.ndarray:
    """``n`` skin points away from the landmarks and the eyes (scalp, neck, sides, ears)."""
    skin = np.ones(model.n_vertices, dtype=bool)
    skin[model.region_vertices("left_eyeball", "right_eyeball", "boundary")] = False
    cand = np.flatnonzero(skin)
    d = np.linalg.norm(verts_mm[cand, None, :] - landmarks_mm[None, :, :], axis=2).min(axis=1)
    cand = cand[d > min_landmark_dist_mm]
    return verts_mm[rng.choice(cand, size=n, replace=False)]
