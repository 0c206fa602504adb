"""Which model config keys a checkpoint's weights disagree with (for E718 messages).

A checkpoint stores its run config next to its weights; when the two disagree (a config
edited or swapped after training, weights of a reference-size run under a tiny config)
the model built from the config cannot take the weights. :func:`weight_config_diff`
reads the sizes the weights imply (code dimensions, MLP widths and depths, generator
channels, FLAME vertex / basis counts) and lists the config keys whose values differ,
e.g. ``model.geometry.width: weights 64, config 256``. Tensors it cannot attribute to a
key are listed by name and shape.
"""

import re

import torch

# state-dict prefix -> config section of its sizes (longest prefix first)
MLP_SECTIONS = {
    "coarse.occupancy.mlp.": "model.geometry",
    "coarse.deformer.skinning.mlp.": "model.skinning",
    "coarse.deformer.shape_removal.mlp.": "model.shape_removal",
    "normal.mlp.": "model.normal",
    "texture.mlp.": "model.texture",
}
CODE_KEYS = {
    "coarse.z_shape.weight": "model.dim_shape",
    "z_detail.weight": "model.dim_detail",
    "z_color.weight": "model.dim_color",
}
_LAYER = re.compile(r"layers\.(\d+)\.")


def _mlp_sizes(sd: dict[str, torch.Tensor], prefix: str) -> dict[str, int]:
    """width (first layer's outputs) and depth (hidden layers) of the MLP under ``prefix``."""
    layers = {int(m.group(1)) for k in sd if k.startswith(prefix) and (m := _LAYER.search(k[len(prefix) :]))}
    if not layers or f"{prefix}layers.0.bias" not in sd:
        return {}
    return {"width": int(sd[f"{prefix}layers.0.bias"].shape[0]), "depth": len(layers) - 1}


def implied_sizes(sd: dict[str, torch.Tensor]) -> dict[str, object]:
    """Config keys (dotted) -> the value the weights in ``sd`` imply."""
    out: dict[str, object] = {}
    for name, key in CODE_KEYS.items():
        if name in sd:
            out[key] = int(sd[name].shape[1])
    for prefix, section in MLP_SECTIONS.items():
        for k, v in _mlp_sizes(sd, prefix).items():
            out[f"{section}.{k}"] = v
    const = sd.get("coarse.occupancy.generator.const")
    if const is not None:
        out["model.generator.const_channels"] = int(const.shape[1])
        out["model.generator.const_size"] = tuple(int(x) for x in const.shape[2:])
        convs = sorted(
            (int(k.split(".")[-2]), int(v.shape[0]))
            for k, v in sd.items()
            if k.startswith("coarse.occupancy.generator.convs.") and k.endswith(".weight")
        )
        out["model.generator.channels"] = tuple(c for _, c in convs)
    if "coarse.deformer.skinning.blend_head.weight" in sd:
        out["model.skinning (blend head outputs)"] = int(
            sd["coarse.deformer.skinning.blend_head.weight"].shape[0]
        )
    if "coarse.flame6.weights" in sd:
        out["flame (vertices)"] = int(sd["coarse.flame6.weights"].shape[0])
    if "coarse.flame6.exprdirs_v" in sd:
        out["flame (expression components)"] = int(sd["coarse.flame6.exprdirs_v"].shape[-1])
    return out


def weight_config_diff(ckpt_sd: dict[str, torch.Tensor], model_sd: dict[str, torch.Tensor]) -> list[str]:
    """Lines ``key: weights A, config B`` for every size the checkpoint's weights and the model
    built from the config disagree on; then any other tensor whose shape differs or that only
    one side has (at most 5 of those)."""
    a, b = implied_sizes(ckpt_sd), implied_sizes(model_sd)
    lines = [f"{k}: weights {a[k]}, config {b[k]}" for k in a if k in b and a[k] != b[k]]
    explained = {p for p in MLP_SECTIONS if any(line.startswith(MLP_SECTIONS[p]) for line in lines)}
    other = []
    for k in sorted(set(ckpt_sd) | set(model_sd)):
        if any(k.startswith(p) for p in explained):
            continue
        if k not in model_sd:
            other.append(f"{k}: only in the checkpoint")
        elif k not in ckpt_sd:
            other.append(f"{k}: missing from the checkpoint")
        elif tuple(ckpt_sd[k].shape) != tuple(model_sd[k].shape):
            other.append(f"{k}: weights {tuple(ckpt_sd[k].shape)}, config {tuple(model_sd[k].shape)}")
    if not lines:
        return other[:5] + ([f"... {len(other) - 5} more tensors"] if len(other) > 5 else [])
    return lines
