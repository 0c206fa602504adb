"""GANHead stage-1 model: wiring of the shape codes, occupancy field, deformer and FLAME6.

``GANHead.forward(batch, ...)`` computes the stage-1 loss dictionary so that one call is a
whole training step's compute (what DistributedDataParallel needs); ``get_outputs`` is the
posed-space occupancy query used by training, evaluation and inference.

Shape legend: B scans, N posed points per scan, K candidates per point, V FLAME vertices.
"""

import contextlib
from dataclasses import dataclass
from enum import StrEnum

import torch
from torch import Tensor, nn

from headprep.flame.model import FlameModel, FlameParams
from headprep.model.config import ModelConfig, TrainConfig
from headprep.model.deformer import ForwardDeformer
from headprep.model.fields.occupancy import OccupancyField
from headprep.model.flame6 import Flame6, SkinCond, params_to

NO_ROOT_LOGIT = -1000.0  # logit of a posed point none of whose candidates converged (outside)


class OutputKey(StrEnum):
    """Keys of :meth:`GANHead.get_outputs`."""

    LOGITS = "logits"  # (B, N) occupancy logit of the chosen candidate (NO_ROOT_LOGIT if none)
    CANONICAL = "canonical"  # (B, N, 3) chosen canonical point x_c (implicit gradients)
    NEUTRAL = "neutral"  # (B, N, 3) its shape-neutral point x_n = D(x_c, betas)
    VALID = "valid"  # (B, N) bool: at least one candidate converged
    CANDIDATE_LOGITS = "candidate_logits"  # (B, N, K)
    CANDIDATE_VALID = "candidate_valid"  # (B, N, K)


@dataclass
class Stage1Batch:
    """One step's data (training frame; FLAME parameters in FLAME-frame values).

    Attributes:
        index: (B,) long rows of the shape-code table.
        points: (B, N, 3) posed occupancy points.
        labels: (B, N) float, 1 inside, 0 outside.
        flame: batched FLAME parameters of the scans.
        seed: seed of this step's loss-side randomness (bone-point jitter) when ``item_seeds`` is empty.
        item_seeds: one seed per scan (bone-point jitter drawn per scan, so a batch split over
            data-parallel ranks draws what the whole batch draws), or ().
        nn_face: (B, N) long face of the fitted FLAME surface nearest each point, or None.
        nn_bary: (B, N, 3) barycentrics of that nearest point, or None.
        nn_dist: (B, N) its distance (training-frame units), or None.
    """

    index: Tensor
    points: Tensor
    labels: Tensor
    flame: FlameParams
    seed: int = 0
    item_seeds: tuple[int, ...] = ()
    nn_face: Tensor | None = None
    nn_bary: Tensor | None = None
    nn_dist: Tensor | None = None

    def to(self, device: torch.device | str, dtype: torch.dtype = torch.float32) -> "Stage1Batch":
        opt = lambda t, dt=None: None if t is None else t.to(device=device, dtype=dt)  # noqa: E731
        return Stage1Batch(
            index=self.index.to(device),
            points=opt(self.points, dtype),
            labels=opt(self.labels, dtype),
            flame=params_to(self.flame, device, dtype),
            seed=self.seed,
            item_seeds=self.item_seeds,
            nn_face=opt(self.nn_face),
            nn_bary=opt(self.nn_bary, dtype),
            nn_dist=opt(self.nn_dist, dtype),
        )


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
        train_cfg: loss weights for :meth:`forward` (default: the reference values).
    """

    def __init__(
        self, cfg: ModelConfig, flame: FlameModel, n_scans: int, train_cfg: TrainConfig | None = None
    ):
        super().__init__()
        self.cfg = cfg
        self.train_cfg = train_cfg or TrainConfig()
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
        on = self.train_cfg.precision == "bf16" and device.type == "cuda"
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
        """Stage-1 losses of one batch: ``{"loss": total, <term>: value, <metric>: value}``."""
        from headprep.model.losses import stage1_loss_dict

        return stage1_loss_dict(
            self, batch, self.train_cfg, pretrain=pretrain, precomputed_targets=precomputed_targets
        )


def count_parameters(module: nn.Module) -> int:
    """Number of trainable scalars."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


__all__ = ["GANHead", "OutputKey", "Stage1Batch", "count_parameters", "select_candidates"]
