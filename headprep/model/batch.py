"""The two training batches, typed with array shapes and checked when built.

:class:`Stage1Batch` (stage 1: posed occupancy points) and :class:`Stage2Batch` (stage 2:
surface samples and one training view's pixels) are what the collate functions of
:mod:`headprep.train.dataset` / :mod:`headprep.train.stage2_data` build and what
:meth:`GANHead.get_loss_dict <headprep.model.ganhead.GANHead.get_loss_dict>` /
:meth:`GANHeadFull.get_loss_dict <headprep.model.ganhead_full.GANHeadFull.get_loss_dict>`
read. Both are jaxtyping dataclasses checked by beartype at construction: a field of the
wrong rank, dtype kind or size (B scans, N points, Ms surface samples, Mp pixels, consistent
over all fields of one batch) raises there, the first place shapes are checked, instead of
deep inside a loss. FLAME parameters keep their FLAME-frame values.
"""

from dataclasses import dataclass

import torch
from beartype import beartype
from jaxtyping import Float, Int, jaxtyped
from torch import Tensor

from headprep.flame.model import FlameParams
from headprep.model.flame6 import params_to


def _opt(t: Tensor | None, device, dtype: torch.dtype | None = None) -> Tensor | None:
    return None if t is None else t.to(device=device, dtype=dtype)


@jaxtyped(typechecker=beartype)
@dataclass
class Stage1Batch:
    """One stage-1 step's data (training frame; FLAME parameters in FLAME-frame values).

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

    index: Int[Tensor, " B"]
    points: Float[Tensor, "B N 3"]
    labels: Float[Tensor, "B N"]
    flame: FlameParams
    seed: int = 0
    item_seeds: tuple[int, ...] = ()
    nn_face: Int[Tensor, "B N"] | None = None
    nn_bary: Float[Tensor, "B N 3"] | None = None
    nn_dist: Float[Tensor, "B N"] | None = None

    def to(self, device: torch.device | str, dtype: torch.dtype = torch.float32) -> "Stage1Batch":
        return Stage1Batch(
            index=self.index.to(device),
            points=self.points.to(device=device, dtype=dtype),
            labels=self.labels.to(device=device, dtype=dtype),
            flame=params_to(self.flame, device, dtype),
            seed=self.seed,
            item_seeds=self.item_seeds,
            nn_face=_opt(self.nn_face, device),
            nn_bary=_opt(self.nn_bary, device, dtype),
            nn_dist=_opt(self.nn_dist, device, dtype),
        )


_STAGE2_FLOATS = (
    "surf_points",
    "surf_normals",
    "surf_colors",
    "view_orient",
    "pix_canonical",
    "pix_rgb",
    "pix_normal",
    "pix_weight",
)


@jaxtyped(typechecker=beartype)
@dataclass
class Stage2Batch:
    """One stage-2 step's data (training frame; FLAME parameters in FLAME-frame values).

    Attributes:
        index: (B,) long rows of the code tables.
        flame: the scans' FLAME parameters (the pose of the surface samples).
        surf_points: (B, Ms, 3) posed surface samples.
        surf_normals: (B, Ms, 3) their unit outward normals.
        surf_colors: (B, Ms, 3) their colours in [0, 1].
        view_orient: (B, 3) global orientation (axis-angle) of each scan's view of this step.
        pix_canonical: (B, Mp, 3) precomputed canonical points of the view's pixels.
        pix_rgb: (B, Mp, 3) the view's RGB at those pixels, [0, 1].
        pix_normal: (B, Mp, 3) the view's normal map decoded to vectors (2 v - 1).
        pix_weight: (B, Mp) 1 where the pixel is supervised (scan and model both hit it), else 0.
        pix_coverage: (B,) supervised pixels of the view / S^2 (``stage2.image_average =
            "whole_image"``), or None.
        surf_color_range: (B, 2) min and max over all channels of each scan's stored surface
            colours (``stage2.surface_color_norm = "minmax_per_scan"``), or None.
    """

    index: Int[Tensor, " B"]
    flame: FlameParams
    surf_points: Float[Tensor, "B Ms 3"]
    surf_normals: Float[Tensor, "B Ms 3"]
    surf_colors: Float[Tensor, "B Ms 3"]
    view_orient: Float[Tensor, "B 3"]
    pix_canonical: Float[Tensor, "B Mp 3"]
    pix_rgb: Float[Tensor, "B Mp 3"]
    pix_normal: Float[Tensor, "B Mp 3"]
    pix_weight: Float[Tensor, "B Mp"]
    pix_coverage: Float[Tensor, " B"] | None = None
    surf_color_range: Float[Tensor, "B 2"] | None = None

    def to(self, device: torch.device | str, dtype: torch.dtype = torch.float32) -> "Stage2Batch":
        return Stage2Batch(
            index=self.index.to(device),
            flame=params_to(self.flame, device, dtype),
            **{k: getattr(self, k).to(device=device, dtype=dtype) for k in _STAGE2_FLOATS},
            pix_coverage=_opt(self.pix_coverage, device, dtype),
            surf_color_range=_opt(self.surf_color_range, device, dtype),
        )


__all__ = ["Stage1Batch", "Stage2Batch"]
