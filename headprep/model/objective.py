"""The training objective's switches: ``"paper"`` (the default) or ``"reference-code"``.

Each stage has an ``objective`` (``train.objective``, ``stage2.objective``) that gives every
switch of that stage its value; a switch set explicitly in the TOML (or with ``--set``)
overrides it. The switches, what the paper and the authors' code do, and why the default
is what it is: the table in :mod:`headprep.model.losses`. This module holds only the values
(no torch), so the configs can import it.

Each switch is written once, in :data:`STAGE1_VALUES` / :data:`STAGE2_VALUES`: its value under
``"paper"`` and under ``"reference-code"``, and the sentence its config field shows. The
resolved records (:data:`STAGE1`, :data:`STAGE2`) and the config fields
(:mod:`headprep.model.loss_config`) are built from these tables.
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


@dataclass(frozen=True)
class SwitchValues:
    """One switch: its value under each objective and what it selects (its config field's text)."""

    paper: object
    code: object
    doc: str


_S = SwitchValues
STAGE1_VALUES: dict[str, SwitchValues] = {
    "shape_reg_count": _S(
        1, 2, "mean(z_shape^2) enters the total this many times (paper 1; code 2: reg_shape + reg_lbs)"
    ),
    "occ_average": _S(
        "rooted_per_scan",
        "all_points",
        "occupancy BCE averaged over the points with a root, per scan ('rooted_per_scan'), "
        "or over all points (code; no-root points carry the constant logit -1000)",
    ),
    "flame_nn_points": _S(
        "canonical",
        "neutral",
        "FLAME-loss nearest vertex (shaped canonical FLAME mesh) of the canonical point x_c "
        "or of the shape-neutral x_n = D(x_c) (code)",
    ),
    "flame_grad": _S(
        "skinning",
        "deformer",
        "FLAME loss trains C only (input detached), or also D and the root through x_n (code)",
    ),
    "flame_average": _S(
        "rooted_per_scan",
        "near_pooled",
        "FLAME loss over near points with a root, per scan, or over all near points pooled over the batch",
    ),
    "bone_occ_points": _S(
        "neutral",
        "through_shape_removal",
        "bone-occupancy points on the zero-identity skeleton go to G as they are, or "
        "through D with the scan's betas first (code)",
    ),
    "joint_weight_points": _S(
        "midpoints",
        "child_joints",
        "parent one-hot weight targets at the bone midpoints, or at the child joints (code: two targets)",
    ),
}
STAGE2_VALUES: dict[str, SwitchValues] = {
    "image_average": _S(
        "supervised_pixels",
        "whole_image",
        "image MSEs averaged over the supervised pixels, or over the whole S x S image "
        "(code; unsupervised pixels count 0)",
    ),
    "surface_average": _S(
        "rooted",
        "all_points",
        "surface normal / colour terms averaged over the samples whose root converged, or over all (code)",
    ),
    "surface_color_norm": _S(
        "none",
        "minmax_per_scan",
        "surface-sample colour targets as stored, or min-max normalised per scan over all channels "
        "(code) before the map to [-1, 1]",
    ),
    "texture_global_orient": _S(False, True, "model.texture.global_orient: feed T the global head rotation"),
}


def _tables(record: type, values: dict[str, SwitchValues]) -> dict:
    return {
        "paper": record(**{k: v.paper for k, v in values.items()}),
        "reference-code": record(**{k: v.code for k, v in values.items()}),
    }


STAGE1: dict[str, Stage1Switches] = _tables(Stage1Switches, STAGE1_VALUES)
STAGE2: dict[str, Stage2Switches] = _tables(Stage2Switches, STAGE2_VALUES)

STAGE1_SWITCHES: tuple[str, ...] = tuple(f.name for f in fields(Stage1Switches))
STAGE2_SWITCHES: tuple[str, ...] = tuple(f.name for f in fields(Stage2Switches))


def resolve(table: dict, objective: str, explicit: dict) -> Stage1Switches | Stage2Switches:
    """The objective's switches with the explicitly set ones (values not None) replaced."""
    return replace(table[objective], **{k: v for k, v in explicit.items() if v is not None})


__all__ = [
    "OBJECTIVES",
    "STAGE1",
    "STAGE1_SWITCHES",
    "STAGE1_VALUES",
    "STAGE2",
    "STAGE2_SWITCHES",
    "STAGE2_VALUES",
    "Objective",
    "Stage1Switches",
    "Stage2Switches",
    "SwitchValues",
    "resolve",
]
