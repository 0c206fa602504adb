"""Model and stage-1 training settings (pydantic; defaults are the reference GANHead values).

Sizes and constants come from reference/ganhead.md §2.6-2.8 and §2.11. ``ModelConfig.tiny()``
and ``TrainConfig.tiny()`` are the small preset that trains on a CPU in minutes; the TOML
presets ``pipelines/train_tiny.toml`` / ``pipelines/train_reference.toml`` are read by
:func:`headprep.train.run_config.load_train_config`.
"""

from typing import Literal

from pydantic import Field

from headprep.model.objective import STAGE1, STAGE1_SWITCHES, Objective, Stage1Switches, resolve
from headprep.stages.base import StageConfig

_NC = {"cache": False}  # not part of what the run computes (device, logging, workers)


class GeneratorConfig(StageConfig):
    """3D style generator (shape code -> feature volume)."""

    const_channels: int = Field(256, description="channels of the learned constant volume")
    const_size: tuple[int, int, int] = Field((2, 8, 8), description="(z, y, x) cells of the constant")
    channels: tuple[int, ...] = Field((128, 64, 64), description="output channels per x2 upsampling block")
    n_adain: int = Field(2, description="how many upsampling blocks are style-modulated (AdaIN)")
    leaky_slope: float = Field(0.01, description="LeakyReLU negative slope")
    const_init_std: float = Field(0.002, description="std of the constant's random initialisation")


class GeometryConfig(StageConfig):
    """Occupancy MLP G (shape-neutral canonical point + sampled feature -> logit)."""

    width: int = Field(256, description="hidden width")
    depth: int = Field(4, description="hidden layers")
    skip_in: tuple[int, ...] = Field((4,), description="linear layers that get the embedded input again")
    multires: int = Field(4, description="positional-encoding frequencies (27-d input at 4)")
    geometric_init: bool = Field(True, description="IDR geometric initialisation (a ball that is inside)")
    init_bias: float = Field(1.0, description="last-layer bias of the geometric initialisation")
    weight_norm: bool = Field(True, description="weight-normalised linear layers")
    softplus_beta: float = Field(100.0, description="Softplus beta of the hidden activations")


class SkinningConfig(StageConfig):
    """Skinning / blend-basis net C (shape-neutral point -> 5 weights, 36x3 pose, 50x3 expr bases)."""

    width: int = Field(128, description="hidden width")
    depth: int = Field(4, description="hidden layers")
    n_bones: int = Field(5, description="FLAME joints")
    softmax_temperature: float = Field(20.0, description="weights = softmax(temperature * logits)")
    blend_head_layer: int = Field(3, description="hidden layer (1-based) that feeds the blend-basis head")
    n_pose_feature: int = Field(36, description="pose-corrective basis size (9 x 4 non-root joints)")
    n_expr: int = Field(50, description="expression basis size")
    weight_norm: bool = Field(True, description="weight-normalised linear layers of the main MLP")
    softplus_beta: float = Field(100.0, description="Softplus beta")
    zero_init_skinning: bool = Field(True, description="zero the logit layer: uniform weights at start")


class ShapeRemovalConfig(StageConfig):
    """Shape-removing net D: x_neutral = x + D(x, betas)."""

    width: int = Field(128, description="hidden width")
    depth: int = Field(4, description="hidden layers")
    n_betas: int = Field(100, description="FLAME identity components it is conditioned on")
    weight_norm: bool = Field(True, description="weight-normalised linear layers")
    softplus_beta: float = Field(100.0, description="Softplus beta")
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


class NormalConfig(StageConfig):
    """Normal MLP N (shape-neutral point + [z_detail, shape feature f_s] -> normal, feature f_n)."""

    width: int = Field(256, description="hidden width")
    depth: int = Field(8, description="hidden layers")
    skip_in: tuple[int, ...] = Field((4,), description="linear layers that get the embedded input again")
    multires: int = Field(6, description="positional-encoding frequencies (39-d input at 6)")
    weight_norm: bool = Field(True, description="weight-normalised linear layers")
    softplus_beta: float = Field(100.0, description="Softplus beta of the hidden activations")


