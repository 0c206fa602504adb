"""The implicit MLP shared by every GANHead network (IDR-style, our own implementation).

Layout: ``dims = [d_emb] + [width] * depth + [d_out]`` with ``depth + 1`` linear layers.
The conditioning vector (``cond_dim``) is concatenated to the input of layer 0. A layer
listed in ``skip_in`` receives ``[h, embedded input] / sqrt(2)``; the layer feeding it
outputs ``width - d_emb`` so that the concatenation is ``width`` wide. Hidden layers use
Softplus(beta); the last layer is linear. The "feature" of the network is the last hidden
activation (the input of the last linear layer before any skip concatenation): 229-d for
the geometry net (256 - 27).

Geometric initialisation (occupancy sign: positive logit inside) follows the IDR recipe:
hidden weights N(0, sqrt(2 / out)), biases 0, the positional-encoding and condition columns
of layer 0 and the PE columns of skip layers zeroed (so the net starts as a function of xyz
alone: our generator's features are O(1) at a zero code, and random condition columns
would break the ball; the reference keeps them random), and
the last layer N(-sqrt(pi / fan_in), 1e-4) with bias ``init_bias``: a ball of radius about
``init_bias`` that is inside.
"""

import math
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.nn.utils import parametrizations

from headprep.model.components.encodings import PositionalEncoding

LastInit = Literal["default", "geometric", "zero"]


class ScaledSoftplus(nn.Module):
    """``softplus(beta x) / beta`` (= ``nn.Softplus(beta)``, linear above beta x = 20).

    Written through the beta = 1 kernel, which is about 10x faster on CPU than PyTorch's
    beta != 1 path.
    """

    def __init__(self, beta: float = 100.0) -> None:
        super().__init__()
        self.beta = beta

    def forward(self, x: Tensor) -> Tensor:
        return F.softplus(x * self.beta) / self.beta


class ImplicitMLP(nn.Module):
    """MLP ``(x, cond) -> (out, hidden activations)``.

    Args:
        in_dim: raw input size (3 for points).
        out_dim: output size.
        width: hidden width.
        depth: number of hidden layers.
        skip_in: indices of linear layers whose input gets the embedded input concatenated.
        cond_dim: size of the vector concatenated to the input of layer 0 (0: none).
        multires: positional-encoding frequencies (0: raw input).
        geometric_init: IDR geometric initialisation of the hidden layers.
        last_init: ``"geometric"`` (occupancy ball), ``"zero"`` (outputs exactly ``0`` at
            start; with weight norm the gain is zeroed) or ``"default"`` (PyTorch init).
        init_bias: last-layer bias for ``last_init="geometric"``.
        weight_norm: weight-normalise every linear layer.
        softplus_beta: beta of the Softplus activations.
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        width: int,
        depth: int,
        skip_in: tuple[int, ...] = (),
        cond_dim: int = 0,
        multires: int = 0,
        geometric_init: bool = False,
        last_init: LastInit = "default",
        init_bias: float = 1.0,
        weight_norm: bool = True,
        softplus_beta: float = 100.0,
    ) -> None:
        super().__init__()
        self.encoding = PositionalEncoding(in_dim, multires)
        d_emb = self.encoding.get_out_dim()
        self.d_emb, self.cond_dim, self.out_dim, self.multires = d_emb, cond_dim, out_dim, multires
        self.skip_in = tuple(skip_in)
        dims = [d_emb] + [width] * depth + [out_dim]
        self.n_linear = depth + 1
        for s in self.skip_in:
            if not 1 <= s <= depth:
                raise ValueError(f"skip layer {s} must be in 1..{depth}")
        layers = []
        for layer in range(self.n_linear):
            fan_in = dims[layer] + (cond_dim if layer == 0 else 0)
            fan_out = dims[layer + 1] - d_emb if (layer + 1) in self.skip_in else dims[layer + 1]
            lin = nn.Linear(fan_in, fan_out)
            self._init_layer(lin, layer, geometric_init, last_init, init_bias, weight_norm)
            if weight_norm:
                lin = parametrizations.weight_norm(lin)
                if layer == self.n_linear - 1 and last_init == "zero":
                    with torch.no_grad():
                        lin.parametrizations.weight.original0.zero_()  # gain g = 0 -> weight 0
            layers.append(lin)
        self.layers = nn.ModuleList(layers)
        self.activation = ScaledSoftplus(softplus_beta)
        # the feature is the last hidden activation, before any skip concatenation
        self.feature_dim = dims[-2] - d_emb if self.n_linear - 1 in self.skip_in else dims[-2]

    def _init_layer(
        self, lin: nn.Linear, layer: int, geometric: bool, last_init: str, bias: float, weight_norm: bool
    ) -> None:
        last = layer == self.n_linear - 1
        with torch.no_grad():
            if last and last_init == "geometric":
                nn.init.normal_(lin.weight, mean=-math.sqrt(math.pi / lin.in_features), std=1e-4)
                nn.init.constant_(lin.bias, bias)
                if self.multires > 0 and layer in self.skip_in:
                    # the skip feeds the last layer (geometry net): without this the cos columns
                    # (about 1 near the origin) shift the whole field by about -1
                    lin.weight[:, -(self.d_emb - 3) :] = 0.0
            elif last and last_init == "zero":
                nn.init.zeros_(lin.bias)
                if not weight_norm:  # with weight norm the direction v stays random, the gain is zeroed
                    nn.init.zeros_(lin.weight)
            elif geometric and not last:
                nn.init.normal_(lin.weight, 0.0, math.sqrt(2.0 / lin.out_features))
                nn.init.zeros_(lin.bias)
                if layer == 0:
                    lin.weight[:, 3:] = 0.0  # PE and condition columns: start as a function of xyz
                elif self.multires > 0 and layer in self.skip_in:
                    lin.weight[:, -(self.d_emb - 3) :] = 0.0  # PE part of the skip concatenation

    @classmethod
    def from_config(cls, section, out_dim: int, cond_dim: int, **init) -> "ImplicitMLP":
        """A point MLP (3-d input) sized by a config section with ``width``, ``depth``,
        ``skip_in``, ``multires``, ``weight_norm`` and ``softplus_beta`` (the geometry,
        normal and texture sections); ``init``: the initialisation arguments."""
        return cls(
            3,
            out_dim,
            section.width,
            section.depth,
            skip_in=section.skip_in,
            cond_dim=cond_dim,
            multires=section.multires,
            weight_norm=section.weight_norm,
            softplus_beta=section.softplus_beta,
            **init,
        )

    def get_out_dim(self) -> int:
        return self.out_dim

    def forward(self, x: Tensor, cond: Tensor | None = None) -> tuple[Tensor, list[Tensor]]:
        """Evaluate the MLP.

        Args:
            x: (..., in_dim) points.
            cond: (..., cond_dim) conditioning, broadcast to ``x``'s leading shape, or None.

        Returns:
            ``out`` (..., out_dim) and the list of the ``depth`` hidden activations (the last
            one is the feature, ``feature_dim`` wide).
        """
        emb = self.encoding(x)
        h = emb
        if self.cond_dim:
            if cond is None:
                raise ValueError("this MLP needs a condition vector")
            h = torch.cat([h, cond.expand(*x.shape[:-1], self.cond_dim)], dim=-1)
        hidden = []
        for layer, lin in enumerate(self.layers):
            if layer in self.skip_in:
                h = torch.cat([h, emb], dim=-1) / math.sqrt(2.0)
            h = lin(h)
            if layer < self.n_linear - 1:
                h = self.activation(h)
                hidden.append(h)
        return h, hidden
