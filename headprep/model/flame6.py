"""FLAME in the training frame ("FLAME6", reference/ganhead.md §2.3).

The template, identity / expression bases and pose correctives are scaled by 6 and the
template shifted by ``tz`` along z (its z-range centred), exactly
:func:`headprep.geometry.frames.flame_to_train`. Because LBS commutes with a similarity
without rotation, FLAME6 with translation ``6 * transl`` equals ``flame_to_train`` applied
to the FLAME-frame mesh. :class:`FlameParams` keep FLAME-frame values (``transl`` in
metres); the conversion happens here.

Shapes: B batch, V vertices, J = 5 joints, P = 36 pose features, E = 50 expression dims.
"""

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from headprep.flame.lbs import batch_rodrigues, pose_feature
from headprep.flame.model import FlameModel, FlameParams
from headprep.geometry.frames import TRAIN_SCALE, apply, flame_to_train


@dataclass
class SkinCond:
    """Per-scan conditioning of the deformer (training frame).

    Attributes:
        A: (B, J, 4, 4) target transforms (zero pose -> target pose).
        A_cano: (B, J, 4, 4) canonical transforms (zero pose -> canonical pose, jaw 0.2),
            with the scan's identity and zero expression.
        pose_feature: (B, P) target pose feature (R_k - I of the non-root joints).
        pose_feature_cano: (B, P) the canonical pose feature.
        expression: (B, E) target expression.
        transl: (B, 3) target translation in training-frame units (6 x FLAME transl).
        betas: (B, S) identity (conditions the shape-removal net).
    """

    A: Tensor
    A_cano: Tensor
    pose_feature: Tensor
    pose_feature_cano: Tensor
    expression: Tensor
    transl: Tensor
    betas: Tensor


def to_train_model(model: FlameModel) -> FlameModel:
    """The FLAME6 arrays: template in the training frame, bases x 6."""
    T = flame_to_train(model.v_template)
    s = TRAIN_SCALE
    return dataclasses.replace(
        model,
        v_template=apply(T, model.v_template),
        shapedirs=s * model.shapedirs,
        exprdirs=s * model.exprdirs,
        posedirs=s * model.posedirs,
        name=f"{model.name} (FLAME6)",
    )


class Flame6(nn.Module):
    """FLAME6 forward passes and per-vertex attributes for the trainer.

    Args:
        model: any FLAME-format model (real files or stand-in), FLAME frame.
        n_shape: identity components used.
        n_expr: expression components used.
        canonical_jaw: canonical jaw opening (rad about x).
        dtype: float dtype of the buffers.
    """

    def __init__(
        self,
        model: FlameModel,
        n_shape: int = 100,
        n_expr: int = 50,
        canonical_jaw: float = 0.2,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        super().__init__()
        m6 = to_train_model(model)
        self.layer = m6.layer(n_shape=n_shape, n_expr=n_expr, dtype=dtype)
        self.n_shape, self.n_expr, self.canonical_jaw = n_shape, n_expr, canonical_jaw
        t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=dtype)  # noqa: E731
        self.register_buffer("weights", t(m6.weights))  # (V, J)
        self.register_buffer("posedirs_v", t(m6.posedirs.transpose(0, 2, 1)))  # (V, P, 3)
        self.register_buffer("exprdirs_v", t(m6.exprdirs[..., :n_expr]))  # (V, 3, E)
        self.register_buffer("faces", torch.as_tensor(m6.faces, dtype=torch.long))
        self.register_buffer("T_flame_to_train", t(flame_to_train(model.v_template)))

    @property
    def dtype(self) -> torch.dtype:
        return self.weights.dtype

    def _run(self, p: FlameParams) -> dict[str, Tensor]:
        p6 = dataclasses.replace(p, transl=TRAIN_SCALE * p.transl)
        out = self.layer(p6)
        B = p.betas.shape[0]
        rot = batch_rodrigues(p.full_pose.reshape(-1, 3).to(self.dtype)).reshape(B, -1, 3, 3)
        out["pose_feature"] = pose_feature(rot)
        out["transl"] = TRAIN_SCALE * p.transl.to(self.dtype)
        return out

    def canonical_params(self, betas: Tensor, zero_shape: bool = False) -> FlameParams:
        """Canonical pose (jaw ``canonical_jaw`` about x, all else zero) with these identities."""
        B = betas.shape[0]
        p = FlameParams.zeros(B, n_shape=self.n_shape, n_expr=self.n_expr, dtype=self.dtype)
        p.betas = torch.zeros_like(p.betas) if zero_shape else betas.to(self.dtype)
        p.jaw_pose[:, 0] = self.canonical_jaw
        return params_to(p, betas.device)

    def posed(self, p: FlameParams) -> dict[str, Tensor]:
        """Target pose: ``vertices`` (B, V, 3), ``joints``, ``A``, ``pose_feature``, ``transl``."""
        return self._run(p)

    def canonical(self, betas: Tensor, zero_shape: bool = False) -> dict[str, Tensor]:
        """Canonical pose with the given identities (or zero identity): same keys as :meth:`posed`."""
        return self._run(self.canonical_params(betas, zero_shape))

    def skin_cond(self, p: FlameParams) -> SkinCond:
        """Deformer conditioning for target parameters ``p`` (FLAME frame values)."""
        tgt = self._run(p)
        cano = self.canonical(p.betas)
        return SkinCond(
            A=tgt["A"],
            A_cano=cano["A"],
            pose_feature=tgt["pose_feature"],
            pose_feature_cano=cano["pose_feature"],
            expression=p.expression.to(self.dtype),
            transl=tgt["transl"],
            betas=p.betas.to(self.dtype),
        )

    def vertex_attributes(self, idx: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Skinning weights and blend bases at vertex ids (B, N): w (B,N,J), P (B,N,P,3), E (B,N,3,E)."""
        return self.weights[idx], self.posedirs_v[idx], self.exprdirs_v[idx]

    def surface_attributes(self, face: Tensor, bary: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """:meth:`vertex_attributes` interpolated on faces (B, N) with barycentrics (B, N, 3)."""
        tri = self.faces[face]  # (B, N, 3)
        w = torch.einsum("bnc,bncj->bnj", bary, self.weights[tri])
        P = torch.einsum("bnc,bnckd->bnkd", bary, self.posedirs_v[tri])
        E = torch.einsum("bnc,bncde->bnde", bary, self.exprdirs_v[tri])
        return w, P, E


def params_to(p: FlameParams, device, dtype: torch.dtype | None = None) -> FlameParams:
    """Move (and optionally cast) every field of ``p``."""
    return FlameParams(
        **{f.name: getattr(p, f.name).to(device=device, dtype=dtype) for f in dataclasses.fields(p)}
    )
