"""Stage ``render`` (being built)."""

from pydantic import Field

from headprep.stages.base import StageConfig


class Config(StageConfig):
    """Render settings."""

    image_size: int = Field(512, description="square image size in pixels")
