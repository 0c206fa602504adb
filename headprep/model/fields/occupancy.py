"""Occupancy field: style generator (code -> feature volume) + occupancy MLP G.

G is evaluated at shape-neutral canonical points ``x_n`` (reference/ganhead.md §2.6): the
input is the positional encoding of ``x_n`` plus the generator feature trilinearly sampled
at ``x_n`` (zero outside [-1, 1]^3). Output: one occupancy logit (positive = inside, level
0 = the surface) and the 229-d shape feature f_s (the last hidden activation) that stage 2
feeds to the normal and texture nets.
"""

from torch import Tensor, nn

from headprep.model.components.mlp import ImplicitMLP
from headprep.model.components.style_generator import StyleGenerator3D, sample_volume
from headprep.model.config import ModelConfig


class OccupancyField(nn.Module):
    """``volume(z)`` then ``forward(x_n, volume) -> (logits, features)``."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        g, m = cfg.generator, cfg.geometry
        self.generator = StyleGenerator3D(
            z_dim=cfg.dim_shape,
            const_channels=g.const_channels,
            const_size=g.const_size,
            channels=g.channels,
            n_adain=g.n_adain,
            leaky_slope=g.leaky_slope,
            const_init_std=g.const_init_std,
        )
        self.mlp = ImplicitMLP.from_config(
            m,
            1,
            cfg.feature_dim,
            geometric_init=m.geometric_init,
            last_init="geometric" if m.geometric_init else "default",
            init_bias=m.init_bias,
        )

    def get_out_dim(self) -> int:
        return 1

    @property
    def feature_dim(self) -> int:
        """Size of the shape feature f_s (229 at the reference sizes)."""
        return self.mlp.feature_dim

    def volume(self, z: Tensor) -> Tensor:
        """Shape codes (B, n_s) -> feature volumes (B, n_f, D, H, W) over [-1, 1]^3."""
        return self.generator(z)

    def forward(self, x_n: Tensor, volume: Tensor) -> tuple[Tensor, Tensor]:
        """Shape-neutral points (B, P, 3) -> logits (B, P) and features (B, P, feature_dim)."""
        feat = sample_volume(volume, x_n).to(x_n.dtype)
        out, hidden = self.mlp(x_n, feat)
        return out[..., 0], hidden[-1]
