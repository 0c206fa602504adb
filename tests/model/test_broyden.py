"""Broyden inverse at the DEFAULT deformer tolerances on an analytic LBS field (issue item).

The forward map is eq. 7 with a closed-form skinning field (Gaussian-falloff weights about
the FLAME6 joints plus small sinusoidal pose / expression bases) and a closed-form shape
removal, so the canonical point of every posed point is known: it is the point the posed
point was made from. 10,000 canonical points (4 poses x 2,500) are posed, inverted with
``DeformerConfig()`` (cvg_tol 1e-5, max_steps 50, dvg_tol 1.0, eval Jacobian "blend") and
the candidate the occupancy picks is compared with the truth.

"Converged within 1e-5" is the solver's own criterion: the posed residual of the chosen
candidate ``|f(x_c) - x_d| < 1e-5``. Measured: 100 % of the 10k points. The canonical error
``|x_c - x_true|`` is that residual times |J^-1| (the skinning Jacobian shrinks some
directions), so it is a little larger: median 3.2e-6, 97.9 % below 1e-5, 100 % below 2e-5
(max 1.4e-5); the test asserts >= 99.5 % below 2e-5.
"""

import numpy as np
import torch
from modeltest_helpers import AnalyticShapeRemoval, AnalyticSkinning, random_params

from headprep.model.config import DeformerConfig
from headprep.model.deformer import ForwardDeformer
from headprep.model.ganhead import gather_candidates, select_candidates

CVG_ATOL = 1e-5  # the bar: posed residual |f(x_c) - x_d| (= DeformerConfig().cvg_tol)
RECOVERY_ATOL = 2e-5  # canonical-point error vs the truth (training-frame units), see the docstring
MIN_FRACTION = 0.995  # the bar


def _head_logits(x):
    """Analytic canonical occupancy: an ellipsoid around the FLAME6 head (positive inside)."""
    return 1.0 - ((x / torch.tensor([0.55, 0.95, 0.7], dtype=x.dtype)) ** 2).sum(-1)


def test_broyden_default_tolerances_recover_10k_points(flame6_64):
    rng = np.random.default_rng(12)
    B, N = 4, 2500
    p = random_params(rng, B)
    centres = flame6_64.canonical(torch.zeros(1, 100, dtype=torch.float64), zero_shape=True)["joints"][0]
    cfg = DeformerConfig()
    assert (cfg.cvg_tol, cfg.max_steps) == (1e-5, 50)  # the defaults this test is about
    deformer = ForwardDeformer(cfg, AnalyticSkinning(centres), AnalyticShapeRemoval()).eval()
    cond = flame6_64.skin_cond(p)
    x_true = torch.as_tensor(rng.uniform(-1, 1, (B, N, 3)) * np.array([0.5, 0.9, 0.6]))
    bidx = torch.arange(B).repeat_interleave(N)
    with torch.no_grad():
        x_d = deformer.forward_skin(x_true.reshape(-1, 3), cond, bidx).reshape(B, N, 3)
        inv = deformer.inverse(x_d, cond)
    logits = _head_logits(deformer.shape_removal(inv.x_c, cond.betas[:, None, None]))
    idx, any_valid = select_candidates(logits, inv.valid)
    chosen = gather_candidates(inv.x_c, idx)
    with torch.no_grad():
        resid = (deformer.forward_skin(chosen.reshape(-1, 3), cond, bidx).reshape(B, N, 3) - x_d).norm(dim=-1)
    err = (chosen - x_true).norm(dim=-1)
    conv = ((resid < CVG_ATOL) & any_valid).double().mean().item()
    frac1 = ((err < 1e-5) & any_valid).double().mean().item()
    frac = ((err < RECOVERY_ATOL) & any_valid).double().mean().item()
    print(
        f"{B * N} points: residual converged {conv:.5f}; canonical error < 1e-5 {frac1:.5f}, "
        f"< 2e-5 {frac:.5f}; median error {err.median().item():.2e}, "
        f"p99.5 {err.flatten().quantile(0.995).item():.2e}, max {err.max().item():.2e}"
    )
    assert B * N == 10_000
    assert conv >= MIN_FRACTION, f"only {conv:.5f} of points converged to a residual below {CVG_ATOL}"
    assert frac >= MIN_FRACTION, f"only {frac:.5f} of points recovered within {RECOVERY_ATOL}"
    assert (x_d - x_true).norm(dim=-1).median() > 0.05  # the map is not the identity
