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

This module holds the terms' reductions as functions of tensors;
:meth:`headprep.model.ganhead_full.GANHeadFull.get_loss_dict` combines them.
"""

from torch import Tensor

from headprep.model.losses import per_scan_mean


def masked_mean(values: Tensor, weight: Tensor) -> Tensor:
    """sum(values * weight) / sum(weight) over matching leading shapes (0 when no weight)."""
    return (values * weight).sum() / weight.sum().clamp_min(1.0)


def required(t: Tensor | None, what: str) -> Tensor:
    """``t``, or a ValueError naming the batch field ``what`` when the batch lacks it."""
    if t is None:
        raise ValueError(f"the stage-2 batch has no {what} (needed by the reference-code objective)")
    return t


def minmax_colors(colors: Tensor, color_range: Tensor) -> Tensor:
    """(B, M, 3) colours stretched per scan by (B, 2) (min, max) to [0, 1] (the reference code's)."""
    lo, hi = color_range.unbind(-1)
    return (colors - lo[:, None, None]) / (hi - lo).clamp_min(1e-8)[:, None, None]


def image_term(err: Tensor, weight: Tensor, coverage: Tensor | None) -> Tensor:
    """An image MSE (B, Mp) per-pixel errors: over the supervised pixels of the batch, or with
    ``coverage`` (B,) (``whole_image``), per scan over the whole S x S image (unsupervised pixels 0)."""
    if coverage is None:
        return masked_mean(err, weight)
    return (coverage * per_scan_mean(err, weight)).mean()