class TextureConfig(StageConfig):
    """Texture MLP T (shape-neutral point + [z_color, pose 15, expression 50, f_s, f_n] -> colour)."""

    width: int = Field(256, description="hidden width")
    depth: int = Field(8, description="hidden layers")
    skip_in: tuple[int, ...] = Field((4,), description="linear layers that get the embedded input again")
    multires: int = Field(6, description="positional-encoding frequencies")
    weight_norm: bool = Field(True, description="weight-normalised linear layers")
    softplus_beta: float = Field(100.0, description="Softplus beta of the hidden activations")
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


class TrainConfig(StageConfig):
    """Stage-1 optimisation (reference/ganhead.md §2.5, §2.8, §2.11)."""

    stage: Literal[1, 2] = Field(
        1,
        description="1: geometry + deformer; 2: precompute, then normal + texture "
        "(needs --resume with a stage-1 or stage-2 checkpoint; settings in [stage2])",
    )
    seed: int = Field(42, description="seed of the initialisation, the batch order and the point draws")
    lr: float = Field(1e-3, description="Adam learning rate")
    lr_final_frac: float = Field(
        1.0,
        ge=0.0,
        le=1.0,
        description="stage 1: cosine decay of lr to lr x this at the last step (1: constant, the reference)",
    )
    lr_decay_start: float = Field(
        0.0, ge=0.0, lt=1.0, description="stage 1: fraction of the run at constant lr before the cosine decay"
    )
    adam_betas: tuple[float, float] = Field((0.9, 0.999), description="Adam betas")
    grad_clip: float = Field(0.1, description="clip the global gradient norm to this (0: off)")
    batch_size: int = Field(32, description="scans per step per process")
    points_near: int = Field(2000, description="near-surface occupancy points per scan per step")
    points_uniform: int = Field(250, description="uniform-box occupancy points per scan per step")
    passes_per_epoch: int = Field(10, description="one epoch visits every scan this many times")
    max_epochs: int = Field(300, description="training length in epochs")
    max_steps: int | None = Field(None, description="stop after this many steps (overrides max_epochs)")
    lambda_occ: float = Field(1.0, description="weight of the posed-space occupancy BCE")
    lambda_flame: float = Field(1.0, description="weight of the FLAME skinning / blend-basis loss")
    lambda_disp: float = Field(10.0, description="weight of the shape-removal loss")
    lambda_reg: float = Field(1e-3, description="weight of mean(z_shape^2) (counted once)")
    lambda_bone_occ: float = Field(1.0, description="weight of the bone occupancy loss (first epochs)")
    lambda_bone_w: float = Field(10.0, description="weight of the joint skinning-weight loss (first epochs)")
    pretrain_epochs: int = Field(1, description="epochs with the bone losses on")
    bone_points: int = Field(5, description="points per bone for the bone occupancy loss")
    bone_jitter: float = Field(
        0.1, description="std of the jitter of the bone points' positions along the bone"
    )
    flame_weight_w: float = Field(0.2, description="FLAME loss: weight of the skinning-weight term")
    flame_weight_pose: float = Field(100.0, description="FLAME loss: weight of the pose-basis term")
    flame_weight_expr: float = Field(100.0, description="FLAME loss: weight of the expression-basis term")
    flame_max_sq_dist: float = Field(0.1, description="FLAME loss uses points within this squared distance")
    flame_targets: Literal["live", "precomputed_first_epoch"] = Field(
        "live",
        description="'live': nearest canonical FLAME vertex of the current canonical points; "
        "'precomputed_first_epoch': the skin-targets stage's surface points during the pretrain epochs",
    )
    objective: Objective = Field(
        "paper",
        description="stage-1 objective: 'paper' (the default) or 'reference-code' (the authors' "
        "code); sets every stage-1 switch below that is not set (table: headprep.model.losses)",
    )
    shape_reg_count: Literal[1, 2] | None = Field(
        None,
        description="mean(z_shape^2) enters the total this many times (paper 1; code 2: reg_shape "
        "+ reg_lbs); unset: the objective's",
    )
    occ_average: Literal["rooted_per_scan", "all_points"] | None = Field(
        None,
        description="occupancy BCE averaged over the points with a root, per scan ('rooted_per_scan'), "
        "or over all points (code; no-root points carry the constant logit -1000); unset: the objective's",
    )
    flame_nn_points: Literal["canonical", "neutral"] | None = Field(
        None,
        description="FLAME-loss nearest vertex (shaped canonical FLAME mesh) of the canonical point x_c "
        "or of the shape-neutral x_n = D(x_c) (code); unset: the objective's",
    )
    flame_grad: Literal["skinning", "deformer"] | None = Field(
        None,
        description="FLAME loss trains C only (input detached), or also D and the root through "
        "x_n (code); unset: the objective's",
    )
    flame_average: Literal["rooted_per_scan", "near_pooled"] | None = Field(
        None,
        description="FLAME loss over near points with a root, per scan, or over all near points "
        "pooled over the batch (code); unset: the objective's",
    )
    bone_occ_points: Literal["neutral", "through_shape_removal"] | None = Field(
        None,
        description="bone-occupancy points on the zero-identity skeleton go to G as they are, or "
        "through D with the scan's betas first (code); unset: the objective's",
    )
    joint_weight_points: Literal["midpoints", "child_joints"] | None = Field(
        None,
        description="parent one-hot weight targets at the bone midpoints, or at the child joints "
        "(code: two targets there); unset: the objective's",
    )
    precision: Literal["fp32", "bf16"] = Field(
        "fp32",
        description="bf16 autocast of the generator and occupancy net (CUDA only; root finding stays "
        "fp32); fp32 for reproduction",
    )
    device: Literal["auto", "cpu", "cuda"] = Field(
        "auto", description="training device", json_schema_extra=_NC
    )
    num_workers: int = Field(0, description="data-loader worker processes", json_schema_extra=_NC)
    log_every: int = Field(10, description="metrics CSV row every N steps", json_schema_extra=_NC)
    checkpoint_every: int = Field(1000, description="checkpoint every N steps", json_schema_extra=_NC)
    progress: bool = Field(True, description="rich progress bar on rank 0", json_schema_extra=_NC)
    ddp_timeout_min: float = Field(
        360.0,
        gt=0,
        description="torchrun: timeout of the process group's collectives and barriers in minutes "
        "(the barrier after the stage-2 precompute waits for the slowest rank; NCCL's default is 10)",
        json_schema_extra=_NC,
    )

    def switches(self) -> Stage1Switches:
        """The stage-1 switches: the objective's, with the explicitly set ones replaced."""
        return resolve(STAGE1, self.objective, {k: getattr(self, k) for k in STAGE1_SWITCHES})

    @classmethod
    def tiny(cls) -> "TrainConfig":
        """Small preset: a few hundred points per scan, short runs, a larger learning rate.

        The skinning-weight term of the FLAME loss weighs 2.0 (reference 0.2): with the
        32-wide C and a few hundred steps, at 0.2 the learned weights stall at one constant
        output over the whole head (0.89 on the head bone, L1 0.22 to FLAME's); at 2.0 they
        reach a median L1 of 0.06 in 400 steps on the demo data
        (tests/train/test_demo_overfit.py).
        """
        return cls(
            flame_weight_w=2.0,
            lr=3e-3,
            batch_size=2,
            points_near=256,
            points_uniform=64,
            max_epochs=30,
            checkpoint_every=200,
            bone_points=3,
        )
