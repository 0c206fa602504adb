"""Normal field N (paper eq. 3): shape-neutral point + [z_detail, f_s] -> normal n_c, feature f_n.

Evaluated at the shape-neutral canonical point ``x_n = D(x_c, betas)`` like G
(reference/ganhead.md §2.6, ``norm.yaml``: 256 x 8, skip at 4, 6 PE frequencies). The
condition is the detail code concatenated with G's shape feature f_s at that point. The
output is a canonical-space normal (normalised here; it is skinned to a posed frame with
:meth:`headprep.model.deformer.ForwardDeformer.skin_normals`); the feature f_n (the last
hidden activation) feeds the texture net.
"""

import torch
from torch import Tensor, nn

from headprep.model.components.mlp import ImplicitMLP
from headprep.model.config import ModelConfig


def unit(v: Tensor, eps: float = 1e-12) -> Tensor:
    """Rows scaled to unit length (zero rows stay zero)."""
    return v / v.norm(dim=-1, keepdim=True).clamp_min(eps)


class NormalField(nn.Module):
    """``forward(x_n, z_detail, f_s) -> (unit canonical normals, features f_n)``.

    Args:
        cfg: network sizes (``cfg.normal``, ``cfg.dim_detail``).
        shape_feature_dim: size of G's feature f_s.
    """

    def __init__(self, cfg: ModelConfig, shape_feature_dim: int) -> None:
        super().__init__()
        self.dim_detail = cfg.dim_detail
        self.mlp = ImplicitMLP.from_config(cfg.normal, 3, cfg.dim_detail + shape_feature_dim)

    def get_out_dim(self) -> int:
        return 3

    @property
    def feature_dim(self) -> int:
        """Size of f_n (the last hidden width)."""
        return self.mlp.feature_dim

    def forward(self, x_n: Tensor, z_detail: Tensor, f_s: Tensor) -> tuple[Tensor, Tensor]:
        """x_n (B, P, 3), z_detail (B, n_d), f_s (B, P, F) -> normals (B, P, 3), f_n (B, P, F_n)."""
        B, P = x_n.shape[:2]
        cond = torch.cat([z_detail[:, None].expand(B, P, self.dim_detail), f_s.to(x_n.dtype)], dim=-1)
        out, hidden = self.mlp(x_n, cond)
        return unit(out), hidden[-1]
