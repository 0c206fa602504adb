"""Deformation module: skinning / blend-basis net C, shape-removal net D, forward map, inverse.

Forward map (paper eq. 7), for a canonical point x_c (canonical pose: jaw 0.2, expression 0,
the scan's identity) of scan b::

    x_n    = D(x_c, betas_b) = x_c + d(x_c, betas_b)                  shape-neutral point
    w, P, E = C(x_n)                                                  (J,), (36, 3), (3, 50)
    x_rest = R_c^-1 (x_c - t_c) - P^T f_cano                          undo the canonical pose
    x_d    = R_t (x_rest + P^T f + E psi) + t_t + transl_b            target pose

with [R_c | t_c] = sum_j w_j A_cano[b, j], [R_t | t_t] = sum_j w_j A[b, j], f the target pose
feature and psi the target expression. The inverse finds, for each posed point and each
bone in ``init_bones``, a root of ``forward(x) - x_d`` by Broyden from that bone's rigid
inverse; gradients reach C and D through SNARF's implicit correction
``x_c = x* - J^-1 (forward(x*) - x_d)`` with ``x*`` and ``J^-1`` detached (value x* up to one
Newton refinement; d x_c / d theta = -J^-1 d forward / d theta, d x_c / d x_d = J^-1).

Shape legend: B scans, N points per scan, K candidates (len(init_bones)), M = B N K flat
points, J = 5 joints, P = 36 pose features, E = 50 expression dims. ``bidx`` (M,) gives the
scan of each flat point.
"""

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from headprep.model.broyden import broyden
from headprep.model.components.mlp import ImplicitMLP
from headprep.model.config import DeformerConfig, ShapeRemovalConfig, SkinningConfig
from headprep.model.flame6 import SkinCond


