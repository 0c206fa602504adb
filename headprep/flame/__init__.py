"""FLAME: model data, pure-torch LBS, the safe loader for the real files, the stand-in."""

from headprep.flame.model import FLAME_PARENTS, FlameModel, FlameParams

__all__ = ["FLAME_PARENTS", "FlameModel", "FlameParams"]
