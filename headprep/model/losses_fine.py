"""Stage-2 losses (paper §3.4 eq. 9-11, reference/ganhead.md §2.10), with the quirks fixed.

Total = l_rgb_2d L_rgb + l_normal_2d L_nmap + l_color_3d L_col + l_normal_3d L_cos
+ l_reg_detail mean(z_detail^2) + l_reg_color mean(z_color^2):

- **image terms** on one training view per scan: the precomputed canonical point of each
  pixel (no root finding) gives N's normal, skinned to the view's pose, and T's colour
  for the view's pose; MSE against the view's normal map (decoded to vectors, 2 v - 1)
  and RGB (in [-1, 1]), averaged over the supervised pixels and the 3 channels. A pixel
  is supervised where both the scan and the model's mesh hit it (the reference masks
  with a per-element "== 1" test, which also drops pure-white texels, and averages over
  the whole image);
- **surface terms** on posed surface samples found in canonical space by the frozen
  deformer: ``1 - cos(n, n*)`` and ``sum_c (c - c*)^2`` (colours in [-1, 1] for both the
  images and the points; the reference min-max normalises the 3D colours per scan),
  averaged over the samples whose root converged;
- the stage-1 networks are frozen: their outputs carry no gradient, only N, T and the two
  code tables train.

``stage2.objective = "reference-code"`` switches to the authors' code's averages and colour
targets (``image_average``, ``surface_average``, ``surface_color_norm``, and T's global
rotation): the table of every switch is in :mod:`headprep.model.losses`.
"""

import torch
from torch import Tensor

from headprep.model.ganhead import OutputKey
from headprep.model.ganhead_full import GANHeadFull, Stage2Batch, with_orient
from headprep.model.objective import Stage2Switches
from headprep.train.stage2_config import Stage2Config


def _masked_mean(values: Tensor, weight: Tensor) -> Tensor:
    """sum(values * weight) / sum(weight) over matching leading shapes (0 when no weight)."""
    return (values * weight).sum() / weight.sum().clamp_min(1.0)


def _per_scan_mean(values: Tensor, weight: Tensor) -> Tensor:
    """(B, M) values -> (B,) weighted means of each scan's row (0 where a row has no weight)."""
    return (values * weight).sum(-1) / weight.sum(-1).clamp_min(1.0)


def _required(t: Tensor | None, what: str) -> Tensor:
    if t is None:
        raise ValueError(f"the stage-2 batch has no {what} (needed by the reference-code objective)")
    return t


def stage2_loss_dict(
    model: GANHeadFull, batch: Stage2Batch, cfg: Stage2Config, switches: Stage2Switches | None = None
) -> dict[str, Tensor]:
    """All stage-2 terms of one batch (see the module docstring); ``"loss"`` is the weighted total.

    ``switches``: the objective's switches (default ``cfg.switches(model.cfg.texture.global_orient)``;
    T's global rotation itself is the model's ``cfg.texture.global_orient``).
    """
    sw = switches or cfg.switches(model.cfg.texture.global_orient)
    coarse = model.coarse
    f6 = coarse.flame6
    betas = batch.flame.betas.to(f6.dtype)
    z_d, z_c = model.z_detail(batch.index), model.z_color(batch.index)
    # 1. surface samples: frozen root finding in the scans' poses
    cond = f6.skin_cond(batch.flame)
    with torch.no_grad():
        vol = coarse.volume(batch.index)
        out = coarse.get_outputs(batch.surf_points, cond, vol)
    valid = out[OutputKey.VALID].to(batch.surf_points.dtype)
    w_surf = valid if sw.surface_average == "rooted" else torch.ones_like(valid)
    x_c = out[OutputKey.CANONICAL].detach()
    fields = model.canonical_fields(x_c, betas, vol, z_d, z_c, model.thetas(batch.flame))
    n_posed = model.posed_normals(fields["normal"], x_c, cond)
    cos = (n_posed * batch.surf_normals).sum(-1)
    l_normal_3d = _masked_mean(1.0 - cos, w_surf)
    colors = batch.surf_colors  # [0, 1]
    if sw.surface_color_norm == "minmax_per_scan":  # the reference's per-scan stretch to [0, 1]
        lo, hi = _required(batch.surf_color_range, "surf_color_range").unbind(-1)
        colors = (colors - lo[:, None, None]) / (hi - lo).clamp_min(1e-8)[:, None, None]
    l_color_3d = _masked_mean((fields["color"] - (2.0 * colors - 1.0)).square().sum(-1), w_surf)
    # 2. the step's view: precomputed canonical points, skinned to the view's pose
    view = with_orient(batch.flame, batch.view_orient)
    cond_img = f6.skin_cond(view)
    px = batch.pix_canonical
    img = model.canonical_fields(px, betas, vol, z_d, z_c, model.thetas(view))
    n_img = model.posed_normals(img["normal"], px, cond_img)
    w = batch.pix_weight
    err_normal = (n_img - batch.pix_normal).square().mean(-1)
    err_rgb = (img["color"] - (2.0 * batch.pix_rgb - 1.0)).square().mean(-1)
    if sw.image_average == "whole_image":  # per scan: sum over the supervised pixels / S^2
        cover = _required(batch.pix_coverage, "pix_coverage")
        l_normal_2d = (cover * _per_scan_mean(err_normal, w)).mean()
        l_rgb_2d = (cover * _per_scan_mean(err_rgb, w)).mean()
    else:
        l_normal_2d = _masked_mean(err_normal, w)
        l_rgb_2d = _masked_mean(err_rgb, w)
    # 3. code regularisers
    l_reg_detail = z_d.square().mean()
    l_reg_color = z_c.square().mean()
    total = (
        cfg.lambda_rgb_2d * l_rgb_2d
        + cfg.lambda_normal_2d * l_normal_2d
        + cfg.lambda_color_3d * l_color_3d
        + cfg.lambda_normal_3d * l_normal_3d
        + cfg.lambda_reg_detail * l_reg_detail
        + cfg.lambda_reg_color * l_reg_color
    )
    with torch.no_grad():
        metrics = {
            "cos_3d": _masked_mean(cos, valid),
            "frac_root": valid.mean(),
            "frac_pixels": w.mean(),
        }
    terms = {
        "rgb_2d": l_rgb_2d,
        "normal_2d": l_normal_2d,
        "color_3d": l_color_3d,
        "normal_3d": l_normal_3d,
        "reg_detail": l_reg_detail,
        "reg_color": l_reg_color,
    }
    return {"loss": total, **terms, **metrics}
