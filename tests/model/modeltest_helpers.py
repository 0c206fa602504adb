"""Helpers of the model / train tests: random FLAME parameters and closed-form skinning /
shape-removal fields (a module with a repo-unique name, imported by the test files)."""

import numpy as np
import torch
from torch import nn

from headprep.flame.model import FlameParams


def random_params(
    rng: np.random.Generator, batch: int, dtype=torch.float64, pose: float = 1.0
) -> FlameParams:
    """Moderate random poses / identities / expressions (FLAME frame values)."""
    t = lambda a: torch.as_tensor(a, dtype=dtype)  # noqa: E731
    jaw = np.zeros((batch, 3))
    jaw[:, 0] = rng.uniform(0.0, 0.35, batch) * pose
    return FlameParams(
        betas=t(rng.normal(0, 1, (batch, 100))),
        expression=t(rng.normal(0, 1, (batch, 50))),
        global_orient=t(rng.normal(0, 0.2, (batch, 3)) * pose),
        neck_pose=t(rng.normal(0, 0.2, (batch, 3)) * pose),
        jaw_pose=t(jaw),
        leye_pose=t(rng.normal(0, 0.15, (batch, 3)) * pose),
        reye_pose=t(rng.normal(0, 0.15, (batch, 3)) * pose),
        transl=t(rng.normal(0, 0.01, (batch, 3))),
    )


class AnalyticSkinning(nn.Module):
    """Smooth closed-form C: Gaussian-falloff skinning weights about fixed joint centres and
    small sinusoidal pose / expression bases (training-frame units)."""

    def __init__(self, centres: torch.Tensor, sigma: float = 0.35, seed: int = 0, amp: float = 0.02):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.register_buffer("centres", centres.clone())
        self.sigma = sigma
        self.register_buffer("kp", torch.randn(36, 3, 3, generator=g, dtype=centres.dtype))
        self.register_buffer("ke", torch.randn(3, 50, 3, generator=g, dtype=centres.dtype))
        self.amp = amp

    def forward(self, x):
        d2 = ((x[..., None, :] - self.centres) ** 2).sum(-1)
        w = torch.softmax(-d2 / (2 * self.sigma**2), dim=-1)
        P = self.amp * torch.sin(torch.einsum("kdc,...c->...kd", self.kp, x))
        E = 0.2 * self.amp * torch.sin(torch.einsum("dec,...c->...de", self.ke, x))
        return w, P, E


class AnalyticShapeRemoval(nn.Module):
    """Smooth closed-form D: x + 0.01 sin(x Q + betas[:3])."""

    def __init__(self, seed: int = 1, dtype=torch.float64):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.register_buffer("Q", torch.randn(3, 3, generator=g, dtype=dtype))

    def forward(self, x, betas):
        return x + 0.01 * torch.sin(x @ self.Q + 0.1 * betas[..., :3])
