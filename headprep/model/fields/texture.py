"""Texture field T (paper eq. 4): point + [z_color, pose, expression, f_s, f_n] -> colour.

Evaluated at the shape-neutral point ``x_n`` (reference/ganhead.md §2.6, ``tex.yaml``:
256 x 8, skip at 4, 6 PE frequencies, linear output). The condition is the colour code,
the 15 FLAME pose values and 50 expression values of the frame being coloured
(:func:`texture_thetas`), and the shape and normal features. Colours are in [-1, 1]
(the trainer maps [0, 1] colours with ``2 c - 1``); the output is not clamped.
"""

import torch
from torch import Tensor, nn

from headprep.flame.model import FlameParams
from headprep.model.components.mlp import ImplicitMLP
from headprep.model.config import ModelConfig

N_POSE = 15  # FLAME pose [global, neck, jaw, leye, reye] axis-angle


def texture_thetas(p: FlameParams, n_expr: int, global_orient: bool = False) -> Tensor:
    """(B, 15 + n_expr) pose and expression condition; the global rotation zeroed unless asked."""
    pose = p.full_pose
    if not global_orient:
        pose = torch.cat([torch.zeros_like(pose[:, :3]), pose[:, 3:]], dim=1)
    return torch.cat([pose, p.expression[:, :n_expr]], dim=1)


class TextureField(nn.Module):
    """``forward(x_n, z_color, thetas, f_s, f_n) -> colours (B, P, 3)`` in [-1, 1].

    Args:
        cfg: network sizes (``cfg.texture``, ``cfg.dim_color``, ``cfg.skinning.n_expr``).
        shape_feature_dim: size of f_s.
        normal_feature_dim: size of f_n.
    """

    def __init__(self, cfg: ModelConfig, shape_feature_dim: int, normal_feature_dim: int) -> None:
        super().__init__()
        self.n_theta = N_POSE + cfg.skinning.n_expr
        self.dim_color = cfg.dim_color
        cond_dim = cfg.dim_color + self.n_theta + shape_feature_dim + normal_feature_dim
        self.mlp = ImplicitMLP.from_config(cfg.texture, 3, cond_dim)

    def get_out_dim(self) -> int:
        return 3

    def forward(self, x_n: Tensor, z_color: Tensor, thetas: Tensor, f_s: Tensor, f_n: Tensor) -> Tensor:
        """x_n (B, P, 3), z_color (B, n_c), thetas (B, 65), f_s, f_n (B, P, .) -> (B, P, 3)."""
        B, P = x_n.shape[:2]
        per_scan = torch.cat([z_color, thetas.to(z_color.dtype)], dim=-1)[:, None]
        cond = torch.cat([per_scan.expand(B, P, per_scan.shape[-1]), f_s.to(x_n.dtype), f_n], dim=-1)
        return self.mlp(x_n, cond)[0]
