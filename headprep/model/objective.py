"""The training objective's switches: ``"paper"`` (the default) or ``"reference-code"``.

Each stage has an ``objective`` (``train.objective``, ``stage2.objective``) that gives every
switch of that stage its value; a switch set explicitly in the TOML (or with ``--set``)
overrides it. The switches, what the paper and the authors' code do, and why the default
is what it is: the table in :mod:`headprep.model.losses`. This module holds only the values
(no torch), so the configs can import it.
"""

from dataclasses import dataclass, fields, replace
from typing import Literal

Objective = Literal["paper", "reference-code"]
OBJECTIVES: tuple[str, ...] = ("paper", "reference-code")


@dataclass(frozen=True)
class Stage1Switches:
    """Resolved stage-1 switches (see the table in :mod:`headprep.model.losses`)."""

    shape_reg_count: Literal[1, 2]
    occ_average: Literal["rooted_per_scan", "all_points"]
    flame_nn_points: Literal["canonical", "neutral"]
    flame_grad: Literal["skinning", "deformer"]
    flame_average: Literal["rooted_per_scan", "near_pooled"]
    bone_occ_points: Literal["neutral", "through_shape_removal"]
    joint_weight_points: Literal["midpoints", "child_joints"]


@dataclass(frozen=True)
class Stage2Switches:
    """Resolved stage-2 switches (``texture_global_orient`` is ``model.texture.global_orient``)."""

    image_average: Literal["supervised_pixels", "whole_image"]
    surface_average: Literal["rooted", "all_points"]
    surface_color_norm: Literal["none", "minmax_per_scan"]
    texture_global_orient: bool


STAGE1: dict[str, Stage1Switches] = {
    "paper": Stage1Switches(
        shape_reg_count=1,
        occ_average="rooted_per_scan",
        flame_nn_points="canonical",
        flame_grad="skinning",
        flame_average="rooted_per_scan",
        bone_occ_points="neutral",
        joint_weight_points="midpoints",
    ),
    "reference-code": Stage1Switches(
        shape_reg_count=2,
        occ_average="all_points",
        flame_nn_points="neutral",
        flame_grad="deformer",
        flame_average="near_pooled",
        bone_occ_points="through_shape_removal",
        joint_weight_points="child_joints",
    ),
}

STAGE2: dict[str, Stage2Switches] = {
    "paper": Stage2Switches(
        image_average="supervised_pixels",
        surface_average="rooted",
        surface_color_norm="none",
        texture_global_orient=False,
    ),
    "reference-code": Stage2Switches(
        image_average="whole_image",
        surface_average="all_points",
        surface_color_norm="minmax_per_scan",
        texture_global_orient=True,
    ),
}

STAGE1_SWITCHES: tuple[str, ...] = tuple(f.name for f in fields(Stage1Switches))
STAGE2_SWITCHES: tuple[str, ...] = tuple(f.name for f in fields(Stage2Switches))


def resolve(table: dict, objective: str, explicit: dict) -> Stage1Switches | Stage2Switches:
    """The objective's switches with the explicitly set ones (values not None) replaced."""
    return replace(table[objective], **{k: v for k, v in explicit.items() if v is not None})


__all__ = [
    "OBJECTIVES",
    "STAGE1",
    "STAGE1_SWITCHES",
    "STAGE2",
    "STAGE2_SWITCHES",
    "Objective",
    "Stage1Switches",
    "Stage2Switches",
    "resolve",
]
