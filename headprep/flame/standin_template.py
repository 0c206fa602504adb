"""Head-like template surface of the FLAME-format stand-in (seed-independent geometry).

The head is the zero set of an implicit function ``F`` (millimetres, FLAME axes: +y up, face
along +z, +x the subject's left): a smooth union of ellipsoids (cranium, mid-face, jaw, chin)
and a tilted elliptic neck, plus smooth height features (nose, brows, lips, cheeks, ears)
and eye sockets. The mesh is a ring grid, meshed ring by ring:

- the head part: rays from :data:`CENTRE`, one ring per polar angle, rings spaced by arc
  length along each meridian, denser in the face band; the top pole is one vertex;
- the neck part: horizontal rays from the neck axis, down to a slanted cut plane whose
  ring stays open (FLAME's neck boundary);
- the mouth: one ring (the mouth ring) is split between the mouth corners, giving a slit
  whose upper and lower lips are separate vertex rows (the jaw opens it);
- two eyeball spheres, their own connected components, sit in the eye sockets.

Everything here is in millimetres; :mod:`headprep.flame.standin` converts to metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import trimesh

CENTRE = np.array([0.0, 0.0, -35.0])  # ray origin of the head part (mm)
NECK_TOP = np.array([0.0, -40.0, -45.0])  # neck axis, top point (mm)
NECK_BOTTOM = np.array([0.0, -240.0, -95.0])  # neck axis, bottom point (below the cut)
NECK_RADII = (54.0, 52.0)  # neck half-width (x) and half-depth (z)
CUT_POINT = np.array([0.0, -170.0, -80.0])  # a point of the neck cut plane
CUT_SLOPE = 0.35  # cut plane y = CUT_POINT.y + CUT_SLOPE (z - CUT_POINT.z): front higher
EYE_CENTRES = np.array([[31.5, 21.0, 27.0], [-31.5, 21.0, 27.0]])  # left (+x), right
EYE_RADIUS = 12.5
MOUTH_Y = -46.5  # height of the mouth slit on the midline
MOUTH_HALF_WIDTH = 25.0  # x of the mouth corners
THETA_FOREHEAD = np.deg2rad(52.0)  # ring anchors (polar angle from +y about CENTRE)
THETA_COLLAR = np.deg2rad(150.0)  # last ring of the head part (under the chin / nape)
N_COLUMNS = 80  # vertices of a full ring (front-dense)
RING_COUNTS = (10, 34, 14, 7)  # rings: pole-forehead, forehead-mouth, mouth-collar, neck


def smoothstep(t: np.ndarray) -> np.ndarray:
    """C1 ramp: 0 below 0, 1 above 1."""
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _ellipsoid(p: np.ndarray, c, a) -> np.ndarray:
    """Approximate signed distance to an axis-aligned ellipsoid (Quilez's bound)."""
    a = np.asarray(a, dtype=np.float64)
    q = (p - np.asarray(c)) / a
    k0 = np.linalg.norm(q, axis=-1)
    k1 = np.linalg.norm(q / a, axis=-1)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)


