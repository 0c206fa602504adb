"""3D style-based feature generator: shape code -> feature volume over [-1, 1]^3.

A learned constant (C0, D0, H0, W0) is modulated by AdaIN with a per-channel scale and
shift predicted from the code, then upsampled ``len(channels)`` times (trilinear x2,
align_corners) with a 3x3x3 convolution after each. The first ``n_adain`` blocks are
followed by AdaIN, every block by LeakyReLU. At the reference sizes: constant
(256, 2, 8, 8) -> (128, 4, 16, 16) -> (64, 8, 32, 32) -> (64, 16, 64, 64) = (C, z, y, x).

Volume axes follow ``torch.nn.functional.grid_sample``: (B, C, D, H, W) with D along z,
H along y, W along x, so a point (x, y, z) in [-1, 1]^3 is sampled at grid (x, y, z).
The scale half of each style layer has its bias initialised to 1 (StyleGAN practice) so a
zero code (the auto-decoder's initial codes) gives an unmodulated, normalised volume.
"""

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def adain(x: Tensor, style: Tensor, eps: float = 1e-5) -> Tensor:
    """Normalise each channel over space, then ``scale * x + shift``.

    Args:
        x: (B, C, D, H, W).
        style: (B, 2 C) as [scale, shift].
    """
    B, C = x.shape[:2]
    flat = x.reshape(B, C, -1)
    mean = flat.mean(dim=2, keepdim=True)
    var = flat.var(dim=2, unbiased=False, keepdim=True)
    normed = ((flat - mean) / torch.sqrt(var + eps)).reshape_as(x)
    scale, shift = style[:, :C], style[:, C:]
    return normed * scale[:, :, None, None, None] + shift[:, :, None, None, None]


class StyleGenerator3D(nn.Module):
    """``z (B, z_dim) -> volume (B, channels[-1], D0 2^n, H0 2^n, W0 2^n)``.

    Args:
        z_dim: shape-code size (n_s, 256 in the reference).
        const_channels: channels of the learned constant.
        const_size: (D0, H0, W0) of the constant.
        channels: output channels of each upsampling block.
        n_adain: how many blocks (from the first) are style-modulated.
        leaky_slope: LeakyReLU negative slope.
        const_init_std: std of the constant's initialisation.
    """

    def __init__(
        self,
        z_dim: int = 256,
        const_channels: int = 256,
        const_size: tuple[int, int, int] = (2, 8, 8),
        channels: tuple[int, ...] = (128, 64, 64),
        n_adain: int = 2,
        leaky_slope: float = 0.01,
        const_init_std: float = 0.002,
    ) -> None:
        super().__init__()
        self.const = nn.Parameter(const_init_std * torch.randn(1, const_channels, *const_size))
        self.styles = nn.ModuleList([nn.Linear(z_dim, 2 * const_channels)])
        self.styles.extend(nn.Linear(z_dim, 2 * c) for c in channels[:n_adain])
        for style in self.styles:
            c = style.out_features // 2
            with torch.no_grad():
                style.bias[:c].fill_(1.0)
                style.bias[c:].zero_()
        ins = (const_channels, *channels[:-1])
        self.convs = nn.ModuleList(nn.Conv3d(i, o, kernel_size=3, padding=1) for i, o in zip(ins, channels))
        self.n_adain = n_adain
        self.leaky_slope = leaky_slope
        self.out_channels = channels[-1]
        self.out_size = tuple(s * 2 ** len(channels) for s in const_size)

    def get_out_dim(self) -> int:
        return self.out_channels

    def forward(self, z: Tensor) -> Tensor:
        """(B, z_dim) -> (B, C, D, H, W)."""
        x = self.const.expand(z.shape[0], *self.const.shape[1:])
        x = F.leaky_relu(adain(x, self.styles[0](z)), self.leaky_slope)
        for k, conv in enumerate(self.convs):
            x = F.interpolate(x, scale_factor=2.0, mode="trilinear", align_corners=True)
            x = conv(x)
            if k < self.n_adain:
                x = adain(x, self.styles[k + 1](z))
            x = F.leaky_relu(x, self.leaky_slope)
        return x


def sample_volume(volume: Tensor, points: Tensor) -> Tensor:
    """Trilinear features at points (zero outside [-1, 1]^3, align_corners=True).

    Args:
        volume: (B, C, D, H, W).
        points: (B, P, 3) as (x, y, z) in the volume's [-1, 1]^3 frame.

    Returns:
        (B, P, C) float32.
    """
    B, P = points.shape[:2]
    # float32 coordinates and volume even under bf16 autocast: bf16 would quantise the sample
    # positions to ~1/128 of the cube, coarser than the near-surface noise
    with torch.autocast(points.device.type, enabled=False):
        grid = points.reshape(B, P, 1, 1, 3).float()
        feat = F.grid_sample(volume.float(), grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return feat.reshape(B, volume.shape[1], P).transpose(1, 2)