class SkinningNet(nn.Module):
    """C: shape-neutral point -> skinning weights (J), pose basis (P, 3), expression basis (3, E)."""

    def __init__(self, cfg: SkinningConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.mlp = ImplicitMLP(
            3,
            cfg.n_bones,
            cfg.width,
            cfg.depth,
            weight_norm=cfg.weight_norm,
            last_init="zero" if cfg.zero_init_skinning else "default",
            softplus_beta=cfg.softplus_beta,
        )
        self.blend_head = nn.Linear(cfg.width, cfg.n_pose_feature * 3 + 3 * cfg.n_expr)
        nn.init.zeros_(self.blend_head.weight)  # FLAME-like bases start at zero (IMavatar)
        nn.init.zeros_(self.blend_head.bias)

    def forward(self, x_n: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(..., 3) -> w (..., J), P (..., P, 3), E (..., 3, E)."""
        logits, hidden = self.mlp(x_n)
        w = torch.softmax(self.cfg.softmax_temperature * logits, dim=-1)
        blend = self.blend_head(hidden[self.cfg.blend_head_layer - 1])
        n_p = self.cfg.n_pose_feature * 3
        pose_basis = blend[..., :n_p].unflatten(-1, (self.cfg.n_pose_feature, 3))
        expr_basis = blend[..., n_p:].unflatten(-1, (3, self.cfg.n_expr))
        return w, pose_basis, expr_basis


class ShapeRemovalNet(nn.Module):
    """D: canonical point + FLAME identity -> shape-neutral point ``x + d(x, betas)``."""

    def __init__(self, cfg: ShapeRemovalConfig) -> None:
        super().__init__()
        self.mlp = ImplicitMLP(
            3,
            3,
            cfg.width,
            cfg.depth,
            cond_dim=cfg.n_betas,
            weight_norm=cfg.weight_norm,
            last_init="zero" if cfg.zero_init else "default",
            softplus_beta=cfg.softplus_beta,
        )

    def forward(self, x: Tensor, betas: Tensor) -> Tensor:
        """x (..., 3), betas (..., S) broadcastable -> (..., 3)."""
        return x + self.mlp(x, betas)[0]


def blend(w: Tensor, A: Tensor, bidx: Tensor) -> Tensor:
    """Blended transforms ``T[m] = sum_j w[m, j] A[bidx[m], j]``: (M, J), (B, J, 4, 4) -> (M, 3, 4)."""
    B, J = A.shape[:2]
    rows = A[:, :, :3, :].reshape(B, J * 12)[bidx].view(-1, J, 12)  # row gather: (M, J, 12)
    # T[m, a, c] = sum_j w[m, j] A[b(m), j, a, c]  (multiply-sum: faster than a tiny-bmm einsum)
    return (w[:, :, None] * rows).sum(1).view(-1, 3, 4)


@dataclass
class InverseResult:
    """Canonical candidates of posed points.

    Attributes:
        x_c: (B, N, K, 3) canonical points (with implicit gradients in training).
        valid: (B, N, K) bool, Broyden converged.
        residual: (B, N, K) ``|forward(x*) - x_d|``.
    """

    x_c: Tensor
    valid: Tensor
    residual: Tensor


class ForwardDeformer(nn.Module):
    """Forward map and Broyden inverse (see the module docstring for the maths and shapes).

    Args:
        cfg: Broyden settings, initial bones, Jacobian choices.
        skinning: the C net (any module ``x_n -> (w, P, E)``; tests pass an analytic field).
        shape_removal: the D net (any module ``(x, betas) -> x_n``).
    """

    def __init__(self, cfg: DeformerConfig, skinning: nn.Module, shape_removal: nn.Module) -> None:
        super().__init__()
        self.cfg = cfg
        self.skinning = skinning
        self.shape_removal = shape_removal

    @classmethod
    def from_config(cls, cfg: DeformerConfig, skin_cfg: SkinningConfig, shape_cfg: ShapeRemovalConfig):
        return cls(cfg, SkinningNet(skin_cfg), ShapeRemovalNet(shape_cfg))

    def query(self, x_c: Tensor, betas: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """x_c (M, 3), betas (M, S) -> x_n (M, 3), w (M, J), P (M, P, 3), E (M, 3, E)."""
        x_n = self.shape_removal(x_c, betas)
        return (x_n, *self.skinning(x_n))

    def forward_skin(self, x_c: Tensor, cond: SkinCond, bidx: Tensor) -> Tensor:
        """Eq. 7: canonical points (M, 3) of scans ``bidx`` -> posed points (M, 3)."""
        _, w, P, E = self.query(x_c, cond.betas[bidx])
        Tc = blend(w, cond.A_cano, bidx)
        # 1. undo the canonical pose: R_c^-1 (x_c - t_c) (the canonical correctives go in step 2)
        x_rest = torch.linalg.solve(Tc[:, :, :3], (x_c - Tc[:, :, 3])[..., None])[..., 0]
        # 2. target blend shapes: + sum_k (f_k - f_cano_k) P[k] + sum_e E[:, e] psi_e
        df = cond.pose_feature[bidx] - cond.pose_feature_cano[bidx]
        x_p = x_rest + (df[:, :, None] * P).sum(1) + (E * cond.expression[bidx][:, None, :]).sum(2)
        # 3. target skinning + translation
        Tt = blend(w, cond.A, bidx)
        return torch.einsum("mab,mb->ma", Tt[:, :, :3], x_p) + Tt[:, :, 3] + cond.transl[bidx]

    def init_candidates(self, x_d: Tensor, cond: SkinCond) -> Tensor:
        """Rigid per-bone inverses: x0[b, n, k] = A_cano[b, j_k] A[b, j_k]^-1 (x_d - transl)."""
        bones = list(self.cfg.init_bones)
        A, Ac = cond.A[:, bones], cond.A_cano[:, bones]  # (B, K, 4, 4)
        rel = Ac @ torch.linalg.inv(A)  # (B, K, 4, 4)
        x = x_d - cond.transl[:, None]
        # x0[b, n, k, a] = sum_c rel[b, k, a, c] x[b, n, c] + rel[b, k, a, 3]
        return torch.einsum("bkac,bnc->bnka", rel[..., :3, :3], x) + rel[:, None, :, :3, 3]

    def _jacobian(self, x: Tensor, cond: SkinCond, bidx: Tensor, create_graph: bool = False):
        """Returns (J (M, 3, 3) of forward_skin at x, forward_skin(x) with its graph)."""
        with torch.enable_grad():
            x = x.detach().requires_grad_(True)
            y = self.forward_skin(x, cond, bidx)
            rows = [
                torch.autograd.grad(y[:, i].sum(), x, retain_graph=True, create_graph=create_graph)[0]
                for i in range(3)
            ]
        return torch.stack(rows, dim=1), y

    def _blend_jacobian(self, x: Tensor, cond: SkinCond, bidx: Tensor) -> Tensor:
        """Approximate Jacobian R_t R_c^-1 of the blended rotations at x (M, 3)."""
        _, w, _, _ = self.query(x, cond.betas[bidx])
        Rt = blend(w, cond.A, bidx)[:, :, :3]
        Rc = blend(w, cond.A_cano, bidx)[:, :, :3]
        return Rt @ torch.linalg.inv(Rc)

    def inverse(self, x_d: Tensor, cond: SkinCond) -> InverseResult:
        """Posed points (B, N, 3) -> K canonical candidates each (see :class:`InverseResult`)."""
        B, N, _ = x_d.shape
        K = len(self.cfg.init_bones)
        bidx = torch.arange(B, device=x_d.device).repeat_interleave(N * K)
        xd = x_d[:, :, None].expand(B, N, K, 3).reshape(-1, 3)
        mode = self.cfg.train_jacobian if self.training else self.cfg.eval_jacobian
        with torch.no_grad():
            x0 = self.init_candidates(x_d.detach(), cond).reshape(-1, 3)
            xd0 = xd.detach()
            J0 = (
                self._jacobian(x0, cond, bidx)[0]
                if mode == "autograd"
                else self._blend_jacobian(x0, cond, bidx)
            )
            res = broyden(
                lambda x, ids: self.forward_skin(x, cond, bidx[ids]) - xd0[ids],
                x0,
                torch.linalg.inv(J0),
                max_steps=self.cfg.max_steps,
                cvg_tol=self.cfg.cvg_tol,
                dvg_tol=self.cfg.dvg_tol,
                eps=self.cfg.eps,
            )
        x_star = res.x
        needs_grad = torch.is_grad_enabled() and (
            x_d.requires_grad or any(p.requires_grad for p in self.parameters())
        )
        if needs_grad:
            # implicit differentiation: x_c = x* - J^-1 (f(x*) - x_d), J^-1 detached
            if self.cfg.grad_jacobian == "autograd":
                J, y = self._jacobian(x_star, cond, bidx)
                J_inv = torch.linalg.inv(J.detach())
            else:
                y = self.forward_skin(x_star.detach(), cond, bidx)
                J_inv = res.J_inv
            x_c = x_star.detach() - torch.einsum("mij,mj->mi", J_inv, y - xd)
        else:
            x_c = x_star
        return InverseResult(
            x_c=x_c.reshape(B, N, K, 3),
            valid=res.converged.reshape(B, N, K),
            residual=res.residual.reshape(B, N, K),
        )

    def skin_normals(self, n_c: Tensor, x_c: Tensor, cond: SkinCond, bidx: Tensor) -> Tensor:
        """Canonical normals (M, 3) at x_c -> unit posed normals ``(R_t R_c^-1)^-T n_c``."""
        _, w, _, _ = self.query(x_c, cond.betas[bidx])
        Rt = blend(w, cond.A, bidx)[:, :, :3]
        Rc = blend(w, cond.A_cano, bidx)[:, :, :3]
        # (R_t R_c^-1)^-T n = R_t^-T R_c^T n
        y = torch.einsum("mba,mb->ma", Rc, n_c)
        n = torch.linalg.solve(Rt.transpose(1, 2), y[..., None])[..., 0]
        return n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
