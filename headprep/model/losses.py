"""Stage-1 losses (reference/ganhead.md §2.8, paper §3.4), and the table of objective switches.

Total = l_occ BCE + l_flame L_lbs + l_disp L_deshape + n_reg l_reg mean(z^2) [+ first epochs:
l_bone_occ bone BCE + l_bone_w joint-weight MSE]. Stage 2 is :mod:`headprep.model.losses_fine`.

This module holds the loss terms as functions of tensors (no model, no config);
:meth:`headprep.model.ganhead.GANHead.get_loss_dict` combines them.

Objectives
----------
Each stage has an ``objective``: ``train.objective`` (stage 1) and ``stage2.objective``
(stage 2), ``"paper"`` (the default everywhere) or ``"reference-code"`` (the authors' code,
``wsj-sjtu/GANHead`` 76c98ce). Each difference between the two is one named switch; a
switch left unset takes its stage's objective's value, one set in the TOML or with
``--set`` wins. ``pipelines/train_reference_code.toml`` sets every switch to the code's
value. "paper" is the paper where it says something and headprep's reading where it does
not; the one place where the default departs from the paper is ``model.texture.global_orient``.

| switch | paper (§3.4) | authors' code | default (`paper`) | why the default |
| --- | --- | --- | --- | --- |
| `train.shape_reg_count` | L_reg = ‖z_shape‖², once | `2`: reg_shape + reg_lbs, both mean(z_shape²) x 1e-3 (cond['lbs'] is z_shape): 2e-3 in effect | `1` | the second copy regularises gDNA's LBS latent, which GANHead does not use |
| `train.occ_average` | BCE over the sampled points; no rule for points without a root | `all_points`: mean over all 2250 points; a point without a root has the logit -1000 (BCE 1000 inside, 0 outside) | `rooted_per_scan` | the -1000 is a constant: no gradient, a logged loss dominated by it, and the rooted points' gradient divided by every point's count |
| `train.flame_nn_points` | FLAME bases at the nearest neighbours of the query points x_c on the fitted FLAME surface | `neutral`: nearest vertex of the shape-neutral x_n = D(x_c) on the canonical mesh *with* the scan's betas | `canonical` | x_c and the shaped mesh are in one space (the code mixes spaces, ganhead.md §2.13) |
| `train.flame_grad` | "weak supervision" of C's W, P, E | `deformer`: C at the non-detached x_n: gradients into C, D and the roots | `skinning` | L_lbs supervises C's bases; through x_n it would also move D and the roots toward FLAME's vertices |
| `train.flame_average` | ‖·‖², normalisation not stated | `near_pooled`: sum over the near points (d² < 0.1, root or not) of the batch / their count | `rooted_per_scan` | a point without a root has no x_c; per-scan means make DDP ranks average to the whole batch's value |
| `train.bone_occ_points` | first-epoch losses in Sup. Mat. | `through_shape_removal`: zero-identity skeleton points sent through D with the scan's betas, then G | `neutral` | the skeleton is already shape-neutral; D would remove the identity twice |
| `train.joint_weight_points` | Sup. Mat. | `child_joints`: own one-hot at the 5 joints, parent one-hot at the 4 child joints again | `midpoints` | two targets at one point cannot both be met (the MSE pulls to 0.5 / 0.5) |
| `stage2.image_average` | ‖I_r - I_gt‖², ‖N_r - N_gt‖² | `whole_image`: MSE over the whole 3 x S x S image, unsupervised pixels 0 (2.5-3x less weight) | `supervised_pixels` | the weight of the image terms should not depend on how much of the image the head covers |
| `stage2.surface_average` | λ‖c - c_gt‖², λ(1 - n_gtᵀn) over the query points | `all_points`: mean over all 2000 samples, roots converged or not | `rooted` | a sample without a root has no canonical point; N and T are read at an arbitrary iterate |
| `stage2.surface_color_norm` | c_gt: the scan's colour | `minmax_per_scan`: 3D colours min-max normalised per scan over all channels; images raw | `none` | one surface colour would get two targets (raw in 2D, stretched in 3D) |
| `model.texture.global_orient` | T(x_c, z_color, f, θ ∈ R¹⁵, ψ): θ holds the global rotation | `true`: thetas = pose 15 + expression 50 | `false` (zeroed) | departs from the paper: the training views turn the head, so with it T learns colours that depend on where the head faces |

Not switched (same under both objectives): the 2D mask (the code's per-element "real == 1"
test also drops pure-white texels, and counts the pixels the scan covers but the model's
mesh misses with the constant prediction 1; here a pixel is supervised where both hit it),
the precomputed FLAME targets (``train.flame_targets``, a headprep option), the epoch
counts and the batch sizes (``max_epochs``, ``batch_size``: settings, not objective).

Under ``"paper"``, in detail:

- the code regulariser is counted once;
- the live FLAME targets are the nearest vertex of the canonical FLAME mesh *with the scan's
  identity* to the chosen canonical point x_c (both in the same, shaped space), while C is
  queried at the shape-neutral x_n = D(x_c) (the reference compares shape-neutral points
  with a shaped mesh). The FLAME loss trains C only (its input is detached);
- bone points live in the shape-neutral skeleton (zero-identity canonical joints) and go to
  G without D; joint-weight targets are one-hot of the joint's own bone at each joint and of
  the parent at each bone midpoint (no two targets at one position);
- occupancy BCE is averaged over points with at least one converged candidate (a point
  without a root is outside; inside points without one carry no gradient);
- the masked means (occupancy, FLAME) are per scan, then averaged over the scans, so the
  loss of a batch split over data-parallel ranks averages to the loss of the whole batch.
"""  # noqa: E501

