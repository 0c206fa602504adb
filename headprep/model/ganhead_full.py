"""The whole GANHead: the stage-1 model plus the stage-2 detail / colour codes, N and T.

:class:`GANHeadFull` holds the stage-1 :class:`~headprep.model.ganhead.GANHead` as
``coarse`` (frozen in stage 2), the auto-decoder tables ``z_detail`` and ``z_color``
(zero-initialised, one row per training scan), the normal field N and the texture field T,
and the training scans' FLAME identities ``train_betas`` (what generation samples new
identities from). ``fine_trained`` is False until stage 2 has run: a model loaded from a
stage-1 checkpoint then has geometry only, and inference falls back to mesh normals and
grey colours.

Shape legend: B scans, P points per scan, n_d / n_c code sizes, F feature sizes.
"""

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from headprep.flame.model import FlameModel, FlameParams
from headprep.model.config import ModelConfig, TrainConfig
from headprep.model.fields.normal import NormalField
from headprep.model.fields.texture import TextureField, texture_thetas
from headprep.model.flame6 import SkinCond, params_to
from headprep.model.ganhead import GANHead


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

    index: Tensor
    flame: FlameParams
    surf_points: Tensor
    surf_normals: Tensor
    surf_colors: Tensor
    view_orient: Tensor
    pix_canonical: Tensor
    pix_rgb: Tensor
    pix_normal: Tensor
    pix_weight: Tensor
    pix_coverage: Tensor | None = None
    surf_color_range: Tensor | None = None

    def to(self, device: torch.device | str, dtype: torch.dtype = torch.float32) -> "Stage2Batch":
        f = lambda t: t.to(device=device, dtype=dtype)  # noqa: E731
        opt = lambda t: None if t is None else f(t)  # noqa: E731
        return Stage2Batch(
            index=self.index.to(device),
            flame=params_to(self.flame, device, dtype),
            **{
                k: f(getattr(self, k))
                for k in (
                    "surf_points",
                    "surf_normals",
                    "surf_colors",
                    "view_orient",
                    "pix_canonical",
                    "pix_rgb",
                    "pix_normal",
                    "pix_weight",
                )
            },
            pix_coverage=opt(self.pix_coverage),
            surf_color_range=opt(self.surf_color_range),
        )


def with_orient(p: FlameParams, global_orient: Tensor) -> FlameParams:
    """``p`` with another global orientation (B, 3) (a training view's pose)."""
    return FlameParams(
        betas=p.betas,
        expression=p.expression,
        global_orient=global_orient.to(p.global_orient.dtype),
        neck_pose=p.neck_pose,
        jaw_pose=p.jaw_pose,
        leye_pose=p.leye_pose,
        reye_pose=p.reye_pose,
        transl=p.transl,
    )


