"""A synthetic textured head with known 3D landmarks (tests and benchmarks).

An ellipsoid head (semi-axes 90 x 115 x 95 mm, +y up, face along +z) with a nose bump,
built as a latitude-longitude grid (so the face count is chosen freely), textured with
scikit-image's astronaut photo (public domain) by a frontal projection along z: photo
pixel ``(px, py)`` lands at ``x = (px - 225) s``, ``y = -(py - 125) s`` with ``s`` set so the
photo's outer inter-ocular distance is 95 mm. Towards the back the UVs blend into a plain
forehead texel, so the back of the head shows no (mirrored) face.

The true landmarks are dlib's 68 points on the photo itself, mapped through the same
projection and dropped onto the mesh along -z: they are exactly the surface points that
carry those photo pixels (a linear UV map is reproduced exactly by barycentric
interpolation), so render -> dlib -> lift can be scored against them.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from headprep.scan.load import UNIT_TO_M, Scan

SEMI_AXES_MM = (90.0, 115.0, 95.0)
PHOTO_CENTRE = (225.0, 125.0)  # photo pixel that lands at x = y = 0
IOD_MM = 95.0
SKIN_PIXEL = (225.0, 70.0)  # forehead texel used on the back of the head


@functools.lru_cache(maxsize=1)
def photo_landmarks() -> tuple[np.ndarray, np.ndarray]:
    """The astronaut photo (512, 512, 3) uint8 and dlib's 68 points on it (u, v) px."""
    import skimage.data

    from headprep.imaging import face2d

    img = np.ascontiguousarray(skimage.data.astronaut())
    det = face2d.detect(img, upsample=0, threshold=0.0)
    pts = face2d.landmarks68(img, det.box, subpixel=4)
    return img, pts


def _grid_ellipsoid(n_lat: int, n_lon: int) -> tuple[np.ndarray, np.ndarray]:
    """Closed lat-long ellipsoid (unit semi-axes scaled later): 2 n_lon (n_lat - 1) faces."""
    theta = np.linspace(0.0, np.pi, n_lat + 1)[1:-1]  # rings, pole to pole (from +y)
    phi = np.linspace(0.0, 2.0 * np.pi, n_lon, endpoint=False)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    ring = np.stack([np.sin(t) * np.sin(p), np.cos(t), np.sin(t) * np.cos(p)], axis=-1).reshape(-1, 3)
    verts = np.concatenate([[[0.0, 1.0, 0.0]], ring, [[0.0, -1.0, 0.0]]])
    n_r = len(theta)
    idx = 1 + np.arange(n_r * n_lon).reshape(n_r, n_lon)
    nxt = np.roll(idx, -1, axis=1)
    a, b, c, d = idx[:-1], nxt[:-1], idx[1:], nxt[1:]
    quads = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    top = np.stack([np.zeros(n_lon, dtype=np.int64), idx[0], nxt[0]], -1)
    bottom = np.stack([np.full(n_lon, len(verts) - 1), nxt[-1], idx[-1]], -1)
    return verts, np.concatenate([top, quads, bottom]).astype(np.int64)


def faces_for(n_faces: int) -> tuple[int, int]:
    """(n_lat, n_lon) giving about ``n_faces`` faces with n_lon = 2 n_lat."""
    n_lat = max(8, int(round(np.sqrt(n_faces / 4.0))))
    return n_lat, 2 * n_lat


def astronaut_head(
    n_faces: int = 40_000,
    unit: str = "mm",
    up: str | None = "+y",
    forward: str | None = "+z",
    scan_id: str = "astronaut",
) -> tuple[Scan, np.ndarray]:
    """The synthetic head as a :class:`Scan` (in ``unit``) and its true landmarks (68, 3)."""
    img, pts = photo_landmarks()
    s = IOD_MM / np.linalg.norm(pts[36] - pts[45])  # mm per photo pixel
    n_lat, n_lon = faces_for(n_faces)
    unit_verts, faces = _grid_ellipsoid(n_lat, n_lon)
    v = unit_verts * np.array(SEMI_AXES_MM)
    front = np.clip(unit_verts[:, 2] / 0.3, 0.0, 1.0)
    nose_y = -(0.5 * (pts[27, 1] + pts[30, 1]) - PHOTO_CENTRE[1]) * s
    v[:, 2] += 18.0 * front * np.exp(-((v[:, 0] / 12.0) ** 2) - ((v[:, 1] - nose_y) / 20.0) ** 2)

    def to_uv(px: np.ndarray, py: np.ndarray) -> np.ndarray:
        return np.stack([(px + 0.5) / img.shape[1], 1.0 - (py + 0.5) / img.shape[0]], axis=-1)

    uv = to_uv(v[:, 0] / s + PHOTO_CENTRE[0], -v[:, 1] / s + PHOTO_CENTRE[1])
    skin = to_uv(np.array(SKIN_PIXEL[0]), np.array(SKIN_PIXEL[1]))
    z = unit_verts[:, 2]
    w = np.clip((z + 0.35) / 0.5, 0.0, 1.0)
    w = (w * w * (3.0 - 2.0 * w))[:, None]  # smoothstep: 1 on the front (z > 0.15 c)
    uv = w * uv + (1.0 - w) * skin

    # True landmarks: photo point -> (x, y) -> first hit along -z.
    from headprep.geometry.raycast import MeshRaycaster

    xy = np.stack([(pts[:, 0] - PHOTO_CENTRE[0]) * s, -(pts[:, 1] - PHOTO_CENTRE[1]) * s], axis=1)
    hits = MeshRaycaster(v, faces).cast(
        np.concatenate([xy, np.full((68, 1), 500.0)], 1), np.tile([0.0, 0.0, -1.0], (68, 1))
    )
    k = UNIT_TO_M["mm"] / UNIT_TO_M[unit]
    scan = Scan(
        scan_id,
        v * k,
        faces,
        unit=unit,
        uv=uv,
        texture=img.copy(),
        up=up,
        forward=forward,
        source=f"<synthetic {scan_id}>",
    )
    return scan, hits.points * k


def write_obj(
    scan: Scan, path: Path, texture_name: str | None = "texture.png", write_texture: bool = True
) -> Path:
    """Write a scan as OBJ (+ MTL + PNG when textured). With ``write_texture=False`` the MTL
    names a texture file that is not written (to test a missing texture)."""
    from headprep.imaging.qa import write_png

    path = Path(path)
    lines = []
    if scan.uv is not None and texture_name is not None:
        lines.append(f"mtllib {path.stem}.mtl\nusemtl skin")
        mtl = f"newmtl skin\nKa 1 1 1\nKd 1 1 1\nmap_Kd {texture_name}\n"
        (path.parent / f"{path.stem}.mtl").write_text(mtl)
        if write_texture and scan.texture is not None:
            write_png(path.parent / texture_name, scan.texture)
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in scan.vertices]
    if scan.uv is not None:
        lines += [f"vt {u:.9g} {v:.9g}" for u, v in scan.uv]
        lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in scan.faces + 1]
    else:
        lines += [f"f {a} {b} {c}" for a, b, c in scan.faces + 1]
    path.write_text("\n".join(lines) + "\n")
    return path
