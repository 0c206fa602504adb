"""Stage `fit_flame` (being built)."""

from headprep.stages.base import StageConfig


class Config(StageConfig):
    """fit_flame settings."""
