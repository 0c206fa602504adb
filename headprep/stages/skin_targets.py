"""Stage `skin_targets` (being built)."""

from headprep.stages.base import StageConfig


class Config(StageConfig):
    """skin_targets settings."""
