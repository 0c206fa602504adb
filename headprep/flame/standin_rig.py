"""Rig of the FLAME-format stand-in: landmarks, region masks, joint regressor, LBS weights.

All positions are the template's, in millimetres, FLAME axes (+y up, face along +z, +x the
subject's left). The 68 landmarks follow the iBUG order (0-16 jaw from the subject's right
ear, 17-21 right brow, 22-26 left brow, 27-30 nose bridge, 31-35 nose base, 36-41 right eye,
42-47 left eye, 48-59 outer lips, 60-67 inner lips); "right" is the subject's right (-x).
"""

from __future__ import annotations

import numpy as np

from headprep.errors import FlameFileError
from headprep.flame.standin_template import (
    EYE_CENTRES,
    MOUTH_Y,
    RING_COUNTS,
    TemplateMesh,
    cut_height,
    features,
    smoothstep,
)


def _mirror_pairs(points: list[tuple[float, float]]) -> list[tuple[float, float]]:
    return [(-x, y) for x, y in points]


# Frontal (x, y) positions in mm of the landmarks that are projected onto the skin. Jaw and
# brows are listed for the subject's right side; the left side mirrors them. The jaw line
# runs at ~96 % of the lower face's frontal half-width. Brows, nose bridge and nose base
# were moved (by up to 6 mm) towards where dlib's predictor puts them on a frontal render
# of the neutral textured template, so that the texture and dlib's conventions agree.
_JAW_RIGHT = [
    (-68.5, 16.0),
    (-67.5, -1.0),
    (-64.5, -18.0),
    (-59.5, -35.0),
    (-54.0, -51.0),
    (-46.5, -65.0),
    (-36.5, -76.0),
    (-19.5, -85.0),
]
_BROW_RIGHT = [(-61.5, 32.5), (-51.0, 40.5), (-38.5, 43.5), (-26.5, 42.5), (-14.5, 38.5)]
_NOSE_BRIDGE = [(0.0, 23.0), (0.0, 11.5), (0.0, 0.0), (0.0, -10.5)]
_NOSE_BASE = [(-14.0, -20.5), (-6.5, -22.5), (0.0, -23.5), (6.5, -22.5), (14.0, -20.5)]
_RIGHT_EYE = [(-45.75, 21.5), (-37.0, 26.0), (-26.5, 26.0), (-16.5, 20.5), (-26.5, 17.0), (-37.0, 17.0)]
_LEFT_EYE = [(16.5, 20.5), (26.5, 26.0), (37.0, 26.0), (45.75, 21.5), (37.0, 17.0), (26.5, 17.0)]
# Outer lips 49-53 and 55-59 (the corners 48/54 are placed next to the slit corners).
_UPPER_OUTER = [(-17.5, -41.8), (-7.5, -39.3), (0.0, -40.5), (7.5, -39.3), (17.5, -41.8)]
_LOWER_OUTER = [(17.5, -52.8), (8.5, -56.0), (0.0, -57.0), (-8.5, -56.0), (-17.5, -52.8)]
_INNER_X = 8.0  # |x| of the inner-lip points 61, 63, 65, 67


def landmark_layout() -> dict[int, tuple[float, float]]:
    """Frontal targets (mm) of the landmarks projected onto the skin (not the slit ones)."""
    jaw = _JAW_RIGHT + [(0.0, -89.0)] + _mirror_pairs(_JAW_RIGHT)[::-1]
    brows = _BROW_RIGHT + _mirror_pairs(_BROW_RIGHT)[::-1]
    pts = jaw + brows + _NOSE_BRIDGE + _NOSE_BASE + _RIGHT_EYE + _LEFT_EYE
    out = dict(enumerate(pts))
    for k, p in enumerate(_UPPER_OUTER):
        out[49 + k] = p
    for k, p in enumerate(_LOWER_OUTER):
        out[55 + k] = p
    return out


def _front_faces(v: np.ndarray, faces: np.ndarray) -> np.ndarray:
    n = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    return np.flatnonzero(n[:, 2] > 1e-9)