class GANHeadFull(nn.Module):
    """Stage-1 model + stage-2 codes and fields (see the module docstring).

    Args:
        cfg: network sizes.
        flame: the FLAME-format model (FLAME frame).
        n_scans: rows of the code tables.
        train_cfg: stage-1 loss settings (for ``coarse``).
    """

    def __init__(
        self, cfg: ModelConfig, flame: FlameModel, n_scans: int, train_cfg: TrainConfig | None = None
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.coarse = GANHead(cfg, flame, n_scans, train_cfg)
        self.z_detail = nn.Embedding(n_scans, cfg.dim_detail)
        self.z_color = nn.Embedding(n_scans, cfg.dim_color)
        nn.init.zeros_(self.z_detail.weight)
        nn.init.zeros_(self.z_color.weight)
        f_s = self.coarse.occupancy.feature_dim
        self.normal = NormalField(cfg, f_s)
        self.texture = TextureField(cfg, f_s, self.normal.feature_dim)
        self.register_buffer("train_betas", torch.zeros(n_scans, cfg.shape_removal.n_betas))
        self.register_buffer("fine_trained", torch.tensor(False))
        self.stage2_cfg = None  # the loss settings, set by the stage-2 trainer

    @property
    def n_scans(self) -> int:
        return self.z_detail.num_embeddings

    def fine_parameters(self) -> list[nn.Parameter]:
        """What stage 2 trains: z_detail, z_color, N and T."""
        mods = (self.z_detail, self.z_color, self.normal, self.texture)
        return [p for m in mods for p in m.parameters()]

    def freeze_coarse(self) -> None:
        """Stage-1 parts: no gradients, eval mode (Broyden's eval Jacobian)."""
        for p in self.coarse.parameters():
            p.requires_grad_(False)
        self.coarse.eval()

    def train(self, mode: bool = True) -> "GANHeadFull":
        super().train(mode)
        if not any(p.requires_grad for p in self.coarse.parameters()):
            self.coarse.eval()  # frozen stage-1 parts always evaluate as at inference
        return self

    def thetas(self, p: FlameParams) -> Tensor:
        """Texture condition (B, 65) of FLAME parameters ``p``."""
        return texture_thetas(p, self.cfg.skinning.n_expr, self.cfg.texture.global_orient)

    def canonical_fields(
        self,
        x_c: Tensor,
        betas: Tensor,
        volume: Tensor,
        z_detail: Tensor,
        z_color: Tensor,
        thetas: Tensor,
    ) -> dict[str, Tensor]:
        """Every field at canonical points x_c (B, P, 3) of avatars with these codes.

        Args:
            x_c: canonical points (canonical pose, the avatar's identity).
            betas: (B, S) FLAME identities (condition D).
            volume: (B, n_f, D, H, W) feature volumes (``coarse.occupancy.volume(z_shape)``).
            z_detail: (B, n_d); z_color: (B, n_c).
            thetas: (B, 65) pose and expression the colours are for (:meth:`thetas`).

        Returns:
            ``logits`` (B, P), ``neutral`` x_n (B, P, 3), ``normal`` unit canonical normals
            (B, P, 3), ``color`` (B, P, 3) in [-1, 1].
        """
        x_n = self.coarse.deformer.shape_removal(x_c, betas[:, None])
        logits, f_s = self.coarse.neutral_logits(x_n, volume)
        n_c, f_n = self.normal(x_n, z_detail, f_s)
        color = self.texture(x_n, z_color, thetas, f_s, f_n)
        return {"logits": logits, "neutral": x_n, "normal": n_c, "color": color}

    def posed_normals(self, n_c: Tensor, x_c: Tensor, cond: SkinCond) -> Tensor:
        """Canonical normals at x_c (B, P, 3) skinned to the pose of ``cond`` (unit, B, P, 3)."""
        B, P = x_c.shape[:2]
        bidx = torch.arange(B, device=x_c.device).repeat_interleave(P)
        n = self.coarse.deformer.skin_normals(n_c.reshape(-1, 3), x_c.reshape(-1, 3), cond, bidx)
        return n.reshape(B, P, 3)

    def forward(self, batch: Stage2Batch) -> dict[str, Tensor]:
        """Stage-2 losses of one batch (:func:`headprep.model.losses_fine.stage2_loss_dict`)."""
        from headprep.model.losses_fine import stage2_loss_dict

        if self.stage2_cfg is None:
            raise RuntimeError("set model.stage2_cfg before computing stage-2 losses")
        return stage2_loss_dict(self, batch, self.stage2_cfg)


def coarse_state_hash(model: GANHead) -> str:
    """sha256 over the stage-1 model's tensors (names, dtypes, shapes, bytes), sorted by name.

    The same weights give the same hash whichever checkpoint file (stage 1 or a stage-2
    checkpoint holding them frozen) they come from.
    """
    import hashlib

    h = hashlib.sha256()
    for name, t in sorted(model.state_dict().items()):
        a = t.detach().cpu().contiguous()
        h.update(f"{name}:{a.dtype}:{tuple(a.shape)}\n".encode())
        h.update(a.numpy().tobytes() if a.dtype != torch.bfloat16 else a.float().numpy().tobytes())
    return h.hexdigest()


__all__ = ["GANHeadFull", "Stage2Batch", "coarse_state_hash", "with_orient"]
