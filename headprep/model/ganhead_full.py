"""The whole GANHead: the stage-1 model plus the stage-2 detail / colour codes, N and T.

:class:`GANHeadFull` holds the stage-1 :class:`~headprep.model.ganhead.GANHead` as
``coarse`` (frozen in stage 2), the auto-decoder tables ``z_detail`` and ``z_color``
(zero-initialised, one row per training scan), the normal field N and the texture field T,
and the training scans' FLAME identities ``train_betas`` (what generation samples new
identities from). ``fine_trained`` is False until stage 2 has run: a model loaded from a
stage-1 checkpoint then has geometry only, and inference falls back to mesh normals and
grey colours. The model owns its stage-2 losses (:meth:`GANHeadFull.get_loss_dict`, with
the weights and switches it was built with; the reductions are in
:mod:`headprep.model.losses_fine`).

Shape legend: B scans, P points per scan, n_d / n_c code sizes, F feature sizes.
"""

import hashlib

import torch
from torch import Tensor, nn

from headprep.flame.model import FlameModel, FlameParams
from headprep.model.batch import Stage2Batch
from headprep.model.config import ModelConfig
from headprep.model.fields.normal import NormalField
from headprep.model.fields.texture import TextureField, texture_thetas
from headprep.model.flame6 import SkinCond
from headprep.model.ganhead import GANHead, OutputKey
from headprep.model.loss_config import Stage1LossConfig, Stage2LossConfig
from headprep.model.losses_fine import image_term, masked_mean, minmax_colors, required
from headprep.model.objective import Stage2Switches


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
        coarse_loss_cfg: stage-1 loss settings and precision (for ``coarse``).
        loss_cfg: stage-2 loss weights and switches of :meth:`get_loss_dict` (default: the
            reference values).
    """

    LOSS_KEYS = tuple(
        "loss rgb_2d normal_2d color_3d normal_3d reg_detail reg_color cos_3d frac_root frac_pixels".split()
    )
    """The keys of :meth:`get_loss_dict`, in the metrics CSV's order."""

    def __init__(
        self,
        cfg: ModelConfig,
        flame: FlameModel,
        n_scans: int,
        coarse_loss_cfg: Stage1LossConfig | None = None,
        loss_cfg: Stage2LossConfig | None = None,
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.loss_cfg = loss_cfg or Stage2LossConfig()
        self.coarse = GANHead(cfg, flame, n_scans, coarse_loss_cfg)
        self.z_detail = nn.Embedding(n_scans, cfg.dim_detail)
        self.z_color = nn.Embedding(n_scans, cfg.dim_color)
        nn.init.zeros_(self.z_detail.weight)
        nn.init.zeros_(self.z_color.weight)
        f_s = self.coarse.occupancy.feature_dim
        self.normal = NormalField(cfg, f_s)
        self.texture = TextureField(cfg, f_s, self.normal.feature_dim)
        self.register_buffer("train_betas", torch.zeros(n_scans, cfg.shape_removal.n_betas))
        self.register_buffer("fine_trained", torch.tensor(False))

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
        """Stage-2 losses of one batch (:meth:`get_loss_dict`)."""
        return self.get_loss_dict(batch)

    def get_loss_dict(self, batch: Stage2Batch, switches: Stage2Switches | None = None) -> dict[str, Tensor]:
        """All stage-2 terms of one batch (:mod:`headprep.model.losses_fine`); ``"loss"`` is the
        weighted total.

        ``switches``: the objective's switches (default
        ``loss_cfg.switches(cfg.texture.global_orient)``; T's global rotation itself is
        ``cfg.texture.global_orient``).
        """
        cfg = self.loss_cfg
        sw = switches or cfg.switches(self.cfg.texture.global_orient)
        coarse = self.coarse
        f6 = coarse.flame6
        betas = batch.flame.betas.to(f6.dtype)
        z_d, z_c = self.z_detail(batch.index), self.z_color(batch.index)
        # 1. surface samples: frozen root finding in the scans' poses
        cond = f6.skin_cond(batch.flame)
        with torch.no_grad():
            vol = coarse.volume(batch.index)
            out = coarse.get_outputs(batch.surf_points, cond, vol)
        valid = out[OutputKey.VALID].to(batch.surf_points.dtype)
        w_surf = valid if sw.surface_average == "rooted" else torch.ones_like(valid)
        x_c = out[OutputKey.CANONICAL].detach()
        fields = self.canonical_fields(x_c, betas, vol, z_d, z_c, self.thetas(batch.flame))
        n_posed = self.posed_normals(fields["normal"], x_c, cond)
        cos = (n_posed * batch.surf_normals).sum(-1)
        l_normal_3d = masked_mean(1.0 - cos, w_surf)
        colors = batch.surf_colors  # [0, 1]
        if sw.surface_color_norm == "minmax_per_scan":  # the reference's per-scan stretch to [0, 1]
            colors = minmax_colors(colors, required(batch.surf_color_range, "surf_color_range"))
        l_color_3d = masked_mean((fields["color"] - (2.0 * colors - 1.0)).square().sum(-1), w_surf)
        # 2. the step's view: precomputed canonical points, skinned to the view's pose
        view = with_orient(batch.flame, batch.view_orient)
        cond_img = f6.skin_cond(view)
        px = batch.pix_canonical
        img = self.canonical_fields(px, betas, vol, z_d, z_c, self.thetas(view))
        n_img = self.posed_normals(img["normal"], px, cond_img)
        w = batch.pix_weight
        err_normal = (n_img - batch.pix_normal).square().mean(-1)
        err_rgb = (img["color"] - (2.0 * batch.pix_rgb - 1.0)).square().mean(-1)
        whole = sw.image_average == "whole_image"  # per scan: sum over the supervised pixels / S^2
        cover = required(batch.pix_coverage, "pix_coverage") if whole else None
        l_normal_2d = image_term(err_normal, w, cover)
        l_rgb_2d = image_term(err_rgb, w, cover)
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
                "cos_3d": masked_mean(cos, valid),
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


def coarse_state_hash(model: GANHead) -> str:
    """sha256 over the stage-1 model's tensors (names, dtypes, shapes, bytes), sorted by name.

    The same weights give the same hash whichever checkpoint file (stage 1 or a stage-2
    checkpoint holding them frozen) they come from.
    """
    h = hashlib.sha256()
    for name, t in sorted(model.state_dict().items()):
        a = t.detach().cpu().contiguous()
        h.update(f"{name}:{a.dtype}:{tuple(a.shape)}\n".encode())
        h.update(a.numpy().tobytes() if a.dtype != torch.bfloat16 else a.float().numpy().tobytes())
    return h.hexdigest()


__all__ = ["GANHeadFull", "coarse_state_hash", "with_orient"]
