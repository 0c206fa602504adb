"""Stage-1 training settings: the ``[train]`` section of a training TOML.

:class:`TrainConfig` is the loop's settings (:class:`~headprep.train.loop_config.LoopConfig`), the
model's stage-1 loss settings (:class:`~headprep.model.loss_config.Stage1LossConfig`) and the
keys only stage 1 and the run as a whole have (stage, seed, learning-rate decay, point
counts, the pretrain epochs, device and DDP settings), in one flat section. Defaults are the
reference values (reference/ganhead.md §2.5, §2.8, §2.11); ``TrainConfig.tiny()`` is the
small preset of ``pipelines/train_tiny.toml``.
"""

from typing import Literal

from pydantic import Field

from headprep.model.loss_config import Stage1LossConfig
from headprep.train.loop_config import TINY_LOOP, LoopConfig

_NC = {"cache": False}  # not part of what the run computes (device, logging, workers)


class TrainConfig(LoopConfig, Stage1LossConfig):
    """Stage-1 optimisation (and the run-wide keys of ``[train]``)."""

    stage: Literal[1, 2] = Field(
        1,
        description="1: geometry + deformer; 2: precompute, then normal + texture "
        "(needs --resume with a stage-1 or stage-2 checkpoint; settings in [stage2])",
    )
    seed: int = Field(42, description="seed of the initialisation, the batch order and the point draws")
    lr_final_frac: float = Field(
        1.0,
        ge=0.0,
        le=1.0,
        description="stage 1: cosine decay of lr to lr x this at the last step (1: constant, the reference)",
    )
    lr_decay_start: float = Field(
        0.0, ge=0.0, lt=1.0, description="stage 1: fraction of the run at constant lr before the cosine decay"
    )
    points_near: int = Field(2000, description="near-surface occupancy points per scan per step")
    points_uniform: int = Field(250, description="uniform-box occupancy points per scan per step")
    pretrain_epochs: int = Field(1, description="epochs with the bone losses on")
    flame_targets: Literal["live", "precomputed_first_epoch"] = Field(
        "live",
        description="'live': nearest canonical FLAME vertex of the current canonical points; "
        "'precomputed_first_epoch': the skin-targets stage's surface points during the pretrain epochs",
    )
    device: Literal["auto", "cpu", "cuda"] = Field(
        "auto", description="training device", json_schema_extra=_NC
    )
    num_workers: int = Field(0, description="data-loader worker processes", json_schema_extra=_NC)
    progress: bool = Field(True, description="rich progress bar on rank 0", json_schema_extra=_NC)
    ddp_timeout_min: float = Field(
        360.0,
        gt=0,
        description="torchrun: timeout of the process group's collectives and barriers in minutes "
        "(the barrier after the stage-2 precompute waits for the slowest rank; NCCL's default is 10)",
        json_schema_extra=_NC,
    )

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
            **TINY_LOOP,
            flame_weight_w=2.0,
            lr=3e-3,
            points_near=256,
            points_uniform=64,
            max_epochs=30,
            bone_points=3,
        )
