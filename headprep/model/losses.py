"""Stage-1 losses (reference/ganhead.md §2.8, paper §3.4), with the reference quirks fixed.

Total = l_occ BCE + l_flame L_lbs + l_disp L_deshape + l_reg mean(z^2) [+ first epochs:
l_bone_occ bone BCE + l_bone_w joint-weight MSE]. Deliberate differences from the reference
code (its §2.13 quirks):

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
"""

import torch
import torch.nn.functional as F
from torch import Tensor

from headprep.model.config import TrainConfig
from headprep.model.ganhead import GANHead, OutputKey, Stage1Batch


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


def flame_targets_vertex(model: GANHead, idx: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Per-vertex FLAME6 attributes at vertex ids (B, N): w (B,N,J), P (B,N,P,3), E (B,N,3,E)."""
    f = model.flame6
    return f.weights[idx], f.posedirs_v[idx], f.exprdirs_v[idx]


def flame_targets_bary(model: GANHead, face: Tensor, bary: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Barycentric FLAME6 attributes on faces (B, N) with weights (B, N, 3)."""
    f = model.flame6
    tri = f.faces[face]  # (B, N, 3)
    w = torch.einsum("bnc,bncj->bnj", bary, f.weights[tri])
    P = torch.einsum("bnc,bnckd->bnkd", bary, f.posedirs_v[tri])
    E = torch.einsum("bnc,bncde->bnde", bary, f.exprdirs_v[tri])
    return w, P, E


def flame_basis_loss(
    pred: tuple[Tensor, Tensor, Tensor], target: tuple[Tensor, Tensor, Tensor], mask: Tensor, cfg: TrainConfig
) -> Tensor:
    """a_w|w - w*|^2 + a_p|P - P*|^2 + a_e|E - E*|^2 averaged over each scan's masked points,
    then over the scans (a mean of per-scan means: data-parallel ranks average to the same value)."""
    m = mask.to(pred[0].dtype)
    n = m.sum(-1).clamp_min(1.0)  # (B,)
    terms = [(p - t).square().flatten(2).sum(-1) for p, t in zip(pred, target)]  # each (B, N)
    weights = (cfg.flame_weight_w, cfg.flame_weight_pose, cfg.flame_weight_expr)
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


def joint_weight_targets(joints: Tensor, parents: Tensor) -> tuple[Tensor, Tensor]:
    """Joints (own one-hot) and bone midpoints (parent one-hot): (B, J, 3) -> points (B, 2J-1, 3), targets."""
    B, J = joints.shape[:2]
    eye = torch.eye(J, dtype=joints.dtype, device=joints.device)
    mid = 0.5 * (joints[:, 1:] + joints[:, parents[1:]])
    pts = torch.cat([joints, mid], dim=1)
    tgt = torch.cat([eye, eye[parents[1:]]], dim=0)[None].expand(B, -1, -1)
    return pts, tgt


def stage1_loss_dict(
    model: GANHead, batch: Stage1Batch, cfg: TrainConfig, *, pretrain: bool, precomputed_targets: bool
) -> dict[str, Tensor]:
    """All stage-1 terms of one batch (see the module docstring); ``"loss"`` is the weighted total."""
    f6, deformer = model.flame6, model.deformer
    cond = f6.skin_cond(batch.flame)
    betas = cond.betas
    shaped = f6.canonical(betas)  # canonical FLAME6 mesh with the scans' identities
    neutral = f6.canonical(betas, zero_shape=True)
    vol = model.volume(batch.index)
    out = model.get_outputs(batch.points, cond, vol)
    valid = out[OutputKey.VALID]
    logits = out[OutputKey.LOGITS]
    # 1. occupancy BCE in posed space over points with a root
    bce = F.binary_cross_entropy_with_logits(logits, batch.labels, reduction="none")
    vf = valid.to(bce.dtype)
    l_occ = ((bce * vf).sum(-1) / vf.sum(-1).clamp_min(1.0)).mean()  # per-scan means, then their mean
    # 2. FLAME skinning / blend-basis loss (trains C; its inputs are detached)
    x_c = out[OutputKey.CANONICAL].detach()
    if precomputed_targets:
        if batch.nn_face is None or batch.nn_bary is None or batch.nn_dist is None:
            raise ValueError("precomputed FLAME targets requested but the batch has none")
        target = flame_targets_bary(model, batch.nn_face, batch.nn_bary)
        near = batch.nn_dist.square() < cfg.flame_max_sq_dist
    else:
        idx, d2 = nearest_vertex(x_c, shaped["vertices"])
        target = flame_targets_vertex(model, idx)
        near = d2 < cfg.flame_max_sq_dist
    pred = deformer.skinning(out[OutputKey.NEUTRAL].detach())
    l_flame = flame_basis_loss(pred, target, near & valid, cfg)
    # 3. shape removal on the canonical FLAME vertices: D(M(beta, theta0), beta) ~ M(0, theta0)
    l_disp = F.mse_loss(deformer.shape_removal(shaped["vertices"], betas[:, None]), neutral["vertices"])
    # 4. code regulariser (once)
    z = model.z_shape(batch.index)
    l_reg = z.square().mean()
    total = (
        cfg.lambda_occ * l_occ
        + cfg.lambda_flame * l_flame
        + cfg.lambda_disp * l_disp
        + cfg.lambda_reg * l_reg
    )
    terms = {"occ": l_occ, "flame": l_flame, "disp": l_disp, "reg": l_reg}
    # 5. first-epoch bone losses on the shape-neutral skeleton
    if pretrain:
        if batch.item_seeds:
            gen = [torch.Generator().manual_seed(int(s)) for s in batch.item_seeds]
        else:
            gen = torch.Generator().manual_seed(int(batch.seed))
        parents = f6.layer.parents
        joints0 = neutral["joints"]  # canonical: zero translation
        pts = bone_points(joints0, parents, cfg.bone_points, cfg.bone_jitter, gen)
        bone_logits, _ = model.neutral_logits(pts, vol)
        l_bone_occ = F.binary_cross_entropy_with_logits(bone_logits, torch.ones_like(bone_logits))
        jpts, jtgt = joint_weight_targets(joints0, parents)
        l_bone_w = F.mse_loss(deformer.skinning(jpts)[0], jtgt)
        total = total + cfg.lambda_bone_occ * l_bone_occ + cfg.lambda_bone_w * l_bone_w
        terms |= {"bone_occ": l_bone_occ, "bone_w": l_bone_w}
    with torch.no_grad():
        pred_in, gt_in = logits > 0, batch.labels > 0.5
        inter = (pred_in & gt_in).sum()
        union = (pred_in | gt_in).sum().clamp_min(1)
        metrics = {"iou": inter / union, "frac_root": vf.mean(), "frac_flame": (near & valid).float().mean()}
    return {"loss": total, **terms, **{k: v.detach() for k, v in metrics.items()}}