def _smin(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum (smooth union of two distance fields), blend width k."""
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b + (a - b) * h - k * h * (1.0 - h)


def neck_axis(y: np.ndarray) -> np.ndarray:
    """Point of the neck axis at height y (mm), (N, 3)."""
    t = (y - NECK_TOP[1]) / (NECK_BOTTOM[1] - NECK_TOP[1])
    return NECK_TOP + t[:, None] * (NECK_BOTTOM - NECK_TOP)


def _neck(p: np.ndarray) -> np.ndarray:
    ab = NECK_BOTTOM - NECK_TOP
    t = np.clip(((p - NECK_TOP) @ ab) / (ab @ ab), 0.0, 1.0)
    q = p - (NECK_TOP + t[:, None] * ab)
    r = np.array([NECK_RADII[0], NECK_RADII[1], NECK_RADII[1]])
    return (np.linalg.norm(q / r, axis=-1) - 1.0) * min(NECK_RADII)


def _gauss2(x, y, cx, cy, sx, sy, power: float = 1.0) -> np.ndarray:
    r2 = ((x - cx) / sx) ** 2 + ((y - cy) / sy) ** 2
    return np.exp(-(r2**power))


def features(p: np.ndarray) -> np.ndarray:
    """Height features (mm, outward positive) added to the base head at points p."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    front = smoothstep((z - 5.0) / 25.0)
    ax = np.abs(x)
    # Nose: a ridge whose height and width follow the profile from nasion to subnasale.
    ny = np.array([-26.5, -22.5, -18.5, -14.5, -10.5, -5.0, 4.0, 15.0, 26.0, 33.0])
    nh = np.array([0.0, 3.0, 11.0, 19.0, 21.5, 19.0, 13.0, 6.5, 2.0, 0.0])
    nw = np.array([10.0, 10.0, 9.5, 8.5, 7.5, 6.5, 5.5, 5.0, 5.5, 6.0])
    height = np.interp(y, ny, nh, left=0.0, right=0.0)
    width = np.interp(y, ny, nw)
    nose = height * np.exp(-0.5 * (x / width) ** 2)
    alae = 5.5 * (_gauss2(x, y, 12.5, -16.5, 5.5, 5.0) + _gauss2(x, y, -12.5, -16.5, 5.5, 5.0))
    # Brow ridge, cheeks, lips, chin pad.
    brow_y = 37.0 - 0.0025 * x**2
    brow = 3.5 * np.exp(-0.5 * ((y - brow_y) / 5.5) ** 2) * (1.0 - smoothstep((ax - 45.0) / 15.0))
    cheeks = 4.5 * (_gauss2(x, y, 40.0, -18.0, 15.0, 14.0) + _gauss2(x, y, -40.0, -18.0, 15.0, 14.0))
    upper_lip = 3.0 * _gauss2(x, y, 0.0, -41.0, 19.0, 4.2, power=1.5)
    lower_lip = 3.5 * _gauss2(x, y, 0.0, -51.5, 16.0, 4.5, power=1.5)
    philtrum = -1.0 * _gauss2(x, y, 0.0, -31.0, 4.0, 6.0)
    nasion = -3.0 * _gauss2(x, y, 0.0, 27.0, 12.0, 6.0)
    lip_groove = -0.8 * _gauss2(x, y, 0.0, -58.5, 14.0, 2.5)
    forehead = 4.0 * _gauss2(x, y, 0.0, 75.0, 40.0, 22.0)
    sockets = sum(-11.0 * _gauss2(x, y, c[0], 22.0, 15.5, 10.0, power=1.6) for c in EYE_CENTRES)
    face = (
        nose
        + nasion
        + alae
        + brow
        + forehead
        + cheeks
        + upper_lip
        + lower_lip
        + philtrum
        + lip_groove
        + sockets
    )
    # Ears: flat bumps on the sides of the skull, behind the jaw joint.
    ears = 14.0 * _gauss2(y, z, -4.0, -56.0, 24.0, 12.0, power=2.0) * smoothstep((ax - 45.0) / 15.0)
    return front * face + ears


def implicit(p: np.ndarray) -> np.ndarray:
    """F(p) (mm): negative inside the head; F = 0 is the skin surface."""
    cranium = _ellipsoid(p, (0.0, 28.0, -45.0), (76.0, 102.0, 104.0))
    midface = _ellipsoid(p, (0.0, -2.0, -8.0), (66.0, 60.0, 64.0))
    jaw = _ellipsoid(p, (0.0, -35.0, -8.0), (59.0, 54.0, 58.0))
    chin = _ellipsoid(p, (0.0, -78.0, 30.0), (26.0, 17.0, 18.0))
    face = _smin(_smin(midface, jaw, 12.0), chin, 8.0)
    head = _smin(cranium, face, 14.0)
    return _smin(head, _neck(p), 22.0) - features(p)


def outer_root(
    origins: np.ndarray, dirs: np.ndarray, t_min: float = 40.0, t_max: float = 260.0, step: float = 6.0
) -> np.ndarray:
    """Largest t with F(o + t d) = 0 (the outermost skin crossing along each ray)."""
    n = len(dirs)
    ts = np.arange(t_min, t_max + step, step)
    vals = implicit((origins[:, None, :] + ts[None, :, None] * dirs[:, None, :]).reshape(-1, 3)).reshape(
        n, -1
    )
    inside = vals < 0
    # Last sample inside the head; the crossing is between it and the next one.
    last = len(ts) - 1 - np.argmax(inside[:, ::-1], axis=1)
    last = np.minimum(last, len(ts) - 2)
    lo, hi = ts[last], ts[last + 1]
    for _ in range(16):
        mid = 0.5 * (lo + hi)
        inside_mid = implicit(origins + mid[:, None] * dirs) < 0
        lo = np.where(inside_mid, mid, lo)
        hi = np.where(inside_mid, hi, mid)
    return 0.5 * (lo + hi)


def _sph_dirs(theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Unit directions: theta from +y, phi about +y from +z towards +x."""
    st = np.sin(theta)
    return np.stack([st * np.sin(phi), np.cos(theta), st * np.cos(phi)], axis=-1)


def ring_azimuths(n: int) -> np.ndarray:
    """n (even) azimuths in [-pi, pi), symmetric about 0, denser at the front (phi = 0)."""
    s = -1.0 + 2.0 * np.arange(n) / n
    a = 0.5
    return np.pi * (a * s + (1.0 - a) * s**3)


def _head_point(theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    d = _sph_dirs(theta, phi)
    o = np.broadcast_to(CENTRE, d.shape)
    return o + outer_root(o, d)[:, None] * d


def _ring_thetas() -> tuple[np.ndarray, np.ndarray, int]:
    """Polar angles of every head ring on a fine azimuth grid.

    Returns (fine_phis (P,), thetas (R, P), mouth ring index). Rings are spaced by arc length
    along each meridian inside each segment [pole, forehead, mouth, collar]. The head is
    mirror-symmetric in x, so meridians are traced for phi in [0, pi] and mirrored.
    """
    half_phi = np.linspace(0.0, np.pi, 33)
    anchors = [0.0, THETA_FOREHEAD, _mouth_theta(), THETA_COLLAR]
    n_fine = 60
    rows = []
    for k in range(3):
        th = np.linspace(anchors[k], anchors[k + 1], n_fine)
        tt, pp = np.meshgrid(th, half_phi, indexing="ij")
        pts = _head_point(tt.ravel(), pp.ravel()).reshape(n_fine, len(half_phi), 3)
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=-1)
        arc = np.vstack([np.zeros((1, len(half_phi))), np.cumsum(seg, axis=0)])
        frac = arc / arc[-1]
        n = RING_COUNTS[k]
        targets = np.arange(n) / n if k < 2 else np.arange(n + 1) / n
        rows.append(np.stack([np.interp(targets, frac[:, j], th) for j in range(len(half_phi))], axis=1))
    half = np.vstack(rows)
    fine_phi = np.concatenate([-half_phi[:0:-1], half_phi])
    thetas = np.concatenate([half[:, :0:-1], half], axis=1)
    return fine_phi, thetas, RING_COUNTS[0] + RING_COUNTS[1]


def _mouth_theta() -> float:
    """Polar angle whose midline skin point has y = MOUTH_Y."""
    th = np.deg2rad(np.linspace(105.0, 130.0, 51))
    y = _head_point(th, np.zeros_like(th))[:, 1]  # decreasing with th
    return float(np.interp(MOUTH_Y, y[::-1], th[::-1]))


def cut_height(z: np.ndarray) -> np.ndarray:
    """Height (mm) of the slanted neck cut plane at depth z."""
    return CUT_POINT[1] + CUT_SLOPE * (z - CUT_POINT[2])


def _neck_rings(collar: np.ndarray, n_rings: int) -> list[np.ndarray]:
    """Rings below the collar ring: horizontal rays from the neck axis down to the cut."""
    axis_c = neck_axis(collar[:, 1])
    off = collar - axis_c
    beta = np.arctan2(off[:, 0], off[:, 2])
    d = np.stack([np.sin(beta), np.zeros_like(beta), np.cos(beta)], axis=1)
    # Height of the cut at each column (fixed-point: the cut is slanted in z).
    y_cut = cut_height(collar[:, 2])
    for _ in range(4):
        o = neck_axis(y_cut)
        p = o + outer_root(o, d, t_min=0.0, t_max=120.0, step=3.0)[:, None] * d
        y_cut = cut_height(p[:, 2])
    rings = []
    for k in range(1, n_rings + 1):
        y = collar[:, 1] + (y_cut - collar[:, 1]) * k / n_rings
        o = neck_axis(y)
        rings.append(o + outer_root(o, d, t_min=0.0, t_max=120.0, step=3.0)[:, None] * d)
    return rings


def zip_rings(a: np.ndarray, phi_a: np.ndarray, b: np.ndarray, phi_b: np.ndarray) -> np.ndarray:
    """Triangles joining two closed rings of vertex ids (upper a, lower b), sorted by azimuth.

    Faces are wound so that their normals point outwards when a lies above b.
    """
    na, nb = len(a), len(b)
    tris = []
    i = j = 0
    while i < na or j < nb:
        ai, aj = a[i % na], a[(i + 1) % na]
        bi, bj = b[j % nb], b[(j + 1) % nb]
        next_a = phi_a[(i + 1) % na] + (2 * np.pi if i + 1 >= na else 0.0)
        next_b = phi_b[(j + 1) % nb] + (2 * np.pi if j + 1 >= nb else 0.0)
        if j >= nb or (i < na and next_a <= next_b):
            if ai != aj:
                tris.append((ai, bi, aj))
            i += 1
        else:
            tris.append((ai, bi, bj))
            j += 1
    return np.array(tris, dtype=np.int64)


@dataclass(frozen=True)
class TemplateMesh:
    """The stand-in template in millimetres plus the structure later steps need.

    Attributes:
        vertices: (V, 3) mm, FLAME axes.
        faces: (F, 3) int64, outward normals.
        ring_ids: per skin ring the vertex ids (pole first, neck cut last).
        ring_phis: per ring the azimuths of its vertices (about CENTRE's vertical axis).
        mouth_ring: index of the mouth ring; its slit vertices appear twice.
        upper_lip / lower_lip: (K,) vertex ids of the slit rows, left to right in x (-x first),
            corners excluded (the corners are shared, see ``mouth_corners``).
        mouth_corners: (2,) ids of the right (-x) and left (+x) mouth corners.
        eyeballs: (2, M) vertex ids of the left (+x) and right (-x) eyeball spheres.
        n_skin: number of skin vertices (ids below it are skin).
    """

    vertices: np.ndarray
    faces: np.ndarray
    ring_ids: tuple
    ring_phis: tuple
    mouth_ring: int
    upper_lip: np.ndarray
    lower_lip: np.ndarray
    mouth_corners: np.ndarray
    eyeballs: np.ndarray
    n_skin: int


def _ring_count(radius: float) -> int:
    n = int(round(N_COLUMNS * min(1.0, radius / 70.0) / 4.0)) * 4
    return max(8, n)


@lru_cache(maxsize=1)
def build_template() -> TemplateMesh:
    """Build the template surface (cached; it does not depend on any seed)."""
    fine_phi, thetas, mouth_ring = _ring_thetas()
    verts: list[np.ndarray] = []
    ring_ids: list[np.ndarray] = []
    ring_phis: list[np.ndarray] = []
    count = 0

    def add(points: np.ndarray) -> np.ndarray:
        nonlocal count
        verts.append(points)
        ids = np.arange(count, count + len(points))
        count += len(points)
        return ids

    ring_phis.append(np.array([0.0]))  # the top pole
    ring_th = [np.zeros(1)]
    for r in range(1, len(thetas)):
        radius = float(np.median(np.sin(thetas[r]))) * 100.0
        n = N_COLUMNS if r >= RING_COUNTS[0] else min(N_COLUMNS, _ring_count(radius))
        ring_phis.append(ring_azimuths(n))
        ring_th.append(np.interp(ring_phis[-1], fine_phi, thetas[r], period=2 * np.pi))
    head = _head_point(np.concatenate(ring_th), np.concatenate(ring_phis))
    for part in np.split(head, np.cumsum([len(t) for t in ring_th])[:-1]):
        ring_ids.append(add(part))
    collar = np.vstack(verts)[ring_ids[-1]]
    for ring in _neck_rings(collar, RING_COUNTS[3]):
        ring_ids.append(add(ring))
        ring_phis.append(ring_phis[-1])
    skin = np.vstack(verts)

    # Mouth slit: duplicate the mouth-ring vertices strictly between the corners.
    m_ids, m_phi = ring_ids[mouth_ring], ring_phis[mouth_ring]
    mx = skin[m_ids, 0]
    front = np.abs(m_phi) < np.pi / 2
    inner = front & (np.abs(mx) < MOUTH_HALF_WIDTH - 1.0)
    corner_r = m_ids[front & (mx < 0)][np.argmin(np.abs(mx[front & (mx < 0)] + MOUTH_HALF_WIDTH))]
    corner_l = m_ids[front & (mx > 0)][np.argmin(np.abs(mx[front & (mx > 0)] - MOUTH_HALF_WIDTH))]
    inner &= (mx > skin[corner_r, 0]) & (mx < skin[corner_l, 0])
    upper = m_ids[inner]
    lower_pos = skin[upper].copy()
    lower = np.arange(len(skin), len(skin) + len(upper))
    skin = np.vstack([skin, lower_pos])
    # Lips part slightly at rest and roll inwards towards the slit.
    taper = np.cos(0.5 * np.pi * skin[upper, 0] / MOUTH_HALF_WIDTH) ** 0.5
    skin[upper, 1] += 0.8 * taper
    skin[lower, 1] -= 0.8 * taper
    skin[upper, 2] -= 3.0 * taper
    skin[lower, 2] -= 3.0 * taper
    lower_ring = m_ids.copy()
    lower_ring[inner] = lower

    faces = []
    for r in range(len(ring_ids) - 1):
        a = ring_ids[r]
        b = ring_ids[r + 1]
        if r == mouth_ring:
            a = lower_ring
        faces.append(zip_rings(a, ring_phis[r], b, ring_phis[r + 1]))
    faces = np.vstack(faces)
    n_skin = len(skin)

    sphere = trimesh.creation.icosphere(subdivisions=2, radius=EYE_RADIUS)
    eye_v, eye_f, eye_ids = [skin], [faces], []
    for c in EYE_CENTRES:
        start = sum(len(v) for v in eye_v)
        eye_v.append(np.asarray(sphere.vertices) + c)
        eye_f.append(np.asarray(sphere.faces, dtype=np.int64) + start)
        eye_ids.append(np.arange(start, start + len(sphere.vertices)))
    vertices = np.vstack(eye_v)
    faces = np.vstack(eye_f)
    order = np.argsort(skin[upper, 0])
    arrays = {
        "vertices": vertices,
        "faces": faces,
        "upper_lip": upper[order],
        "lower_lip": lower[order],
        "mouth_corners": np.array([corner_r, corner_l]),
        "eyeballs": np.stack(eye_ids),
    }
    for a in [*arrays.values(), *ring_ids, *ring_phis]:
        a.flags.writeable = False  # shared by every caller of the cached template
    return TemplateMesh(
        **arrays, ring_ids=tuple(ring_ids), ring_phis=tuple(ring_phis), mouth_ring=mouth_ring, n_skin=n_skin
    )
