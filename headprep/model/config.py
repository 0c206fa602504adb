"""Network sizes of GANHead and the canonical-mesh extraction (pydantic; reference defaults).

Sizes and constants come from reference/ganhead.md §2.6-2.8 and §2.11. ``ModelConfig.tiny()``
is the small preset that trains on a CPU in minutes; the TOML presets
``pipelines/train_tiny.toml`` / ``pipelines/train_reference.toml`` are read by
:func:`headprep.train.run_config.load_train_config`. The loss settings are in
:mod:`headprep.model.loss_config`; the training loop's in :mod:`headprep.train.loop_config`.
"""

from typing import Literal

from pydantic import Field

from headprep.config_base import StageConfig

_NC = {"cache": False}  # not part of what the extraction computes (chunk sizes)


class GeneratorConfig(StageConfig):
    """3D style generator (shape code -> feature volume)."""

    const_channels: int = Field(256, description="channels of the learned constant volume")
    const_size: tuple[int, int, int] = Field((2, 8, 8), description="(z, y, x) cells of the constant")
    channels: tuple[int, ...] = Field((128, 64, 64), description="output channels per x2 upsampling block")
    n_adain: int = Field(2, description="how many upsampling blocks are style-modulated (AdaIN)")
    leaky_slope: float = Field(0.01, description="LeakyReLU negative slope")
    const_init_std: float = Field(0.002, description="std of the constant's random initialisation")


class MLPConfig(StageConfig):
    """Sizes and activations of an MLP (the defaults: those of C and D)."""

    width: int = Field(128, description="hidden width")
    depth: int = Field(4, description="hidden layers")
    weight_norm: bool = Field(True, description="weight-normalised linear layers")
    softplus_beta: float = Field(100.0, description="Softplus beta of the hidden activations")


class PointMLPConfig(MLPConfig):
    """A point MLP with positional encoding and skips (:meth:`ImplicitMLP.from_config
    <headprep.model.components.mlp.ImplicitMLP.from_config>`): G, N and T (defaults: N's and T's)."""

    width: int = Field(256, description="hidden width")
    depth: int = Field(8, description="hidden layers")
    skip_in: tuple[int, ...] = Field((4,), description="linear layers that get the embedded input again")
    multires: int = Field(6, description="positional-encoding frequencies (39-d input at 6)")


class GeometryConfig(PointMLPConfig):
    """Occupancy MLP G (shape-neutral canonical point + sampled feature -> logit)."""

    depth: int = Field(4, description="hidden layers")
    multires: int = Field(4, description="positional-encoding frequencies (27-d input at 4)")
    geometric_init: bool = Field(True, description="IDR geometric initialisation (a ball that is inside)")
    init_bias: float = Field(1.0, description="last-layer bias of the geometric initialisation")


class SkinningConfig(MLPConfig):
    """Skinning / blend-basis net C (shape-neutral point -> 5 weights, 36x3 pose, 50x3 expr bases;
    ``weight_norm`` applies to the main MLP)."""

    n_bones: int = Field(5, description="FLAME joints")
    softmax_temperature: float = Field(20.0, description="weights = softmax(temperature * logits)")
    blend_head_layer: int = Field(3, description="hidden layer (1-based) that feeds the blend-basis head")
    n_pose_feature: int = Field(36, description="pose-corrective basis size (9 x 4 non-root joints)")
    n_expr: int = Field(50, description="expression basis size")
    zero_init_skinning: bool = Field(True, description="zero the logit layer: uniform weights at start")


class ShapeRemovalConfig(MLPConfig):
    """Shape-removing net D: x_neutral = x + D(x, betas)."""

    n_betas: int = Field(100, description="FLAME identity components it is conditioned on")
    zero_init: bool = Field(True, description="zero the output layer: D starts as the identity")