import torch
from torch import Tensor


def nearest_vertex(points: Tensor, verts: Tensor, chunk: int = 2048) -> tuple[Tensor, Tensor]:
    """Nearest vertex per point: (B, N, 3), (B, V, 3) -> index (B, N), squared distance (B, N).

    Brute force, one scan and ``chunk`` points at a time (a ``chunk x V`` distance block).
    """
    B, N = points.shape[:2]
    idx = torch.zeros(B, N, dtype=torch.long, device=points.device)
    d2 = torch.zeros(B, N, dtype=points.dtype, device=points.device)
    for b in range(B):
        for s in range(0, N, chunk):
            d = torch.cdist(points[b, s : s + chunk], verts[b], compute_mode="donot_use_mm_for_euclid_dist")
            v, i = d.min(dim=1)
            idx[b, s : s + chunk] = i
            d2[b, s : s + chunk] = v.square()
    return idx, d2


def flame_basis_loss(
    pred: tuple[Tensor, Tensor, Tensor],
    target: tuple[Tensor, Tensor, Tensor],
    mask: Tensor,
    weights: tuple[float, float, float],
    pooled: bool = False,
) -> Tensor:
    """a_w|w - w*|^2 + a_p|P - P*|^2 + a_e|E - E*|^2 (``weights`` = (a_w, a_p, a_e)) averaged over
    each scan's masked points, then over the scans (a mean of per-scan means: data-parallel
    ranks average to the same value); ``pooled``: over the masked points of the whole batch
    (the reference code)."""
    m = mask.to(pred[0].dtype)
    terms = [(p - t).square().flatten(2).sum(-1) for p, t in zip(pred, target)]  # each (B, N)
    if pooled:
        return sum(a * (t * m).sum() for a, t in zip(weights, terms)) / m.sum().clamp_min(1.0)
    n = m.sum(-1).clamp_min(1.0)  # (B,)
    return (sum(a * (t * m).sum(-1) for a, t in zip(weights, terms)) / n).mean()


def bone_points(
    joints: Tensor, parents: Tensor, n: int, jitter: float, gen: torch.Generator | list[torch.Generator]
) -> Tensor:
    """Points along every bone (parent -> child): (B, J, 3) -> (B, (J-1) n, 3).

    Positions ``t = linspace(0, 1, n) + N(0, jitter)`` clamped to [0, 1] along each bone;
    ``gen`` is one generator for the batch or one per scan.
    """
    B, J = joints.shape[:2]
    t = torch.linspace(0, 1, n, dtype=joints.dtype)[None, None].expand(B, J - 1, n)
    if isinstance(gen, torch.Generator):
        noise = torch.randn(B, J - 1, n, generator=gen, dtype=joints.dtype)
    else:
        noise = torch.stack([torch.randn(J - 1, n, generator=g, dtype=joints.dtype) for g in gen])
    t = (t + jitter * noise).clamp(0, 1).to(joints.device)
    child = joints[:, 1:]  # (B, J-1, 3)
    parent = joints[:, parents[1:]]
    pts = parent[:, :, None] + t[..., None] * (child - parent)[:, :, None]
    return pts.reshape(B, -1, 3)


def joint_weight_targets(
    joints: Tensor, parents: Tensor, parent_at: str = "midpoints"
) -> tuple[Tensor, Tensor]:
    """Joints (own one-hot) and, per bone, a point with the parent's one-hot: (B, J, 3) ->
    points (B, 2J-1, 3), targets (B, 2J-1, J). ``parent_at``: ``"midpoints"`` of the bones, or
    ``"child_joints"`` (the reference code: the child joint again, with a second target)."""
    B, J = joints.shape[:2]
    eye = torch.eye(J, dtype=joints.dtype, device=joints.device)
    if parent_at == "child_joints":
        extra = joints[:, 1:]
    else:
        extra = 0.5 * (joints[:, 1:] + joints[:, parents[1:]])
    pts = torch.cat([joints, extra], dim=1)
    tgt = torch.cat([eye, eye[parents[1:]]], dim=0)[None].expand(B, -1, -1)
    return pts, tgt


def per_scan_mean(values: Tensor, weight: Tensor) -> Tensor:
    """(B, M) values -> (B,) weighted means of each scan's row (0 where a row has no weight)."""
    return (values * weight).sum(-1) / weight.sum(-1).clamp_min(1.0)


def binary_iou(pred_in: Tensor, gt_in: Tensor) -> Tensor:
    """|pred & gt| / |pred | gt| of two boolean masks (0 when both are empty)."""
    return (pred_in & gt_in).sum() / (pred_in | gt_in).sum().clamp_min(1)
