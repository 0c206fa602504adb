"""Stage `landmarks` (being built)."""

from headprep.stages.base import StageConfig


class Config(StageConfig):
    """landmarks settings."""
