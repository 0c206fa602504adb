"""The training loop's settings that ``[train]`` and ``[stage2]`` both have.

The TOML sections keep these as flat keys: :class:`~headprep.train.stage1_config.TrainConfig`
and :class:`~headprep.train.stage2_config.Stage2Config` derive from :class:`LoopConfig`
(stage 2 with its own defaults of ``lr``, ``batch_size`` and ``max_epochs``), and
:func:`headprep.train.loop.run_loop` reads only these fields of either.
"""

import math

from pydantic import Field

from headprep.config_base import StageConfig

_NC = {"cache": False}  # not part of what the run computes (logging, checkpoints)

TINY_LOOP = {"batch_size": 2, "checkpoint_every": 200}
"""What the loops of both tiny presets share: 2 scans a step, a checkpoint every 200 steps."""


class LoopConfig(StageConfig):
    """Settings of the training loop shared by ``[train]`` and ``[stage2]`` (stage-1 defaults)."""

    lr: float = Field(1e-3, description="Adam learning rate")
    adam_betas: tuple[float, float] = Field((0.9, 0.999), description="Adam betas")
    grad_clip: float = Field(0.1, description="clip the global gradient norm to this (0: off)")
    batch_size: int = Field(32, description="scans per step per process")
    passes_per_epoch: int = Field(10, description="one epoch visits every scan this many times")
    max_epochs: int = Field(300, description="training length in epochs")
    max_steps: int | None = Field(None, description="stop after this many steps (overrides max_epochs)")
    log_every: int = Field(10, description="metrics CSV row every N steps", json_schema_extra=_NC)
    checkpoint_every: int = Field(1000, description="checkpoint every N steps", json_schema_extra=_NC)

    def total_steps(self, n_scans: int, world_size: int) -> int:
        """``max_steps`` if set, else ``ceil(max_epochs * steps_per_epoch)``."""
        if self.max_steps is not None:
            return self.max_steps
        return math.ceil(self.max_epochs * n_scans * self.passes_per_epoch / (self.batch_size * world_size))
