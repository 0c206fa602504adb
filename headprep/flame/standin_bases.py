"""Seeded blend bases of the FLAME-format stand-in (identity, expression, pose correctives).

All fields are built in millimetres on the template (FLAME axes) and returned in metres.

- Identity: a dictionary of smooth displacement fields (global and regional scalings,
  feature sizes, spherical-harmonic normal displacements, Gaussian bumps at seeded places)
  with seeded prior scales, turned into orthogonal components by PCA, so component k has
  the k-th largest variance and unit coefficients are standard deviations (like FLAME).
- Expression: localised fields around the mouth, cheeks, brows, eyes and nose (named
  semantic ones first, then seeded local blobs), with strictly decreasing norms.
- Pose correctives: small smooth seeded fields near the neck, jaw and eyelids.

Eyeballs are rigid under every basis: identity moves each eyeball as a whole with its
socket; expression and pose correctives leave them alone. The two rows of the mouth slit
get the same identity displacement, so the slit keeps its rest width under identity.
"""

from __future__ import annotations

import numpy as np
from scipy.special import sph_harm_y

from headprep.flame.standin_template import CENTRE, EYE_CENTRES, TemplateMesh, features
from headprep.geometry.mesh_sampling import vertex_normals

N_IDENTITY = 300
N_EXPRESSION = 100
N_POSE = 36
MM = 1e-3
EXPR_GAIN = 1.5  # overall strength of the expression fields
EXPR_DECAY = 0.99  # norm ratio of consecutive expression components (at most)
BLOB_NORM = 9.0  # norm (mm, over all vertices) of the first seeded expression blob


def _gauss(p: np.ndarray, c, s) -> np.ndarray:
    """Axis-aligned 3D Gaussian window; s scalar or per-axis sigma (mm)."""
    return np.exp(
        -0.5 * (((p - np.asarray(c, dtype=np.float64)) / np.asarray(s, dtype=np.float64)) ** 2).sum(-1)
    )


def skin_normals(t: TemplateMesh) -> np.ndarray:
    """(n_skin, 3) unit vertex normals of the skin surface."""
    faces = t.faces[t.faces.max(axis=1) < t.n_skin]
    return vertex_normals(t.vertices[: t.n_skin], faces, "angle")


def _eval_points(t: TemplateMesh) -> tuple[np.ndarray, np.ndarray]:
    """Skin positions and normals at which fields are evaluated (lower lip = its upper twin)."""
    p = t.vertices[: t.n_skin].copy()
    n = skin_normals(t)
    p[t.lower_lip] = p[t.upper_lip]
    n[t.lower_lip] = n[t.upper_lip]
    return p, n


def _full(t: TemplateMesh, skin_fields: np.ndarray, eyes: str) -> np.ndarray:
    """Extend skin fields (n_skin, 3, K) to all vertices (V, 3, K); eyeballs rigid or still.

    ``eyes="follow"`` moves each eyeball as a whole by the mean field of its socket (skin
    within 22 mm of the eyeball centre); ``eyes="still"`` leaves the eyeballs at rest.
    """
    out = np.zeros((len(t.vertices), 3, skin_fields.shape[2]))
    out[: t.n_skin] = skin_fields
    if eyes == "follow":
        skin = t.vertices[: t.n_skin]
        for ids, c in zip(t.eyeballs, EYE_CENTRES):
            near = np.linalg.norm(skin - c, axis=1) < 22.0
            out[ids] = skin_fields[near].mean(axis=0)[None]
    return out


