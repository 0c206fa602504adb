"""Stage-2 settings: the precompute of the 2D-3D correspondences and the fine training loop.

Defaults are the reference values (reference/ganhead.md §2.9-2.11): Adam lr 2e-3, 4 scans
per step, 10 Broyden steps, 2000 surface points per scan and step, one random view per scan
and step, every loss weight 1 and the code regularisers 1e-3. The ``[stage2]`` section of a
training TOML fills :class:`Stage2Config`; ``train.stage = 2`` selects it. ``objective``
and its switches: the table in :mod:`headprep.model.losses`.
"""

from typing import Literal

from pydantic import Field

from headprep.model.objective import STAGE2, STAGE2_SWITCHES, Objective, Stage2Switches, resolve
from headprep.stages.base import StageConfig

_NC = {"cache": False}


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


class PrecomputeConfig(StageConfig):
    """2D-3D correspondences of the training views (reference/ganhead.md §2.9)."""

    mesh: MeshConfig = MeshConfig()
    max_steps: int = Field(50, description="Broyden iterations from a hit's barycentric canonical point")
    max_jump: float = Field(
        0.05,
        description="a root farther than this from its barycentric start is rejected "
        "(another branch of the inverse; training-frame units)",
    )
    chunk: int = Field(32768, description="pixels per root-finding batch", json_schema_extra=_NC)


class Stage2Config(StageConfig):
    """Stage-2 optimisation: z_detail, z_color, N and T; stage-1 parts frozen."""

    lr: float = Field(2e-3, description="Adam learning rate")
    adam_betas: tuple[float, float] = Field((0.9, 0.999), description="Adam betas")
    grad_clip: float = Field(0.1, description="clip the global gradient norm to this (0: off)")
    batch_size: int = Field(4, description="scans per step per process")
    passes_per_epoch: int = Field(10, description="one epoch visits every scan this many times")
    max_epochs: int = Field(200, description="training length in epochs")
    max_steps: int | None = Field(None, description="stop after this many steps (overrides max_epochs)")
    broyden_steps: int = Field(10, description="Broyden iterations of the surface points' root finding")
    surface_points: int = Field(2000, description="surface samples per scan per step (3D losses)")
    pixels_per_view: int = Field(
        0, description="pixels of the step's view per scan (0: every pixel; else a random subset)"
    )
    lambda_rgb_2d: float = Field(1.0, description="weight of the image RGB MSE (colours in [-1, 1])")
    lambda_normal_2d: float = Field(1.0, description="weight of the normal-map MSE (normals in [-1, 1])")
    lambda_color_3d: float = Field(1.0, description="weight of the surface colour term sum_c (c - c*)^2")
    lambda_normal_3d: float = Field(1.0, description="weight of the surface normal term 1 - cos")
    lambda_reg_detail: float = Field(1e-3, description="weight of mean(z_detail^2)")
    lambda_reg_color: float = Field(1e-3, description="weight of mean(z_color^2)")
    objective: Objective = Field(
        "paper",
        description="stage-2 objective: 'paper' (the default) or 'reference-code' (the authors' "
        "code); sets every stage-2 switch below that is not set, and model.texture.global_orient "
        "when that is not set (table: headprep.model.losses)",
    )
    image_average: Literal["supervised_pixels", "whole_image"] | None = Field(
        None,
        description="image MSEs averaged over the supervised pixels, or over the whole S x S image "
        "(code; unsupervised pixels count 0); unset: the objective's",
    )
    surface_average: Literal["rooted", "all_points"] | None = Field(
        None,
        description="surface normal / colour terms averaged over the samples whose root converged, "
        "or over all samples (code); unset: the objective's",
    )
    surface_color_norm: Literal["none", "minmax_per_scan"] | None = Field(
        None,
        description="surface-sample colour targets as stored, or min-max normalised per scan over "
        "all channels (code) before the map to [-1, 1]; unset: the objective's",
    )
    precompute: PrecomputeConfig = PrecomputeConfig()
    precompute_dir: str = Field(
        "",
        description="correspondence cache folder (empty: <stage-1 run folder>/precompute)",
        json_schema_extra=_NC,
    )
    log_every: int = Field(10, description="metrics CSV row every N steps", json_schema_extra=_NC)
    checkpoint_every: int = Field(1000, description="checkpoint every N steps", json_schema_extra=_NC)

    def switches(self, texture_global_orient: bool | None = None) -> Stage2Switches:
        """The stage-2 switches: the objective's, with the explicitly set ones replaced
        (``texture_global_orient``: ``model.texture.global_orient``)."""
        explicit = {k: getattr(self, k, None) for k in STAGE2_SWITCHES}
        explicit["texture_global_orient"] = texture_global_orient
        return resolve(STAGE2, self.objective, explicit)

    @classmethod
    def tiny(cls) -> "Stage2Config":
        """Small preset for CPU tests and demos."""
        return cls(
            lr=5e-3,
            batch_size=2,
            max_epochs=20,
            surface_points=256,
            pixels_per_view=256,
            checkpoint_every=200,
            precompute=PrecomputeConfig(mesh=MeshConfig(resolution=64, coarse_resolution=16)),
        )
