"""Avatar meshes with colours and normals, canonical or posed, and how they are written and drawn.

- :func:`canonical_avatar` extracts the canonical mesh of an avatar
  (:func:`headprep.model.canonical_mesh.extract_canonical`) and colours it with T for the
  canonical pose (jaw ``canonical_jaw``, zero expression), with N's normals.
- :func:`pose_avatar` skins that mesh forward to FLAME pose / expression parameters (the
  avatar's identity; ``transl`` is ignored so every frame stays centred), skins N's
  normals with the blended rotations and recolours with T for the target pose.
- A model without stage 2 (``fine_trained`` False) gives grey colours and the mesh's own
  area-weighted vertex normals.

Meshes are in the training frame (FLAME6: FLAME metres x 6, template z-range centred;
``T_flame_to_train`` maps FLAME-frame metres into it). :func:`write_ply` stores vertex
colours (uint8) and normals; :func:`render_views` draws orthographic views (embree, no
OpenGL) as the unlit colour next to the normal map.
"""

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from headprep.flame.model import FlameParams
from headprep.geometry.mesh_sampling import vertex_normals
from headprep.imaging.ortho import render_yaw_views, to_uint8
from headprep.infer.avatars import Avatar, LoadedModel
from headprep.model.canonical_mesh import CanonicalMesh, extract_canonical
from headprep.model.config import MeshConfig
from headprep.train.precompute import skin_vertices

GREY = 0.7  # colour of meshes from a model without a texture net
FRAME = "training (FLAME6: 6 x FLAME metres, template z-range centred)"


@dataclass(frozen=True)
class AvatarMesh:
    """A coloured triangle mesh.

    Attributes:
        vertices: (V, 3) float64, training frame.
        faces: (F, 3) int64, outward.
        colors: (V, 3) float64 in [0, 1].
        normals: (V, 3) float64 unit normals (N's, or the mesh's).
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    normals: np.ndarray


def flame_params(
    values: dict[str, np.ndarray], betas: np.ndarray, device, dtype=torch.float32, keep_transl: bool = False
) -> FlameParams:
    """Batch-1 :class:`FlameParams` of named values (missing ones zero; ``transl`` dropped unless kept)."""
    p = FlameParams.zeros(1, n_shape=len(betas), dtype=dtype)
    out = {}
    for name in vars(p):
        cur = getattr(p, name)
        if name == "betas":
            cur = torch.tensor(np.asarray(betas), dtype=dtype)[None]
        elif name in values and (name != "transl" or keep_transl):
            v = np.array(values[name], dtype=np.float64).reshape(-1)[: cur.shape[1]]
            cur = cur.clone()
            cur[0, : len(v)] = torch.as_tensor(v, dtype=dtype)
        out[name] = cur.to(device)
    return FlameParams(**out)


def canonical_values(lm: LoadedModel) -> dict[str, np.ndarray]:
    """The canonical pose: jaw ``canonical_jaw`` about x, everything else zero."""
    return {"jaw_pose": np.array([lm.config.model.deformer.canonical_jaw, 0.0, 0.0])}


@torch.no_grad()
def _fields(
    lm: LoadedModel, av: Avatar, x_c: np.ndarray, p: FlameParams, chunk: int
) -> tuple[np.ndarray, np.ndarray]:
    """Canonical normals and colours in [0, 1] at canonical points (V, 3) for pose ``p``."""
    m, dev = lm.model, lm.device
    t = av.tensors(dev)
    vol = m.coarse.occupancy.volume(t["z_shape"])
    thetas = m.thetas(p)
    normals, colors = [], []
    for s in range(0, len(x_c), chunk):
        x = torch.as_tensor(x_c[s : s + chunk], dtype=torch.float32, device=dev)[None]
        f = m.canonical_fields(x, t["betas"], vol, t["z_detail"], t["z_color"], thetas)
        normals.append(f["normal"][0].double().cpu().numpy())
        colors.append(np.clip(0.5 * f["color"][0].double().cpu().numpy() + 0.5, 0.0, 1.0))
    empty = np.zeros((0, 3))
    return (np.concatenate(normals) if normals else empty), (np.concatenate(colors) if colors else empty)


def canonical_avatar(
    lm: LoadedModel, av: Avatar, cfg: MeshConfig, chunk: int = 32768
) -> tuple[CanonicalMesh, AvatarMesh]:
    """The avatar's canonical mesh (geometry only) and its coloured version."""
    t = av.tensors(lm.device)
    mesh = extract_canonical(lm.model.coarse, t["z_shape"], t["betas"], cfg)
    p = flame_params(canonical_values(lm), av.betas, lm.device)
    if lm.has_fine and len(mesh.vertices):
        normals, colors = _fields(lm, av, mesh.vertices, p, chunk)
    else:
        normals, colors = vertex_normals(mesh.vertices, mesh.faces), np.full(mesh.vertices.shape, GREY)
    return mesh, AvatarMesh(mesh.vertices, mesh.faces, colors, normals)