def _real_sph(l: int, m: int, theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    y = sph_harm_y(l, abs(m), theta, phi)
    if m > 0:
        return np.sqrt(2.0) * (-1) ** m * y.real
    if m < 0:
        return np.sqrt(2.0) * (-1) ** m * y.imag
    return y.real


def _identity_dictionary(t: TemplateMesh, rng: np.random.Generator) -> list[np.ndarray]:
    """Raw identity fields (n_skin, 3), mm per unit prior coefficient.

    Every field is a smooth warp of space (a smooth vector field of the position, or a
    smooth window times one fixed direction), never a displacement along the per-vertex
    normals: small features (nose, eyelids, lips) then move and stretch but keep their shape.
    """
    p, n = _eval_points(t)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    ex, ey, ez = np.eye(3)
    front = np.clip((z + 10.0) / 60.0, 0.0, 1.0)[:, None]
    nose = (np.clip(features(p), 0.0, None) * (np.abs(x) < 22.0) * (y > -28.0) * (y < 34.0))[:, None] / 20.0
    fields = [
        0.025 * x[:, None] * ex,  # head width
        0.02 * y[:, None] * ey,  # head height
        0.025 * (z - CENTRE[2])[:, None] * ez,  # head depth
        -0.03 * y[:, None] * ez * front,  # face forward shear (prognathism)
        0.02 * (z - CENTRE[2])[:, None] * ey,  # head tilt shear
        0.015 * (p - CENTRE),  # overall size
    ]

    def along(d):
        return np.broadcast_to(np.asarray(d, dtype=np.float64) / np.linalg.norm(d), p.shape)

    regional = [
        (((0, -65, -10), 40.0), 0.06 * x[:, None] * ex),  # jaw width
        (((0, -80, 40), 18.0), 3.0 * along(ez)),  # chin prominence
        (((0, -80, 40), 18.0), -3.0 * along(ey)),  # chin height
        (((0, 40, 55), (40.0, 10.0, 20.0)), 3.0 * along(ez)),  # brow ridge
        (((0, 80, 40), 35.0), 4.0 * along(ez)),  # forehead slope
        (((0, 120, -40), 40.0), 5.0 * along(ey)),  # cranium height
        (((0, 20, -140), 40.0), -4.0 * along(ez)),  # occiput
        (((45, -20, 30), 18.0), 3.0 * along((1.0, 0.0, 0.6))),  # left cheek fullness
        (((-45, -20, 30), 18.0), 3.0 * along((-1.0, 0.0, 0.6))),  # right cheek fullness
        (((50, 5, 20), 15.0), 3.0 * along((1.0, 0.0, 0.5))),  # left cheekbone
        (((-50, 5, 20), 15.0), 3.0 * along((-1.0, 0.0, 0.5))),  # right cheekbone
        (((0, -47, 55), (22.0, 10.0, 12.0)), 2.0 * along(ez)),  # lips forward
        (((0, -47, 55), (22.0, 10.0, 12.0)), 0.08 * x[:, None] * ex),  # mouth width
        (((0, -130, -60), 45.0), 0.06 * x[:, None] * ex),  # neck width
        (((78, -5, -55), 25.0), 3.0 * along(ex)),  # left ear out
        (((-78, -5, -55), 25.0), -3.0 * along(ex)),  # right ear out
        (((31.5, 22, 35), 16.0), 1.5 * along(ex)),  # left eye spacing
        (((-31.5, 22, 35), 16.0), -1.5 * along(ex)),  # right eye spacing
        (((0, 22, 35), (50.0, 14.0, 20.0)), 2.0 * along(ey)),  # eye height
    ]
    for (c, s), f in regional:
        fields.append(_gauss(p, c, s)[:, None] * f)
    fields += [nose * 3.0 * ez, nose * 0.12 * x[:, None] * ex, nose * 2.0 * ey]  # nose size
    # Spherical harmonics of the direction from the head centre, one field per axis.
    d = p - CENTRE
    theta = np.arccos(np.clip(d[:, 1] / np.linalg.norm(d, axis=1), -1.0, 1.0))
    phi = np.arctan2(d[:, 0], d[:, 2])
    for l in range(1, 7):
        for m in range(-l, l + 1):
            ylm = _real_sph(l, m, theta, phi)[:, None]
            for axis in (ex, ey, ez):
                fields.append(1.5 / l**1.2 * np.exp(0.3 * rng.standard_normal()) * ylm * axis)
    # Gaussian bumps at seeded places (mostly mirrored pairs), face-weighted, each moving
    # its region along the region's mean normal.
    prob = 1.0 + 3.0 * (z > 0)
    centres = rng.choice(len(p), size=200, p=prob / prob.sum())
    for c in centres:
        sigma = rng.uniform(15.0, 40.0)
        amp = 0.45 * (sigma / 25.0) * rng.choice([-1.0, 1.0])
        win = _gauss(p, p[c], sigma)
        direction = (win[:, None] * n).sum(axis=0)
        field = win[:, None] * (direction / np.linalg.norm(direction))[None, :]
        if rng.random() < 0.7:  # mirrored twin: x -> -x
            win2 = _gauss(p, p[c] * np.array([-1.0, 1.0, 1.0]), sigma)
            d2 = direction * np.array([-1.0, 1.0, 1.0])
            field = field + win2[:, None] * (d2 / np.linalg.norm(d2))[None, :]
        fields.append(amp * field)
    return fields


def identity_basis(t: TemplateMesh, rng: np.random.Generator) -> np.ndarray:
    """(V, 3, 300) identity components in metres, largest variance first."""
    raw = _full(t, np.stack(_identity_dictionary(t, rng), axis=2), eyes="follow")
    D = raw.reshape(-1, raw.shape[2])  # (3V, K): shape covariance D D^T
    # PCA through the small Gram matrix: D^T D = W S^2 W^T, components D W = U S.
    evals, W = np.linalg.eigh(D.T @ D)
    W = W[:, ::-1][:, :N_IDENTITY]
    comps = D @ W
    # Fix the eigenvectors' arbitrary signs: the largest entry of each component is positive.
    sign = np.sign(comps[np.argmax(np.abs(comps), axis=0), np.arange(N_IDENTITY)])
    comps = comps * sign[None, :]
    return comps.reshape(len(t.vertices), 3, N_IDENTITY) * MM


def _expression_fields(
    t: TemplateMesh, lower: np.ndarray, rng: np.random.Generator
) -> tuple[list[np.ndarray], int]:
    """Localised expression fields (n_skin, 3) in mm and how many of them are the named ones.

    ``lower`` (V,) is the jaw / lower-lip indicator (the jaw's skinning weight).
    """
    p = t.vertices[: t.n_skin]
    n = skin_normals(t)
    x = p[:, 0:1]
    lo = lower[: t.n_skin, None]
    up = 1.0 - lo
    mouth = (0, -47, 52)

    def g(c, s):
        return _gauss(p, c, s)[:, None]

    def vec(*v):
        return np.asarray(v, dtype=np.float64)[None, :]

    f = [
        g((0, -52, 50), (22, 10, 15)) * lo * vec(0, -3.0, 0),  # lower lip / mouth opening
        g(mouth, (20, 12, 12)) * (np.hstack([-0.07 * x, 0 * x, 0 * x + 2.5])),  # pucker
        g(mouth, (20, 12, 12)) * (np.hstack([0.08 * x, 0 * x, 0 * x - 0.5])),  # stretch
        g(mouth, 20) * vec(2.5, 0, 0),  # mouth left/right
        g((0, -40, 55), (18, 6, 10)) * up * vec(0, 2.5, 0.5),  # upper lip raise
        g((0, -53, 52), (16, 6, 10)) * lo * vec(0, -2.5, 0.5),  # lower lip depress
        g(mouth, (20, 10, 10)) * (vec(0, 0, -2.0) + up * vec(0, -0.4, 0) + lo * vec(0, 0.4, 0)),  # press
        g((0, -48, 52), (18, 9, 10)) * np.hstack([0.05 * x, 0.1 * (p[:, 1:2] + 47), 0 * x + 1.5]),  # funnel
        g((0, 38, 55), (22, 8, 12)) * np.hstack([-0.06 * x, 0 * x - 2.5, 0 * x + 0.5]),  # brow lower
        g((0, 10, 60), (14, 10, 15)) * vec(0, 1.5, -0.5),  # nose wrinkle
        g((0, -75, 45), 14) * vec(0, 2.0, 1.0),  # chin raise
        g((0, -51, 53), (15, 4, 8)) * lo * vec(0, 0, 2.0),  # lower lip curl
        g((0, -42, 55), (15, 4, 8)) * up * vec(0, 0, 2.0),  # upper lip curl
        g((0, -68, 35), (28, 16, 20)) * lo * vec(0, 0, 2.0),  # lower face forward
        g((0, -72, 40), (24, 16, 18)) * lo * vec(2.0, 0, 0),  # chin sideways
    ]
    for s in (1.0, -1.0):  # left (+x) then right (-x) versions
        f += [
            g((s * 24, -46, 45), 12) * vec(s * 2.0, 2.5, -1.5),  # smile
            g((s * 24, -46, 45), 12) * vec(0, -2.5, 0),  # frown
            g((s * 42, -30, 30), 16) * 3.5 * n,  # cheek puff
            g((s * 40, -35, 30), 14) * -2.5 * n,  # cheek suck
            g((s * 38, -10, 40), 14) * vec(0, 2.5, 0.5),  # cheek raise
            g((s * 17, 40, 50), (10, 7, 10)) * vec(0, 3.5, 0),  # inner brow raise
            g((s * 45, 37, 35), (10, 7, 10)) * vec(0, 3.5, 0),  # outer brow raise
            g((s * 31.5, 27, 38), (11, 4, 10)) * vec(0, -3.0, 0.5),  # eye close
            g((s * 31.5, 15, 38), (11, 3.5, 10)) * vec(0, 2.0, 0),  # squint
            g((s * 31.5, 31, 40), (12, 5, 10)) * vec(0, 2.0, 0),  # eye wide
            g((s * 12, -17, 58), 5) * vec(s * 1.5, 0, 0),  # nostril flare
            g((s * 26, -47, 40), 8) * vec(0, 0, -2.5),  # dimpler
            g((s * 22, -30, 48), 7) * (-1.5 * n + vec(0, 1.0, 0)),  # nasolabial
            g((s * 12, -36, 55), 7) * up * vec(0, 2.0, 0),  # sneer
        ]
    n_semantic = len(f)
    # Seeded local blobs around the facial features fill the rest.
    anchors = np.array(
        [
            mouth,
            (0, -60, 45),
            (30, 30, 40),
            (-30, 30, 40),
            (40, -20, 35),
            (-40, -20, 35),
            (0, 5, 65),
            (25, 40, 45),
            (-25, 40, 45),
        ],
        dtype=np.float64,
    )
    while len(f) < N_EXPRESSION:
        c = anchors[rng.integers(len(anchors))] + rng.normal(0.0, 8.0, 3)
        direction = rng.normal(0.0, 1.0, 3) + np.array([0.0, 0.0, 0.5])
        direction /= np.linalg.norm(direction)
        blob = g(c, rng.uniform(6.0, 15.0)) * 2.0 * direction[None, :]
        if np.abs(blob).max() > 1.0:  # keep blobs that reach the skin
            f.append(blob)
    return f, n_semantic


def expression_basis(t: TemplateMesh, lower: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(V, 3, 100) expression fields in metres with strictly decreasing norms."""
    skin = t.vertices[: t.n_skin]
    gate = np.clip((skin[:, 2] + 20.0) / 30.0, 0.0, 1.0)[:, None]  # the face, not the back
    raw, semantic = _expression_fields(t, lower, rng)
    fields = _full(t, np.stack(raw, axis=2) * gate[:, :, None], eyes="still")
    norms = np.linalg.norm(fields, axis=(0, 1))
    # The seeded blobs get norms BLOB_NORM, BLOB_NORM * decay, ...; then every field is
    # ordered by norm and the norms are made strictly decreasing.
    blob_norms = BLOB_NORM * EXPR_DECAY ** np.arange(N_EXPRESSION - semantic)
    fields[:, :, semantic:] *= (blob_norms / norms[semantic:])[None, None, :]
    norms[semantic:] = blob_norms
    order = np.argsort(-norms, kind="stable")
    targets = np.minimum.accumulate(norms[order] * EXPR_DECAY ** np.arange(N_EXPRESSION))
    return fields[:, :, order] * (targets / norms[order])[None, None, :] * (EXPR_GAIN * MM)


def pose_correctives(t: TemplateMesh, weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(V, 3, 36) small smooth correctives: 9 entries of (R - I) for neck, jaw, leye, reye."""
    skin = t.vertices[: t.n_skin]
    windows = [
        (_gauss(skin, (0, -100, -50), 40.0), 2.0, (0, -100, -50), 40.0),  # neck
        (weights[: t.n_skin, 2] * _gauss(skin, (0, -60, 20), 35.0), 2.0, (0, -60, 30), 30.0),  # jaw
        (_gauss(skin, EYE_CENTRES[0] + (0, 5, 10), 10.0), 0.8, EYE_CENTRES[0] + (0, 5, 10), 8.0),
        (_gauss(skin, EYE_CENTRES[1] + (0, 5, 10), 10.0), 0.8, EYE_CENTRES[1] + (0, 5, 10), 8.0),
    ]
    out = np.zeros((len(t.vertices), 3, N_POSE))
    for j, (win, amp, centre, spread) in enumerate(windows):
        for e in range(9):
            field = np.zeros((t.n_skin, 3))
            for _ in range(3):
                c = np.asarray(centre, dtype=np.float64) + rng.normal(0.0, spread / 2.0, 3)
                field += _gauss(skin, c, spread / 2.0)[:, None] * rng.normal(0.0, 1.0, 3)[None, :]
            out[: t.n_skin, :, 9 * j + e] = amp * win[:, None] * field
    return out * MM
