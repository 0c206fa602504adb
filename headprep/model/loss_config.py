"""What the model's losses need from a training TOML: weights, switches and the precision.

The ``[train]`` and ``[stage2]`` sections of a training TOML each hold two kinds of keys:
the training loop's (:class:`headprep.train.loop_config.LoopConfig`: learning rate, batch size,
steps, logging) and the model's loss settings defined here. The section classes
(:class:`headprep.train.stage1_config.TrainConfig`, :class:`headprep.train.stage2_config.Stage2Config`)
derive from both, so the TOML keys stay flat while :class:`~headprep.model.ganhead.GANHead` and
:class:`~headprep.model.ganhead_full.GANHeadFull` take only these. The objective switch fields
are built from the tables in :mod:`headprep.model.objective` (one home per switch).
"""

from typing import Literal, get_type_hints

from pydantic import Field, create_model

from headprep.config_base import StageConfig
from headprep.model.objective import (
    STAGE1,
    STAGE1_SWITCHES,
    STAGE1_VALUES,
    STAGE2,
    STAGE2_SWITCHES,
    STAGE2_VALUES,
    Objective,
    Stage1Switches,
    Stage2Switches,
    resolve,
)

_TEXTURE_SWITCH = "texture_global_orient"  # lives in [model.texture] as global_orient


def _switch_fields(record: type, names: tuple[str, ...], values: dict) -> dict:
    """pydantic field definitions of the switches ``names``: the record's type or None (unset)."""
    hints = get_type_hints(record)
    return {
        n: (hints[n] | None, Field(None, description=f"{values[n].doc}; unset: the objective's"))
        for n in names
    }


_Stage1Switches = create_model(
    "_Stage1Switches",
    __base__=StageConfig,
    **_switch_fields(Stage1Switches, STAGE1_SWITCHES, STAGE1_VALUES),
)
_STAGE2_CONFIG_SWITCHES = tuple(n for n in STAGE2_SWITCHES if n != _TEXTURE_SWITCH)
_Stage2Switches = create_model(
    "_Stage2Switches",
    __base__=StageConfig,
    **_switch_fields(Stage2Switches, _STAGE2_CONFIG_SWITCHES, STAGE2_VALUES),
)


class Stage1LossConfig(_Stage1Switches):
    """Stage-1 loss weights and switches, and the precision of the loss forward (``[train]``)."""

    lambda_occ: float = Field(1.0, description="weight of the posed-space occupancy BCE")
    lambda_flame: float = Field(1.0, description="weight of the FLAME skinning / blend-basis loss")
    lambda_disp: float = Field(10.0, description="weight of the shape-removal loss")
    lambda_reg: float = Field(1e-3, description="weight of mean(z_shape^2) (counted once)")
    lambda_bone_occ: float = Field(1.0, description="weight of the bone occupancy loss (first epochs)")
    lambda_bone_w: float = Field(10.0, description="weight of the joint skinning-weight loss (first epochs)")
    bone_points: int = Field(5, description="points per bone for the bone occupancy loss")
    bone_jitter: float = Field(
        0.1, description="std of the jitter of the bone points' positions along the bone"
    )
    flame_weight_w: float = Field(0.2, description="FLAME loss: weight of the skinning-weight term")
    flame_weight_pose: float = Field(100.0, description="FLAME loss: weight of the pose-basis term")
    flame_weight_expr: float = Field(100.0, description="FLAME loss: weight of the expression-basis term")
    flame_max_sq_dist: float = Field(0.1, description="FLAME loss uses points within this squared distance")
    objective: Objective = Field(
        "paper",
        description="stage-1 objective: 'paper' (the default) or 'reference-code' (the authors' "
        "code); sets every stage-1 switch below that is not set (table: headprep.model.losses)",
    )
    precision: Literal["fp32", "bf16"] = Field(
        "fp32",
        description="bf16 autocast of the generator and occupancy net (CUDA only; root finding stays "
        "fp32); fp32 for reproduction",
    )

    def switches(self) -> Stage1Switches:
        """The stage-1 switches: the objective's, with the explicitly set ones replaced."""
        return resolve(STAGE1, self.objective, {k: getattr(self, k) for k in STAGE1_SWITCHES})

    def flame_weights(self) -> tuple[float, float, float]:
        """(skinning weights, pose basis, expression basis) weights of the FLAME loss."""
        return self.flame_weight_w, self.flame_weight_pose, self.flame_weight_expr


class Stage2LossConfig(_Stage2Switches):
    """Stage-2 loss weights and switches (``[stage2]``)."""

    lambda_rgb_2d: float = Field(1.0, description="weight of the image RGB MSE (colours in [-1, 1])")
    lambda_normal_2d: float = Field(1.0, description="weight of the normal-map MSE (normals in [-1, 1])")
    lambda_color_3d: float = Field(1.0, description="weight of the surface colour term sum_c (c - c*)^2")
    lambda_normal_3d: float = Field(1.0, description="weight of the surface normal term 1 - cos")
    lambda_reg_detail: float = Field(1e-3, description="weight of mean(z_detail^2)")
    lambda_reg_color: float = Field(1e-3, description="weight of mean(z_color^2)")
    objective: Objective = Field(
        "paper",
        description="stage-2 objective: 'paper' (the default) or 'reference-code' (the authors' "
        "code); sets every stage-2 switch below that is not set, and model.texture.global_orient "
        "when that is not set (table: headprep.model.losses)",
    )

    def switches(self, texture_global_orient: bool | None = None) -> Stage2Switches:
        """The stage-2 switches: the objective's, with the explicitly set ones replaced
        (``texture_global_orient``: ``model.texture.global_orient``)."""
        explicit = {k: getattr(self, k, None) for k in STAGE2_SWITCHES}
        explicit[_TEXTURE_SWITCH] = texture_global_orient
        return resolve(STAGE2, self.objective, explicit)


__all__ = ["Stage1LossConfig", "Stage2LossConfig"]
