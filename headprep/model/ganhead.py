"""GANHead stage-1 model: wiring of the shape codes, occupancy field, deformer and FLAME6.

The model owns its losses: :meth:`GANHead.get_loss_dict` combines the terms of
:mod:`headprep.model.losses` with the weights and switches it was built with, and
``GANHead.forward(batch, ...)`` returns that dict so that one call is a whole training step's
compute (what DistributedDataParallel needs); ``get_outputs`` is the posed-space occupancy
query used by training, evaluation and inference.

Shape legend: B scans, N posed points per scan, K candidates per point, V FLAME vertices.
"""

import contextlib
from enum import StrEnum

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from headprep.flame.model import FlameModel, FlameParams
from headprep.model.batch import Stage1Batch
from headprep.model.config import ModelConfig
from headprep.model.deformer import ForwardDeformer
from headprep.model.fields.occupancy import OccupancyField
from headprep.model.flame6 import Flame6, SkinCond, params_to
from headprep.model.loss_config import Stage1LossConfig
from headprep.model.losses import (
    binary_iou,
    bone_points,
    flame_basis_loss,
    joint_weight_targets,
    nearest_vertex,
    per_scan_mean,
)
from headprep.model.objective import Stage1Switches

NO_ROOT_LOGIT = -1000.0  # logit of a posed point none of whose candidates converged (outside)


class OutputKey(StrEnum):
    """Keys of :meth:`GANHead.get_outputs`."""

    LOGITS = "logits"  # (B, N) occupancy logit of the chosen candidate (NO_ROOT_LOGIT if none)
    CANONICAL = "canonical"  # (B, N, 3) chosen canonical point x_c (implicit gradients)
    NEUTRAL = "neutral"  # (B, N, 3) its shape-neutral point x_n = D(x_c, betas)
    VALID = "valid"  # (B, N) bool: at least one candidate converged
    CANDIDATE_LOGITS = "candidate_logits"  # (B, N, K)
    CANDIDATE_VALID = "candidate_valid"  # (B, N, K)


