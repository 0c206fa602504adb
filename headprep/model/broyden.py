"""Batched root finding with Broyden's (good) method for many independent 3-d problems.

Solves ``g_i(x_i) = 0`` for M points at once. Each point keeps its own 3x3 inverse-Jacobian
estimate, updated by the rank-1 "good Broyden" rule. Points leave the active set once they
converge (``|g| < cvg_tol``) or diverge (``|g| > dvg_tol``); only active points are
evaluated, so ``fn`` receives the indices of the points it must evaluate. The best iterate
(smallest ``|g|``) of every point is returned. Runs without autograd.

Shapes: M points; x (M, 3); J_inv (M, 3, 3).
"""

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass
class BroydenResult:
    """Outcome of :func:`broyden`.

    Attributes:
        x: (M, 3) best iterate of each point.
        residual: (M,) ``|g(x)|`` at that iterate.
        converged: (M,) bool, ``residual < cvg_tol``.
        J_inv: (M, 3, 3) the last inverse-Jacobian estimate.
        n_steps: iterations run.
    """

    x: Tensor
    residual: Tensor
    converged: Tensor
    J_inv: Tensor
    n_steps: int


@torch.no_grad()
def broyden(
    fn: Callable[[Tensor, Tensor], Tensor],
    x0: Tensor,
    J_inv0: Tensor,
    *,
    max_steps: int = 50,
    cvg_tol: float = 1e-5,
    dvg_tol: float = 1.0,
    eps: float = 1e-6,
) -> BroydenResult:
    """Find roots of ``fn`` from ``x0``.

    Args:
        fn: ``fn(x_sub, ids) -> g_sub``: residuals (m, 3) of the points ``ids`` (m,) at
            positions ``x_sub`` (m, 3).
        x0: (M, 3) initial points.
        J_inv0: (M, 3, 3) initial inverse Jacobians of the residual.
        max_steps: iteration limit.
        cvg_tol: convergence threshold on ``|g|``.
        dvg_tol: points with ``|g|`` above this stop iterating.
        eps: rank-1 updates with ``|dx^T J_inv dg| < eps`` are skipped.

    Returns:
        A :class:`BroydenResult`.
    """
    M = x0.shape[0]
    all_ids = torch.arange(M, device=x0.device)
    x = x0.clone()
    J = J_inv0.clone()
    g = fn(x, all_ids)
    norm = g.norm(dim=-1)
    best_x, best = x.clone(), norm.clone()
    active = (norm >= cvg_tol) & (norm <= dvg_tol) & torch.isfinite(norm)
    steps = 0
    for steps in range(1, max_steps + 1):  # noqa: B007
        ids = active.nonzero()[:, 0]
        if ids.numel() == 0:
            steps -= 1
            break
        xa, ga, Ja = x[ids], g[ids], J[ids]
        # 1. quasi-Newton step dx = -J_inv g
        dx = -torch.einsum("mij,mj->mi", Ja, ga)
        xn = xa + dx
        gn = fn(xn, ids)
        dg = gn - ga
        # 2. good Broyden: J_inv += (dx - J_inv dg) (dx^T J_inv) / (dx^T J_inv dg)
        Jdg = torch.einsum("mij,mj->mi", Ja, dg)
        dxJ = torch.einsum("mi,mij->mj", dx, Ja)
        denom = (dx * Jdg).sum(-1)
        ok = denom.abs() > eps
        safe = torch.where(ok, denom, torch.ones_like(denom))
        update = (dx - Jdg)[:, :, None] * dxJ[:, None, :] / safe[:, None, None]
        Ja = Ja + update * ok[:, None, None].to(update.dtype)
        x[ids], g[ids], J[ids] = xn, gn, Ja
        # 3. bookkeeping: best iterate, active set
        nn = gn.norm(dim=-1)
        finite = torch.isfinite(nn)
        better = (nn < best[ids]) & finite
        best_x[ids[better]] = xn[better]
        best[ids[better]] = nn[better]
        active[ids] = (nn >= cvg_tol) & (nn <= dvg_tol) & finite
    return BroydenResult(x=best_x, residual=best, converged=best < cvg_tol, J_inv=J, n_steps=steps)