class DeformerConfig(StageConfig):
    """Forward map + Broyden inverse (SNARF-style root finding)."""

    init_bones: tuple[int, ...] = Field(
        (0, 1, 2, 3, 4), description="bones whose rigid inverse seeds a candidate"
    )
    max_steps: int = Field(50, description="Broyden iterations (50 in stage 1, 10 in stage 2)")
    cvg_tol: float = Field(1e-5, description="converged when |f(x) - x_d| < cvg_tol (training-frame units)")
    dvg_tol: float = Field(1.0, description="diverged (dropped) when |f(x) - x_d| > dvg_tol")
    eps: float = Field(1e-6, description="smallest |denominator| of a Broyden rank-1 update")
    train_jacobian: Literal["autograd", "blend"] = Field(
        "autograd", description="initial Jacobian in training: full autograd, or the blended rotation"
    )
    eval_jacobian: Literal["autograd", "blend"] = Field("blend", description="initial Jacobian in eval")
    grad_jacobian: Literal["autograd", "broyden"] = Field(
        "autograd", description="Jacobian of the implicit-gradient correction: exact, or Broyden's estimate"
    )
    canonical_jaw: float = Field(0.2, description="canonical jaw opening (rad about x)")


class NormalConfig(PointMLPConfig):
    """Normal MLP N (shape-neutral point + [z_detail, shape feature f_s] -> normal, feature f_n)."""


class TextureConfig(PointMLPConfig):
    """Texture MLP T (shape-neutral point + [z_color, pose 15, expression 50, f_s, f_n] -> colour)."""

    global_orient: bool | None = Field(
        None,
        description="feed the global head rotation to T (the paper's theta and the reference code "
        "do; off: its 3 pose inputs are zero, so colours do not depend on where the head faces); "
        "unset: stage2.objective decides (paper: off, reference-code: on)",
    )


class ModelConfig(StageConfig):
    """GANHead networks (stage 1: codes z_shape, G, C, D; stage 2: z_detail, z_color, N, T)."""

    dim_shape: int = Field(256, description="shape code size n_s")
    dim_detail: int = Field(128, description="detail code size n_d (stage 2)")
    dim_color: int = Field(
        64, description="colour code size n_c (stage 2; 64 as the released texture net implies)"
    )
    normal: NormalConfig = NormalConfig()
    texture: TextureConfig = TextureConfig()
    generator: GeneratorConfig = GeneratorConfig()
    geometry: GeometryConfig = GeometryConfig()
    skinning: SkinningConfig = SkinningConfig()
    shape_removal: ShapeRemovalConfig = ShapeRemovalConfig()
    deformer: DeformerConfig = DeformerConfig()

    @property
    def feature_dim(self) -> int:
        """Channels of the generator volume (n_f, 64)."""
        return self.generator.channels[-1]

    @classmethod
    def tiny(cls) -> "ModelConfig":
        """Small preset for CPU tests and demos (same structure, ~1 % of the parameters).

        The generator volume is (8, 16, 32, 32): 2 upsamplings of a (4, 8, 8) constant (cells
        of 11 mm across and 22 mm deep on a head). On the 4-scan demo overfit (400 steps) a
        (2, 4, 4) constant gave held-out volumetric IoU 0.92-0.94 and near-surface IoU
        0.68-0.71; this one 0.93-0.95 and 0.70-0.73.
        """
        return cls(
            dim_shape=16,
            generator=GeneratorConfig(const_channels=16, const_size=(4, 8, 8), channels=(16, 8), n_adain=1),
            geometry=GeometryConfig(width=64, depth=3, skip_in=(3,), multires=4),
            skinning=SkinningConfig(width=32, depth=3, blend_head_layer=2),
            shape_removal=ShapeRemovalConfig(width=32, depth=3),
            deformer=DeformerConfig(max_steps=12),
            dim_detail=8,
            dim_color=8,
            normal=NormalConfig(width=32, depth=3, skip_in=(2,), multires=4),
            texture=TextureConfig(width=32, depth=3, skip_in=(2,), multires=4),
        )


class MeshConfig(StageConfig):
    """Canonical mesh extraction (multi-resolution occupancy search + marching cubes)."""

    resolution: int = Field(
        256, description="cells per axis of the final grid (rounded up to coarse_resolution x 2^k)"
    )
    coarse_resolution: int = Field(32, description="cells per axis of the first, dense grid")
    dilate: int = Field(1, description="cells around a sign-change cell that are refined too")
    padding: float = Field(
        0.15, description="margin around the canonical FLAME box (training-frame units; hair, shoulders)"
    )
    min_component: float = Field(
        0.25,
        description="drop connected components with fewer faces than this x the largest's "
        "(floaters of an under-trained field; a head is one piece)",
    )
    chunk: int = Field(65536, description="points per network evaluation", json_schema_extra=_NC)
