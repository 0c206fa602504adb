"""Stage-2 settings (``[stage2]``): the precompute of the 2D-3D correspondences and the fine training.

Defaults are the reference values (reference/ganhead.md §2.9-2.11): Adam lr 2e-3, 4 scans
per step, 10 Broyden steps, 2000 surface points per scan and step, one random view per scan
and step, every loss weight 1 and the code regularisers 1e-3. The ``[stage2]`` section of a
training TOML fills :class:`Stage2Config`; ``train.stage = 2`` selects it. ``objective``
and its switches: the table in :mod:`headprep.model.losses`. The canonical-mesh settings
(:class:`~headprep.model.config.MeshConfig`) belong to the model.
"""

from pydantic import Field

from headprep.config_base import StageConfig
from headprep.model.config import MeshConfig
from headprep.model.loss_config import Stage2LossConfig
from headprep.train.loop_config import TINY_LOOP, LoopConfig

_NC = {"cache": False}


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


class Stage2Config(LoopConfig, Stage2LossConfig):
    """Stage-2 optimisation: z_detail, z_color, N and T; stage-1 parts frozen.

    The loop keys (:class:`~headprep.train.loop_config.LoopConfig`) with stage 2's defaults, the loss
    keys (:class:`~headprep.model.loss_config.Stage2LossConfig`), and the surface / view
    sampling and precompute settings.
    """

    lr: float = Field(2e-3, description="Adam learning rate")
    batch_size: int = Field(4, description="scans per step per process")
    max_epochs: int = Field(200, description="training length in epochs")
    broyden_steps: int = Field(10, description="Broyden iterations of the surface points' root finding")
    surface_points: int = Field(2000, description="surface samples per scan per step (3D losses)")
    pixels_per_view: int = Field(
        0, description="pixels of the step's view per scan (0: every pixel; else a random subset)"
    )
    precompute: PrecomputeConfig = PrecomputeConfig()
    precompute_dir: str = Field(
        "",
        description="correspondence cache folder (empty: <stage-1 run folder>/precompute)",
        json_schema_extra=_NC,
    )

    @classmethod
    def tiny(cls) -> "Stage2Config":
        """Small preset for CPU tests and demos."""
        return cls(
            **TINY_LOOP,
            lr=5e-3,
            max_epochs=20,
            surface_points=256,
            pixels_per_view=256,
            precompute=PrecomputeConfig(mesh=MeshConfig(resolution=64, coarse_resolution=16)),
        )
