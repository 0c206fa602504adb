"""The analytic / forward-mode Jacobian of the FLAME vertices against autograd."""

import numpy as np
import torch

from headprep.fit.flame_jac import FlameJacobian
from headprep.tolerances import TOL


def _x(model: FlameJacobian, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = rng.normal(size=model.layout.size)
    L = model.layout
    for name in ("global_orient", "neck_pose", "jaw_pose", "leye_pose", "reye_pose"):
        x[L.slices[name]] *= 0.3
    x[L.slices["transl"]] *= 0.05
    x[L.slices["log_scale"]] = 0.1
    return x


def test_vertices_match_flame_layer(rand_flame):
    layer = rand_flame.layer()
    fj = FlameJacobian(layer)
    x = _x(fj, 0)
    with torch.no_grad():
        ref = layer(fj.layout.to_params(x))["vertices"][0].numpy()
    scale = np.exp(x[fj.layout.slices["log_scale"]][0])
    np.testing.assert_allclose(fj.vertices(x), scale * ref, rtol=0, atol=TOL.f64)


def test_jacobian_matches_autograd(rand_flame):
    layer = rand_flame.layer()
    fj = FlameJacobian(layer)
    L = fj.layout
    x = _x(fj, 1)

    def f(xt):
        from headprep.flame.model import FlameParams

        g = lambda n: xt[L.slices[n]][None]  # noqa: E731
        p = FlameParams(
            g("betas"),
            g("expression"),
            g("global_orient"),
            g("neck_pose"),
            g("jaw_pose"),
            g("leye_pose"),
            g("reye_pose"),
            g("transl"),
        )
        return torch.exp(xt[L.slices["log_scale"]]) * layer(p)["vertices"][0]

    ref = torch.autograd.functional.jacobian(f, torch.as_tensor(x)).numpy()  # (V, 3, P)
    active = np.arange(L.size)
    verts, jac = fj.vertices_and_jacobian(x, active)
    np.testing.assert_allclose(verts, f(torch.as_tensor(x)).detach().numpy(), rtol=0, atol=TOL.f64)
    # closed-form Rodrigues derivative vs autograd through smplx's 1e-8 angle epsilon
    np.testing.assert_allclose(jac, ref, rtol=0, atol=TOL.lbs64)
    sub = L.indices(("jaw_pose", "betas"))
    _, jac_sub = fj.vertices_and_jacobian(x, sub)
    np.testing.assert_allclose(jac_sub, ref[:, :, sub], rtol=0, atol=TOL.lbs64)
    # at zero pose (the solver's start) as well
    x0 = np.zeros(L.size)
    ref0 = torch.autograd.functional.jacobian(f, torch.as_tensor(x0)).numpy()
    np.testing.assert_allclose(fj.vertices_and_jacobian(x0, active)[1], ref0, rtol=0, atol=TOL.lbs64)
    # only some vertices' rows (what the solver asks for), in any active order, then the full
    # set again (the per-vertex bases are cached between calls with the same ids)
    vids = np.sort(np.random.default_rng(2).choice(len(verts), size=len(verts) // 3, replace=False))
    back = sub[::-1].copy()
    pts_v, jac_v = fj.vertices_and_jacobian(x, back, vids)
    np.testing.assert_allclose(pts_v, verts, rtol=0, atol=TOL.f64)
    np.testing.assert_allclose(jac_v, ref[vids][:, :, back], rtol=0, atol=TOL.lbs64)
    np.testing.assert_allclose(fj.vertices_and_jacobian(x, back, vids)[1], jac_v, rtol=0, atol=0)
    np.testing.assert_allclose(fj.vertices_and_jacobian(x, active)[1], jac, rtol=0, atol=0)
