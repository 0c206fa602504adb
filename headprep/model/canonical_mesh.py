"""Canonical meshes of GANHead avatars: the 0-logit surface of ``G(D(x_c, betas), volume(z))``.

The search box is the bounding box of the canonical FLAME6 mesh with the avatar's identity,
enlarged by ``MeshConfig.padding`` per side and made a cube; the grid is refined only near
the surface (:func:`headprep.geometry.isosurface.multires_grid`), then marching cubes and
small-component removal. Vertices are canonical points x_c in the training frame
(canonical pose: jaw ``canonical_jaw``, the avatar's identity), float64.
"""

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from headprep.geometry.isosurface import GridResult, cube_box, extract_isosurface
from headprep.model.config import MeshConfig
from headprep.model.ganhead import GANHead


@dataclass(frozen=True)
class CanonicalMesh:
    """A canonical avatar mesh.

    Attributes:
        vertices: (V, 3) float64 canonical points x_c, training frame.
        faces: (F, 3) int64, normals outwards.
        grid: the occupancy grid it was extracted from (values are logits).
    """

    vertices: np.ndarray
    faces: np.ndarray
    grid: GridResult


def canonical_box(model: GANHead, betas: Tensor, padding: float) -> tuple[np.ndarray, float]:
    """(origin, side) of the search cube around the canonical FLAME6 mesh with identity ``betas`` (1, S)."""
    with torch.no_grad():
        v = model.flame6.canonical(betas.to(model.flame6.dtype))["vertices"][0].cpu().double().numpy()
    return cube_box(v.min(0), v.max(0), padding)


def logit_fn(model: GANHead, volume: Tensor, betas: Tensor):
    """``(P, 3) numpy canonical points -> (P,) numpy logits`` of one avatar (no grad)."""
    device = volume.device

    @torch.no_grad()
    def fn(points: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(points, dtype=torch.float32, device=device)[None]
        x_n = model.deformer.shape_removal(x, betas[:, None].to(device=device, dtype=torch.float32))
        return model.neutral_logits(x_n, volume)[0][0].float().cpu().numpy()

    return fn


@torch.no_grad()
def extract_canonical(model: GANHead, z_shape: Tensor, betas: Tensor, cfg: MeshConfig) -> CanonicalMesh:
    """Canonical mesh of the avatar with shape code ``z_shape`` (1, n_s) and identity ``betas`` (1, S)."""
    device = model.z_shape.weight.device
    z = z_shape.to(device=device, dtype=torch.float32)
    b = betas.to(device=device, dtype=torch.float32)
    with model.autocast(device):
        vol = model.occupancy.volume(z)
    origin, side = canonical_box(model, b, cfg.padding)
    verts, faces, grid = extract_isosurface(
        logit_fn(model, vol, b),
        origin,
        side,
        cfg.resolution,
        coarse=cfg.coarse_resolution,
        level=0.0,
        dilate=cfg.dilate,
        min_component=cfg.min_component,
        chunk=cfg.chunk,
    )
    return CanonicalMesh(verts, faces, grid)
