"""Stage `sample` (being built)."""

from headprep.stages.base import StageConfig


class Config(StageConfig):
    """sample settings."""
