"""Pipeline configuration: pydantic models read from TOML (``pipelines/*.toml``).

Unknown keys are an error (E401) that lists the valid ones; ``--set section.key=value``
overrides are parsed as JSON with a plain-string fallback (weasel's ``_parse_override``).
Fields marked ``json_schema_extra={"cache": False}`` (workers, verbosity) do not enter
cache keys.
"""

import json
import os
import tomllib
from pathlib import Path
from typing import Literal

from pydantic import Field, ValidationError

from headprep.errors import ConfigError
from headprep.stages import fit_flame as _fit
from headprep.stages import landmarks as _lmk
from headprep.stages import render as _render
from headprep.stages import sample as _sample
from headprep.stages import skin_targets as _skin
from headprep.stages.base import StageConfig


class RunConfig(StageConfig):
    """Run-wide settings."""

    seed: int = Field(0, description="base seed; each scan and stage derives its own")
    workers: int = Field(1, description="local worker processes", json_schema_extra={"cache": False})
    executor: Literal["local", "ray"] = Field("local", json_schema_extra={"cache": False})


class FlameConfig(StageConfig):
    """Which FLAME model to use."""

    source: Literal["standin", "files"] = Field(
        "standin",
        description="'files' reads the real FLAME files from `dir`; 'standin' builds "
        "the seeded FLAME-format stand-in (tests, demo)",
    )
    dir: str | None = Field(None, description="folder of the FLAME files (else $HEADPREP_FLAME_DIR)")
    model_file: str = Field("generic_model.pkl", description="FLAME 2020 generic_model.pkl or flame2023.pkl")
    embedding_file: str = Field(
        "flame_static_embedding_68.pkl",
        description="TF_FLAME 68-point static embedding or DECA landmark_embedding.npy",
    )
    masks_file: str = Field("FLAME_masks.pkl", description="region masks (optional but recommended)")
    standin_seed: int = Field(0, description="seed of the stand-in model")

    def resolved_dir(self) -> Path | None:
        d = self.dir or os.environ.get("HEADPREP_FLAME_DIR")
        return Path(d) if d else None


class PipelineConfig(StageConfig):
    """The whole pipeline."""

    name: str = Field("default", json_schema_extra={"cache": False})
    run: RunConfig = RunConfig()
    flame: FlameConfig = FlameConfig()
    render: _render.Config = _render.Config()
    landmarks: _lmk.Config = _lmk.Config()
    fit_flame: _fit.Config = _fit.Config()
    sample: _sample.Config = _sample.Config()
    skin_targets: _skin.Config = _skin.Config()


def _valid_keys(model_cls, prefix: str = "") -> list[str]:
    keys = []
    for name, finfo in model_cls.model_fields.items():
        ann = finfo.annotation
        if isinstance(ann, type) and issubclass(ann, StageConfig):
            keys += _valid_keys(ann, f"{prefix}{name}.")
        else:
            keys.append(prefix + name)
    return keys


def parse_override(text: str) -> tuple[list[str], object]:
    """``"sample.num_surface=1000"`` -> (["sample", "num_surface"], 1000)."""
    if "=" not in text:
        raise ConfigError("E402", f"--set {text!r}: expected key=value", "e.g. --set render.image_size=256")
    key, raw = text.split("=", 1)
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return key.strip().replace("-", "_").split("."), value


def load_toml_config(
    model_cls,
    path: str | Path | None = None,
    overrides: list[str] | tuple[str, ...] = (),
    *,
    what: str = "config",
    hint: str = "pass one of pipelines/*.toml",
):
    """Read a TOML file (or the defaults) into ``model_cls`` and apply ``--set`` overrides.

    Unknown keys are E401 listing the valid ones; bad values and unreadable files are E402.
    Shared by the pipeline config and the training configs (``headprep.train.run_config``).
    """
    data: dict = {}
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError("E402", f"{what} file {path} not found", hint)
        try:
            data = tomllib.loads(path.read_text())
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError("E402", f"{what} file {path}: {exc}", "fix the TOML syntax") from exc
    for text in overrides:
        keys, value = parse_override(text)
        node = data
        for k in keys[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise ConfigError("E402", f"--set {text!r}: {k} is not a section", "")
        node[keys[-1]] = value
    try:
        return model_cls.model_validate(data)
    except ValidationError as exc:
        unknown = [".".join(str(p) for p in e["loc"]) for e in exc.errors() if e["type"] == "extra_forbidden"]
        if unknown:
            valid = ", ".join(_valid_keys(model_cls))
            raise ConfigError(
                "E401",
                f"unknown {what} key(s): {', '.join(unknown)} (in {path or '--set'})",
                f"valid keys: {valid}",
            ) from exc
        msgs = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors())
        raise ConfigError("E402", f"bad {what} value(s): {msgs}", "see 'headprep config show'") from exc


def load_config(
    path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()
) -> PipelineConfig:
    """Read a pipeline preset (or the defaults) and apply ``--set`` overrides."""
    return load_toml_config(PipelineConfig, path, overrides)


def describe(cfg: StageConfig, prefix: str = "") -> list[tuple[str, object, str]]:
    """(key, value, help) rows for ``headprep config show``."""
    rows = []
    for name, finfo in type(cfg).model_fields.items():
        value = getattr(cfg, name)
        if isinstance(value, StageConfig):
            rows += describe(value, f"{prefix}{name}.")
        else:
            rows.append((prefix + name, value, finfo.description or ""))
    return rows