@torch.no_grad()
def pose_avatar(
    lm: LoadedModel,
    av: Avatar,
    mesh: CanonicalMesh,
    values: dict[str, np.ndarray],
    chunk: int = 32768,
    keep_transl: bool = False,
) -> AvatarMesh:
    """The canonical mesh deformed to the named FLAME parameters ``values`` (see the module docstring;
    ``keep_transl`` applies the values' ``transl``, e.g. to overlay a scan)."""
    m, dev = lm.model, lm.device
    p = flame_params(values, av.betas, dev, keep_transl=keep_transl)
    cond = m.coarse.flame6.skin_cond(p)
    x_c = torch.as_tensor(mesh.vertices, dtype=torch.float32, device=dev)
    posed = skin_vertices(m.coarse.deformer, x_c, cond, chunk).double().cpu().numpy()
    if not (lm.has_fine and len(x_c)):
        return AvatarMesh(posed, mesh.faces, np.full(posed.shape, GREY), vertex_normals(posed, mesh.faces))
    n_c, colors = _fields(lm, av, mesh.vertices, p, chunk)
    bidx = torch.zeros(len(x_c), dtype=torch.long, device=dev)
    n_t = torch.as_tensor(n_c, dtype=torch.float32, device=dev)
    normals = [
        m.coarse.deformer.skin_normals(n_t[s : s + chunk], x_c[s : s + chunk], cond, bidx[s : s + chunk])
        for s in range(0, len(x_c), chunk)
    ]
    return AvatarMesh(posed, mesh.faces, colors, torch.cat(normals).double().cpu().numpy())


def write_ply(path: str | Path, mesh: AvatarMesh) -> None:
    """Binary PLY with uint8 vertex colours and float vertex normals (training frame)."""
    import trimesh

    tm = trimesh.Trimesh(
        mesh.vertices,
        mesh.faces,
        vertex_colors=np.concatenate(
            [to_uint8(mesh.colors), np.full((len(mesh.colors), 1), 255, np.uint8)], 1
        ),
        vertex_normals=mesh.normals,
        process=False,
    )
    Path(path).write_bytes(trimesh.exchange.ply.export_ply(tm, encoding="binary", vertex_normal=True))


def framing(vertices: np.ndarray, margin: float = 1.05) -> tuple[np.ndarray, float]:
    """(centre, extent) that keep the mesh in view at every yaw about its bounding-box centre."""
    if len(vertices) == 0:
        return np.zeros(3), 1.0
    c = 0.5 * (vertices.min(0) + vertices.max(0))
    d = vertices - c
    reach = max(float(np.abs(d[:, 1]).max()), float(np.linalg.norm(d[:, [0, 2]], axis=1).max()))
    return c, margin * max(reach, 1e-6)


def render_views(
    mesh: AvatarMesh,
    yaws: np.ndarray,
    size: int = 256,
    centre: np.ndarray | None = None,
    extent: float | None = None,
) -> list[np.ndarray]:
    """One (size, 2 size, 3) uint8 image per yaw: unlit colour | normal map, white background.

    The mesh turns by each yaw about ``centre`` (default: its bounding-box centre), which
    the orthographic camera (the training views' camera: from +z, image up = +y) looks at
    with half-width ``extent`` (default: :func:`framing`, the whole mesh at every yaw).
    """
    if len(mesh.faces) == 0:
        blank = np.full((size, 2 * size, 3), 255, np.uint8)
        return [blank.copy() for _ in yaws]
    auto_c, auto_e = framing(mesh.vertices)
    centre = auto_c if centre is None else np.asarray(centre, np.float64)
    extent = auto_e if extent is None else extent
    V, F = mesh.vertices - centre, mesh.faces
    colors = mesh.colors

    def color_fn(fid, bary):
        return np.einsum("nk,nkd->nd", bary, colors[F[fid]])

    yaws = np.asarray(yaws, np.float64)
    views = render_yaw_views(
        V, F, color_fn, yaws, np.zeros(3), size=size, extent=extent, normals=mesh.normals
    )
    return [np.concatenate([views.rgb[k], views.normal[k]], axis=1) for k in range(len(yaws))]
