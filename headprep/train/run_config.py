"""The training-run file: ``[model]``, ``[train]``, ``[data]``, ``[flame]`` and ``[stage2]`` TOML sections.

Presets live in ``pipelines/train_tiny.toml``, ``pipelines/train_reference.toml`` and
``pipelines/train_reference_code.toml`` (the authors' code's objective); any
key can be overridden with ``--set train.lr=5e-4`` style strings (JSON values with a
string fallback, as the pipeline config). Unknown keys are E401, bad values E402.
:func:`dump_toml` writes the resolved config into each run folder (``config.toml``).
"""

import json
from pathlib import Path
from typing import Literal

from pydantic import Field

from headprep.config_base import StageConfig
from headprep.flame.config import FlameConfig
from headprep.model.config import ModelConfig
from headprep.pipeline.config import load_toml_config
from headprep.train.stage1_config import TrainConfig
from headprep.train.stage2_config import Stage2Config


class DataConfig(StageConfig):
    """Where the training scans come from."""

    source: Literal["synthetic", "cache"] = Field(
        "cache",
        description="'cache': the sample / skin-targets stage outputs; 'synthetic': posed scans "
        "of the FLAME model generated in memory (tests, smoke runs)",
    )
    cache_dir: str = Field("headprep-cache", description="stage cache folder (source = 'cache')")
    manifest: str = Field("manifest.csv", description="manifest of the scans to train on (source = 'cache')")
    root: str = Field(
        "",
        description="dataset root, as --root of the pipeline commands: needed when the manifest's "
        "#root= line lies outside the manifest's folder (empty: the manifest's folder)",
        json_schema_extra={"cache": False},
    )
    pipeline: str = Field(
        "",
        description="pipeline TOML the cache was built with: exact stage keys; "
        "empty = each scan's most recent sample / fit-flame / skin-targets output",
    )
    splits: tuple[str, ...] = Field(("train",), description="manifest splits to train on (source = 'cache')")
    max_cached_scans: int = Field(
        64,
        description="lazily loaded scans kept per process (source = 'cache')",
        json_schema_extra={"cache": False},
    )
    n_scans: int = Field(4, description="synthetic scans (source = 'synthetic')")
    seed: int = Field(0, description="seed of the synthetic scans")
    n_near: int = Field(20000, description="near-surface occupancy points per synthetic scan")
    n_uniform: int = Field(20000, description="uniform occupancy points per synthetic scan")
    hair: float = Field(0.006, description="hair-cap thickness of synthetic scans (metres)")
    pose_scale: float = Field(1.0, description="scale of the synthetic scans' random poses")
    n_surface: int = Field(2000, description="surface samples (colour, normal) per synthetic scan")
    n_views: int = Field(9, description="training views per synthetic scan (stage 2; yaw 2 pi k / n)")
    view_size: int = Field(256, description="training view size in pixels (synthetic, stage 2)")


class Stage1RunConfig(StageConfig):
    """A whole stage-1 training run."""

    name: str = Field(
        "stage1", description="run name (recorded in the run folder)", json_schema_extra={"cache": False}
    )
    runs_dir: str = Field(
        "runs", description="run folders go to <runs_dir>/<timestamp>/", json_schema_extra={"cache": False}
    )
    model: ModelConfig = ModelConfig()
    train: TrainConfig = TrainConfig()
    data: DataConfig = DataConfig()
    flame: FlameConfig = FlameConfig()
    stage2: Stage2Config = Stage2Config()

    def resolved(self) -> "Stage1RunConfig":
        """This config with ``model.texture.global_orient`` set (unset: ``stage2.objective``
        decides), so that run folders and checkpoints hold the value T was trained with."""
        tex = self.model.texture
        if tex.global_orient is not None:
            return self
        on = self.stage2.switches().texture_global_orient
        model = self.model.model_copy(update={"texture": tex.model_copy(update={"global_orient": on})})
        return self.model_copy(update={"model": model})

    @classmethod
    def tiny(cls) -> "Stage1RunConfig":
        """The ``tiny`` preset (what ``pipelines/train_tiny.toml`` holds)."""
        return cls(
            name="tiny",
            model=ModelConfig.tiny(),
            train=TrainConfig.tiny(),
            data=DataConfig(
                source="synthetic", n_scans=2, n_near=4000, n_uniform=4000, n_views=3, view_size=64
            ),
            stage2=Stage2Config.tiny(),
        )


def load_train_config(
    path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()
) -> Stage1RunConfig:
    """Read a training TOML (or the defaults) and apply ``--set`` overrides (E401 / E402)."""
    return load_toml_config(
        Stage1RunConfig,
        path,
        overrides,
        what="training config",
        hint="pass pipelines/train_tiny.toml or pipelines/train_reference.toml",
    )


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dump_toml(data: dict, prefix: str = "") -> str:
    """Nested dict of scalars / lists -> TOML text (``None`` values are left out)."""
    lines, tables = [], []
    for k, v in data.items():
        if isinstance(v, dict):
            tables.append((k, v))
        elif v is not None:
            lines.append(f"{k} = {_toml_value(v)}")
    out = []
    if lines:
        if prefix:
            out.append(f"[{prefix}]")
        out += lines
        out.append("")
    for k, v in tables:
        out.append(dump_toml(v, f"{prefix}.{k}" if prefix else k))
    return "\n".join(out)
