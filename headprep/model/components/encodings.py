"""Positional encodings (NeRF style) as ``FieldComponent``-like modules with ``get_out_dim()``."""

import torch
from torch import Tensor, nn


class PositionalEncoding(nn.Module):
    """``x -> [x, sin(2^0 x), cos(2^0 x), ..., sin(2^(L-1) x), cos(2^(L-1) x)]``.

    Frequencies are log-sampled powers of two; the raw input is kept first, so
    ``get_out_dim() = in_dim * (1 + 2 L)`` (27 for xyz with L = 4, 39 with L = 6). ``L = 0``
    is the identity.

    Args:
        in_dim: size of the last axis of the input.
        n_frequencies: L ("multires" in the reference configs).
    """

    def __init__(self, in_dim: int = 3, n_frequencies: int = 4) -> None:
        super().__init__()
        self.in_dim = in_dim
        self.n_frequencies = n_frequencies
        self.register_buffer(
            "freqs", 2.0 ** torch.arange(n_frequencies, dtype=torch.float32), persistent=False
        )

    def get_out_dim(self) -> int:
        return self.in_dim * (1 + 2 * self.n_frequencies)

    def forward(self, x: Tensor) -> Tensor:
        """(..., in_dim) -> (..., get_out_dim())."""
        if self.n_frequencies == 0:
            return x
        # scaled[..., k, d] = 2^k x[..., d]; per frequency [sin(all d), cos(all d)]
        scaled = x[..., None, :] * self.freqs.to(x.dtype)[:, None]
        sincos = torch.stack([torch.sin(scaled), torch.cos(scaled)], dim=-2)  # (..., L, 2, d)
        return torch.cat([x, sincos.flatten(-3)], dim=-1)
