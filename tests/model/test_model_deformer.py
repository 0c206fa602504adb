"""Forward map (eq. 7), Broyden inverse, implicit gradients and normal skinning."""

import numpy as np
import torch
from modeltest_helpers import AnalyticShapeRemoval, AnalyticSkinning, random_params
from torch import nn

from headprep.geometry.frames import apply, flame_to_train
from headprep.model.broyden import broyden
from headprep.model.config import DeformerConfig, ShapeRemovalConfig, SkinningConfig
from headprep.model.deformer import ForwardDeformer, ShapeRemovalNet, SkinningNet
from headprep.model.ganhead import gather_candidates, select_candidates
from headprep.tolerances import TOL

RECOVERY_ATOL = 1e-5  # canonical-point accuracy the inverse must reach (training-frame units)


def test_flame6_equals_flame_to_train_of_flame(rflame, flame6_64):
    p = random_params(np.random.default_rng(0), 3)
    ref = rflame.layer()(p)["vertices"].numpy()
    T = flame_to_train(rflame.v_template)
    got = flame6_64.posed(p)["vertices"].numpy()
    np.testing.assert_allclose(got, np.stack([apply(T, v) for v in ref]), rtol=0, atol=TOL.f64)


class _VertexOracle(nn.Module):
    """C that returns FLAME6's own per-vertex attributes at (exactly) FLAME vertices."""

    def __init__(self, flame6, verts):
        super().__init__()
        self.f6, self.verts = flame6, verts.reshape(-1, 3)

    def forward(self, x):
        idx = torch.cdist(x, self.verts).argmin(1) % self.f6.weights.shape[0]
        return self.f6.weights[idx], self.f6.posedirs_v[idx], self.f6.exprdirs_v[idx]


class _Identity(nn.Module):
    def forward(self, x, betas):
        return x


def test_forward_map_of_flame_attributes_reproduces_flame(flame6_64):
    """Eq. 7 with FLAME's own w, P, E at the canonical vertices gives FLAME's posed mesh."""
    p = random_params(np.random.default_rng(1), 2)
    cano = flame6_64.canonical(p.betas)["vertices"]  # (B, V, 3) jaw 0.2, expression 0
    deformer = ForwardDeformer(DeformerConfig(), _VertexOracle(flame6_64, cano), _Identity())
    B, V = cano.shape[:2]
    bidx = torch.arange(B).repeat_interleave(V)
    x_d = deformer.forward_skin(cano.reshape(-1, 3), flame6_64.skin_cond(p), bidx).reshape(B, V, 3)
    torch.testing.assert_close(x_d, flame6_64.posed(p)["vertices"], rtol=0, atol=TOL.f64)


def _analytic_deformer(flame6, cvg_tol=1e-6, max_steps=50, train_jacobian="autograd"):
    centres = flame6.canonical(torch.zeros(1, 100, dtype=torch.float64), zero_shape=True)["joints"][0]
    cfg = DeformerConfig(
        cvg_tol=cvg_tol, max_steps=max_steps, train_jacobian=train_jacobian, eval_jacobian=train_jacobian
    )
    return ForwardDeformer(cfg, AnalyticSkinning(centres), AnalyticShapeRemoval())


def _head_logits(x):
    """Analytic canonical occupancy: an ellipsoid around the FLAME6 head (positive inside)."""
    return 1.0 - ((x / torch.tensor([0.55, 0.95, 0.7], dtype=x.dtype)) ** 2).sum(-1)


def test_broyden_inverse_recovers_canonical_points(flame6_64):
    rng = np.random.default_rng(2)
    B, N = 3, 1500
    p = random_params(rng, B)
    deformer = _analytic_deformer(flame6_64).eval()
    cond = flame6_64.skin_cond(p)
    x_true = torch.as_tensor(rng.uniform(-1, 1, (B, N, 3)) * np.array([0.5, 0.9, 0.6]))
    bidx = torch.arange(B).repeat_interleave(N)
    with torch.no_grad():
        x_d = deformer.forward_skin(x_true.reshape(-1, 3), cond, bidx).reshape(B, N, 3)
        inv = deformer.inverse(x_d, cond)
    K = inv.valid.shape[-1]
    assert K == 5
    logits = _head_logits(deformer.shape_removal(inv.x_c, cond.betas[:, None, None]))
    idx, any_valid = select_candidates(logits, inv.valid)
    chosen = gather_candidates(inv.x_c, idx)
    err = (chosen - x_true).norm(dim=-1)
    frac = ((err < RECOVERY_ATOL) & any_valid).double().mean().item()
    print(f"recovered {frac:.5f} within {RECOVERY_ATOL}, max error {err.max().item():.2e}")
    assert frac >= 0.999, f"only {frac:.5f} of points recovered within {RECOVERY_ATOL}"
    # the posed points moved (this is not the identity map)
    assert (x_d - x_true).norm(dim=-1).median() > 0.05


def test_broyden_solves_a_simple_system():
    """x + 0.3 sin(x) = y, root finding from zero with the identity as initial inverse Jacobian."""
    g = torch.Generator().manual_seed(0)
    x_true = torch.rand(500, 3, generator=g, dtype=torch.float64) * 2 - 1
    y = x_true + 0.3 * torch.sin(x_true)
    res = broyden(
        lambda x, ids: x + 0.3 * torch.sin(x) - y[ids],
        torch.zeros_like(y),
        torch.eye(3, dtype=torch.float64).expand(500, 3, 3),
        max_steps=40,
        cvg_tol=1e-10,
        dvg_tol=10.0,
    )
    assert bool(res.converged.all())
    torch.testing.assert_close(res.x, x_true, rtol=0, atol=1e-9)