def project_frontal(v: np.ndarray, faces: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Front-most front-facing face under each (x, y) seen along -z, with barycentrics."""
    cand = _front_faces(v, faces)
    tri = v[faces[cand]]  # (F, 3, 3)
    a, b, c = tri[:, 0, :2], tri[:, 1, :2], tri[:, 2, :2]
    det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    face_ids, barys = [], []
    for p in xy:
        l1 = ((p[0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (p[1] - a[:, 1])) / det
        l2 = ((b[:, 0] - a[:, 0]) * (p[1] - a[:, 1]) - (p[0] - a[:, 0]) * (b[:, 1] - a[:, 1])) / det
        l0 = 1.0 - l1 - l2
        bary = np.stack([l0, l1, l2], axis=1)
        hit = np.flatnonzero((bary >= -1e-12).all(axis=1))
        if len(hit) == 0:
            raise FlameFileError(
                "E503",
                f"stand-in template: landmark target {p} (mm) misses the surface",
                "a bug in headprep.flame.standin_rig: the layout and the template disagree",
            )
        z = np.einsum("hk,hk->h", bary[hit], tri[hit, :, 2])
        best = hit[np.argmax(z)]
        face_ids.append(cand[best])
        barys.append(np.clip(bary[best], 0.0, 1.0) / np.clip(bary[best], 0.0, 1.0).sum())
    return np.array(face_ids, dtype=np.int64), np.array(barys)


def _vertex_face(faces: np.ndarray, vid: int) -> tuple[int, np.ndarray]:
    """A face containing vertex vid and the one-hot barycentrics that select it."""
    f = int(np.flatnonzero((faces == vid).any(axis=1))[0])
    bary = (faces[f] == vid).astype(np.float64)
    return f, bary


def landmark_embedding(t: TemplateMesh) -> tuple[np.ndarray, np.ndarray]:
    """(68,) face ids and (68, 3) barycentrics of the iBUG-68 points on the template skin."""
    skin_faces = t.faces[t.faces.max(axis=1) < t.n_skin]
    lay = landmark_layout()
    corners = t.vertices[t.mouth_corners]
    # Outer mouth corners: just outside the slit corners.
    lay[48] = (corners[0, 0] - 2.5, corners[0, 1])
    lay[54] = (corners[1, 0] + 2.5, corners[1, 1])
    ids = sorted(lay)
    f_proj, b_proj = project_frontal(t.vertices, skin_faces, np.array([lay[i] for i in ids]))
    lmk_faces = np.zeros(68, dtype=np.int64)
    lmk_bary = np.zeros((68, 3))
    lmk_faces[ids] = f_proj
    lmk_bary[ids] = b_proj

    # Inner lips sit on the slit: corners, then three points on each lip row.
    def nearest(row: np.ndarray, x: float) -> int:
        return int(row[np.argmin(np.abs(t.vertices[row, 0] - x))])

    inner = {
        60: int(t.mouth_corners[0]),
        61: nearest(t.upper_lip, -_INNER_X),
        62: nearest(t.upper_lip, 0.0),
        63: nearest(t.upper_lip, _INNER_X),
        64: int(t.mouth_corners[1]),
        65: nearest(t.lower_lip, _INNER_X),
        66: nearest(t.lower_lip, 0.0),
        67: nearest(t.lower_lip, -_INNER_X),
    }
    for k, vid in inner.items():
        lmk_faces[k], lmk_bary[k] = _vertex_face(skin_faces, vid)
    # Skin faces come first in t.faces, so skin face ids are template face ids.
    return lmk_faces, lmk_bary


def hair_height(p: np.ndarray) -> np.ndarray:
    """Height (mm) of template points above the hairline (negative below it).

    The hairline runs at y = 80 mm over the forehead, drops above the ears and reaches the
    nape (y = -55 mm) at the back of the head.
    """
    phi = np.abs(np.arctan2(p[:, 0], p[:, 2] + 35.0))
    line = np.interp(
        phi, np.deg2rad([0.0, 45.0, 70.0, 100.0, 140.0, 180.0]), [80.0, 68.0, 45.0, 22.0, -30.0, -55.0]
    )
    return p[:, 1] - line


def region_masks(t: TemplateMesh) -> dict[str, np.ndarray]:
    """FLAME-named vertex regions (int64 ids) of the template."""
    v = t.vertices
    n = t.n_skin
    x, y, z = v[:n, 0], v[:n, 1], v[:n, 2]
    ax = np.abs(x)
    phi = np.abs(np.arctan2(x, z + 35.0))
    ear_h = features(v[:n]) * (z < -20.0)
    ears = (ear_h > 1.5) & (ax > 50.0)
    rings = t.ring_ids
    boundary = np.concatenate(rings[-2:])
    neck = np.concatenate(rings[-(RING_COUNTS[3] + 1) : -2])  # collar ring down to the cut
    neck_set = np.zeros(n, dtype=bool)
    neck_set[np.concatenate([neck, boundary])] = True
    front = phi < np.deg2rad(72.0)
    face = front & (y > -92.0) & (y < 78.0) & ~ears & ~neck_set
    eye_region = np.zeros(n, dtype=bool)
    for c in EYE_CENTRES:
        eye_region |= (((x - c[0]) / 24.0) ** 2 + ((y - 23.0) / 15.0) ** 2 < 1.0) & (z > 0.0)
    scalp = (hair_height(v[:n]) > 0.0) & ~face & ~ears & ~neck_set
    masks = {
        "face": np.flatnonzero(face),
        "scalp": np.flatnonzero(scalp),
        "left_eyeball": t.eyeballs[0],
        "right_eyeball": t.eyeballs[1],
        "boundary": boundary,
        "neck": neck,
        "lips": np.flatnonzero(front & (ax < 29.0) & (y > -61.0) & (y < -33.0)),
        "nose": np.flatnonzero(front & (ax < 19.0) & (y > -25.0) & (y < 32.0) & (z > 45.0)),
        "forehead": np.flatnonzero(face & (y > 48.0) & (ax < 50.0)),
        "eye_region": np.flatnonzero(eye_region),
        "left_ear": np.flatnonzero(ears & (x > 0)),
        "right_ear": np.flatnonzero(ears & (x < 0)),
    }
    return {k: np.sort(val).astype(np.int64) for k, val in masks.items()}


def _maxent_weights(points: np.ndarray, prior: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Smooth weights w = prior * exp(lam . p) / Z with sum(w p) = target (Newton on lam)."""
    lam = np.zeros(3)
    c = points - target
    scale = c.std()
    c = c / scale
    for _ in range(50):
        e = prior * np.exp(c @ lam - (c @ lam).max())
        w = e / e.sum()
        g = w @ c
        if np.linalg.norm(g) < 1e-13:
            break
        cov = (c * w[:, None]).T @ c - np.outer(g, g)
        lam -= np.linalg.solve(cov + 1e-12 * np.eye(3), g)
    return w


def joint_regressor(t: TemplateMesh) -> np.ndarray:
    """(5, V) dense: root, neck, jaw, left eye, right eye; non-negative rows summing to 1."""
    v = t.vertices
    n = t.n_skin
    skin = v[:n]
    reg = np.zeros((5, len(v)))
    targets = {0: (0.0, -150.0, -72.0), 1: (0.0, -72.0, -55.0), 2: (0.0, -28.0, -22.0)}
    bands = {0: 14.0, 1: 22.0, 2: 18.0}
    for j, target in targets.items():
        sel = np.flatnonzero(np.abs(skin[:, 1] - target[1]) < bands[j])
        if j == 2:
            sel = sel[skin[sel, 2] > -60.0]
        prior = np.exp(-0.5 * ((skin[sel, 1] - target[1]) / (0.5 * bands[j])) ** 2)
        reg[j, sel] = _maxent_weights(skin[sel], prior, np.asarray(target))
    for j, ids in ((3, t.eyeballs[0]), (4, t.eyeballs[1])):
        reg[j, ids] = 1.0 / len(ids)
    return reg / reg.sum(axis=1, keepdims=True)


def jaw_weight(p: np.ndarray) -> np.ndarray:
    """Smooth jaw influence (0..1) of skin points (mm): chin, lower lip, jaw, under the chin."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    ax = np.abs(x)
    # Upper edge: the mouth line between the corners, rising towards the jaw joint by the ear.
    y_top = MOUTH_Y + (-12.0 - MOUTH_Y) * smoothstep((ax - 22.0) / 40.0)
    # Sharp across the slit (the lips are separate rows), soft over the cheeks.
    width = 6.0 + 22.0 * smoothstep((ax - 20.0) / 30.0)
    vertical = smoothstep((y_top - y) / width + 0.5)
    back = smoothstep((z + 55.0) / 32.0)
    throat = smoothstep((y + 135.0) / 40.0)
    return vertical * back * throat


def lbs_weights(t: TemplateMesh) -> np.ndarray:
    """(V, 5) skinning weights, rows summing to 1."""
    v = t.vertices
    n = t.n_skin
    skin = v[:n]
    w = np.zeros((len(v), 5))
    # Root near the neck cut, fading out over the lower neck.
    h = skin[:, 1] - cut_height(skin[:, 2])
    root = 1.0 - smoothstep((h - 8.0) / 50.0)
    jaw = jaw_weight(skin) * (1.0 - root)
    jaw[t.upper_lip] = 0.0  # the slit separates the lips
    jaw[t.lower_lip] = 1.0 - root[t.lower_lip]
    w[:n, 0] = root
    w[:n, 2] = jaw
    w[:n, 1] = 1.0 - root - jaw
    w[t.eyeballs[0], 3] = 1.0
    w[t.eyeballs[1], 4] = 1.0
    return w / w.sum(axis=1, keepdims=True)