def select_candidates(logits: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
    """Max-logit candidate among the converged ones: (B, N, K) x2 -> index (B, N), any (B, N)."""
    masked = logits.masked_fill(~valid, NO_ROOT_LOGIT)
    return masked.argmax(dim=-1), valid.any(dim=-1)


def gather_candidates(x: Tensor, idx: Tensor) -> Tensor:
    """(B, N, K, ...) at index (B, N) -> (B, N, ...)."""
    shape = (*idx.shape, 1, *x.shape[3:])
    return torch.gather(x, 2, idx.reshape(*idx.shape, 1, *([1] * (x.dim() - 3))).expand(shape)).squeeze(2)


class GANHead(nn.Module):
    """Shape codes + occupancy field + deformer + FLAME6 (stage 1).

    Args:
        cfg: network sizes.
        flame: the FLAME-format model (FLAME frame); converted to FLAME6 buffers.
        n_scans: rows of the auto-decoder shape-code table (zero initialised).
        loss_cfg: loss weights, switches and precision of :meth:`get_loss_dict` (default: the
            reference values).
    """

    LOSS_KEYS = tuple("loss occ flame disp reg bone_occ bone_w iou frac_root frac_flame".split())
    """The keys :meth:`get_loss_dict` may return, in the metrics CSV's order."""

    def __init__(
        self, cfg: ModelConfig, flame: FlameModel, n_scans: int, loss_cfg: Stage1LossConfig | None = None
    ):
        super().__init__()
        self.cfg = cfg
        self.loss_cfg = loss_cfg or Stage1LossConfig()
        self.populate_modules(flame, n_scans)

    def populate_modules(self, flame: FlameModel, n_scans: int) -> None:
        cfg = self.cfg
        self.z_shape = nn.Embedding(n_scans, cfg.dim_shape)
        nn.init.zeros_(self.z_shape.weight)
        self.occupancy = OccupancyField(cfg)
        self.deformer = ForwardDeformer.from_config(cfg.deformer, cfg.skinning, cfg.shape_removal)
        self.flame6 = Flame6(
            flame,
            n_shape=cfg.shape_removal.n_betas,
            n_expr=cfg.skinning.n_expr,
            canonical_jaw=cfg.deformer.canonical_jaw,
        )

    def autocast(self, device: torch.device) -> contextlib.AbstractContextManager:
        """bf16 autocast for the generator and G when asked for and on CUDA; else a no-op."""
        on = self.loss_cfg.precision == "bf16" and device.type == "cuda"
        return torch.autocast("cuda", dtype=torch.bfloat16) if on else contextlib.nullcontext()

    def volume(self, index: Tensor) -> Tensor:
        """Feature volumes (B, n_f, D, H, W) of the scans ``index``."""
        with self.autocast(index.device):
            return self.occupancy.volume(self.z_shape(index))

    def neutral_logits(self, x_n: Tensor, volume: Tensor) -> tuple[Tensor, Tensor]:
        """G at shape-neutral points (B, P, 3): logits (B, P) (float32) and features."""
        with self.autocast(x_n.device):
            logits, feat = self.occupancy(x_n, volume)
        return logits.float(), feat

    def get_outputs(self, points: Tensor, cond: SkinCond, volume: Tensor) -> dict[OutputKey, Tensor]:
        """Posed-space occupancy of points (B, N, 3) (see :class:`OutputKey`)."""
        inv = self.deformer.inverse(points, cond)
        B, N, K = inv.valid.shape
        x_n = self.deformer.shape_removal(inv.x_c, cond.betas[:, None, None])
        cand, _ = self.neutral_logits(x_n.reshape(B, N * K, 3), volume)
        cand = cand.reshape(B, N, K)
        idx, any_valid = select_candidates(cand, inv.valid)
        logits = gather_candidates(cand, idx).masked_fill(~any_valid, NO_ROOT_LOGIT)
        return {
            OutputKey.LOGITS: logits,
            OutputKey.CANONICAL: gather_candidates(inv.x_c, idx),
            OutputKey.NEUTRAL: gather_candidates(x_n, idx),
            OutputKey.VALID: any_valid,
            OutputKey.CANDIDATE_LOGITS: cand,
            OutputKey.CANDIDATE_VALID: inv.valid,
        }

    @torch.no_grad()
    def posed_logits(self, points: Tensor, flame: FlameParams, index: Tensor, chunk: int = 4096) -> Tensor:
        """Evaluation helper: posed logits (B, N) in chunks of ``chunk`` points per scan, no grad.

        Inputs may live on any device; the result is on the model's device.
        """
        device = self.z_shape.weight.device
        points = points.to(device=device, dtype=self.flame6.dtype)
        cond = self.flame6.skin_cond(params_to(flame, device, self.flame6.dtype))
        vol = self.volume(index.to(device))
        parts = [
            self.get_outputs(points[:, s : s + chunk], cond, vol)[OutputKey.LOGITS]
            for s in range(0, points.shape[1], chunk)
        ]
        return torch.cat(parts, dim=1)

    def forward(self, batch: Stage1Batch, pretrain: bool = False, precomputed_targets: bool = False):
        """Stage-1 losses of one batch (:meth:`get_loss_dict`)."""
        return self.get_loss_dict(batch, pretrain=pretrain, precomputed_targets=precomputed_targets)

    def get_loss_dict(
        self,
        batch: Stage1Batch,
        *,
        pretrain: bool = False,
        precomputed_targets: bool = False,
        switches: Stage1Switches | None = None,
    ) -> dict[str, Tensor]:
        """All stage-1 terms of one batch (:mod:`headprep.model.losses`); ``"loss"`` is the weighted total.

        Args:
            batch: the step's scans.
            pretrain: add the first-epoch bone losses.
            precomputed_targets: FLAME targets from the batch's ``nn_*`` (else the live nearest vertex).
            switches: the objective's switches (default ``loss_cfg.switches()``).
        """
        cfg = self.loss_cfg
        sw = switches or cfg.switches()
        f6, deformer = self.flame6, self.deformer
        cond = f6.skin_cond(batch.flame)
        betas = cond.betas
        shaped = f6.canonical(betas)  # canonical FLAME6 mesh with the scans' identities
        neutral = f6.canonical(betas, zero_shape=True)
        vol = self.volume(batch.index)
        out = self.get_outputs(batch.points, cond, vol)
        valid = out[OutputKey.VALID]
        logits = out[OutputKey.LOGITS]
        # 1. occupancy BCE in posed space over points with a root (or over all: reference code)
        bce = F.binary_cross_entropy_with_logits(logits, batch.labels, reduction="none")
        vf = valid.to(bce.dtype)
        if sw.occ_average == "all_points":
            l_occ = bce.mean()
        else:
            l_occ = per_scan_mean(bce, vf).mean()  # per-scan means, then their mean
        # 2. FLAME skinning / blend-basis loss (trains C; its inputs are detached unless flame_grad)
        x_c = out[OutputKey.CANONICAL].detach()
        if precomputed_targets:
            if batch.nn_face is None or batch.nn_bary is None or batch.nn_dist is None:
                raise ValueError("precomputed FLAME targets requested but the batch has none")
            target = f6.surface_attributes(batch.nn_face, batch.nn_bary)
            near = batch.nn_dist.square() < cfg.flame_max_sq_dist
        else:
            query = x_c if sw.flame_nn_points == "canonical" else out[OutputKey.NEUTRAL].detach()
            idx, d2 = nearest_vertex(query, shaped["vertices"])
            target = f6.vertex_attributes(idx)
            near = d2 < cfg.flame_max_sq_dist
        x_n = out[OutputKey.NEUTRAL]
        pred = deformer.skinning(x_n.detach() if sw.flame_grad == "skinning" else x_n)
        if sw.flame_average == "near_pooled":
            l_flame = flame_basis_loss(pred, target, near, cfg.flame_weights(), pooled=True)
        else:
            l_flame = flame_basis_loss(pred, target, near & valid, cfg.flame_weights())
        # 3. shape removal on the canonical FLAME vertices: D(M(beta, theta0), beta) ~ M(0, theta0)
        l_disp = F.mse_loss(deformer.shape_removal(shaped["vertices"], betas[:, None]), neutral["vertices"])
        # 4. code regulariser (once; twice in the reference code)
        z = self.z_shape(batch.index)
        l_reg = z.square().mean()
        total = (
            cfg.lambda_occ * l_occ
            + cfg.lambda_flame * l_flame
            + cfg.lambda_disp * l_disp
            + cfg.lambda_reg * sw.shape_reg_count * l_reg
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
            if sw.bone_occ_points == "through_shape_removal":
                pts = deformer.shape_removal(pts, betas[:, None])
            bone_logits, _ = self.neutral_logits(pts, vol)
            l_bone_occ = F.binary_cross_entropy_with_logits(bone_logits, torch.ones_like(bone_logits))
            jpts, jtgt = joint_weight_targets(joints0, parents, sw.joint_weight_points)
            l_bone_w = F.mse_loss(deformer.skinning(jpts)[0], jtgt)
            total = total + cfg.lambda_bone_occ * l_bone_occ + cfg.lambda_bone_w * l_bone_w
            terms |= {"bone_occ": l_bone_occ, "bone_w": l_bone_w}
        with torch.no_grad():
            metrics = {
                "iou": binary_iou(logits > 0, batch.labels > 0.5),
                "frac_root": vf.mean(),
                "frac_flame": (near & valid).float().mean(),
            }
        return {"loss": total, **terms, **{k: v.detach() for k, v in metrics.items()}}


def count_parameters(module: nn.Module) -> int:
    """Number of trainable scalars."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


__all__ = ["GANHead", "OutputKey", "count_parameters", "select_candidates"]