def _small_nets(seed=0):
    torch.manual_seed(seed)
    c = SkinningNet(SkinningConfig(width=16, depth=3, blend_head_layer=2, zero_init_skinning=False))
    d = ShapeRemovalNet(ShapeRemovalConfig(width=16, depth=2, zero_init=False))
    with torch.no_grad():
        c.blend_head.weight.normal_(0, 1e-3)
        d.mlp.layers[-1].parametrizations.weight.original0.mul_(0.05)  # small displacement
    return c.double(), d.double()


def test_implicit_gradient_matches_finite_differences(flame6_64):
    """d(sum c . x_c)/d theta from the implicit correction equals central differences."""
    rng = np.random.default_rng(4)
    p = random_params(rng, 1)
    C, D = _small_nets()
    deformer = ForwardDeformer(DeformerConfig(cvg_tol=1e-12, max_steps=100), C, D).train()
    cond = flame6_64.skin_cond(p)
    x_d = torch.as_tensor(rng.uniform(-1, 1, (1, 40, 3)) * np.array([0.4, 0.7, 0.5])).requires_grad_(True)
    weights = torch.as_tensor(rng.normal(size=(1, 40, 5, 3)))

    def objective():
        inv = deformer.inverse(x_d, cond)
        return (weights * inv.x_c * inv.valid[..., None]).sum(), inv.valid

    loss, valid0 = objective()
    assert valid0.float().mean() > 0.9
    params = {
        "C.layer0.v": C.mlp.layers[0].parametrizations.weight.original1,
        "C.head": C.blend_head.weight,
        "D.layer0.v": D.mlp.layers[0].parametrizations.weight.original1,
        "D.bias": D.mlp.layers[-1].bias,
    }
    grads = torch.autograd.grad(loss, [*params.values(), x_d])
    h = 1e-6
    for (name, prm), grad in zip(params.items(), grads):
        for flat in rng.choice(prm.numel(), size=3, replace=False):
            with torch.no_grad():
                prm.view(-1)[flat] += h
                lp, vp = objective()
                prm.view(-1)[flat] -= 2 * h
                lm, vm = objective()
                prm.view(-1)[flat] += h
            assert torch.equal(vp, valid0) and torch.equal(vm, valid0)
            fd = (lp - lm).item() / (2 * h)
            np.testing.assert_allclose(
                grad.view(-1)[flat].item(), fd, rtol=0, atol=1e-5 + 1e-4 * abs(fd), err_msg=name
            )
    # gradient w.r.t. the posed points: J^-1
    gx = grads[-1]
    for n, d in [(0, 0), (7, 2), (23, 1)]:
        with torch.no_grad():
            x_d[0, n, d] += h
            lp, _ = objective()
            x_d[0, n, d] -= 2 * h
            lm, _ = objective()
            x_d[0, n, d] += h
        np.testing.assert_allclose(gx[0, n, d].item(), (lp - lm).item() / (2 * h), rtol=0, atol=1e-5)


def test_implicit_correction_keeps_the_root_value(flame6_64):
    p = random_params(np.random.default_rng(5), 2)
    C, D = _small_nets(1)
    deformer = ForwardDeformer(DeformerConfig(), C, D).train()
    cond = flame6_64.skin_cond(p)
    x_d = torch.as_tensor(np.random.default_rng(6).uniform(-0.5, 0.5, (2, 30, 3)))
    inv = deformer.inverse(x_d, cond)
    with torch.no_grad():
        plain = deformer.inverse(x_d, cond)
    assert inv.x_c.requires_grad and not plain.x_c.requires_grad
    ok = inv.valid & plain.valid
    err = (inv.x_c.detach() - plain.x_c)[ok].norm(dim=-1)
    assert err.max() < 10 * DeformerConfig().cvg_tol  # one Newton refinement of a converged root


def test_normals_are_skinned_by_the_inverse_transpose(flame6_64):
    """Posed normals stay perpendicular to posed tangents (M t) and are unit length."""
    rng = np.random.default_rng(7)
    p = random_params(rng, 2)
    deformer = _analytic_deformer(flame6_64)
    cond = flame6_64.skin_cond(p)
    M = 200
    x = torch.as_tensor(rng.uniform(-0.5, 0.5, (M, 3)))
    n = torch.nn.functional.normalize(torch.as_tensor(rng.normal(size=(M, 3))), dim=-1)
    t = torch.linalg.cross(n, torch.as_tensor(rng.normal(size=(M, 3))))  # tangents, perpendicular to n
    bidx = torch.as_tensor(rng.integers(0, 2, M))
    n_d = deformer.skin_normals(n, x, cond, bidx)
    _, w, _, _ = deformer.query(x, cond.betas[bidx])
    from headprep.model.deformer import blend

    Rt, Rc = blend(w, cond.A, bidx)[:, :, :3], blend(w, cond.A_cano, bidx)[:, :, :3]
    t_d = torch.einsum("mab,mb->ma", Rt @ torch.linalg.inv(Rc), t)
    np.testing.assert_allclose((n_d * t_d).sum(-1).numpy(), 0.0, rtol=0, atol=TOL.f64)
    np.testing.assert_allclose(n_d.norm(dim=-1).numpy(), 1.0, rtol=0, atol=TOL.f64)
    # the normal did rotate (not the identity)
    assert (n_d - n).norm(dim=-1).max() > 0.05
