"""Pipeline configuration: pydantic models read from TOML (``pipelines/*.toml``).

Unknown keys are an error (E401) that lists the valid ones; ``--set section.key=value``
overrides are parsed as JSON with a plain-string fallback (weasel's ``_parse_override``).
Fields marked ``json_schema_extra={"cache": False}`` (workers, verbosity) do not enter
cache keys. The stage sections are those of the stage registry (:data:`headprep.stages.STAGES`),
in stage order, each the stage's ``Config``.

Every count and size has an upper bound as well as a lower one (``Field(ge=..., le=...)``):
a value past it is E402 naming the allowed range, and ``headprep config show`` prints each
key's range with its help. Seeds are 0 .. 2**32 - 1 (what numpy's and torch's generators
take everywhere). Config files are UTF-8 TOML (anything else is E402).
"""

import json
import tomllib
from pathlib import Path
from typing import Literal

from pydantic import Field, ValidationError, create_model

from headprep.config_base import MAX_SEED, StageConfig
from headprep.errors import ConfigError
from headprep.flame.config import FlameConfig
from headprep.stages import STAGES, get_spec


class RunConfig(StageConfig):
    """Run-wide settings."""

    seed: int = Field(0, ge=0, le=MAX_SEED, description="base seed; each scan and stage derives its own")
    workers: int = Field(
        1, ge=1, le=1024, description="local worker processes", json_schema_extra={"cache": False}
    )
    executor: Literal["local", "ray"] = Field("local", json_schema_extra={"cache": False})


class FitImportConfig(StageConfig):
    """Where the ``fit-flame`` outputs of the downstream stages come from
    (:mod:`headprep.export.import_fits`: ``headprep import ganhead-fits DIR``).

    A section of its own, not a field of ``[fit_flame]``: that section is the fitting
    algorithm's config and every field of it enters the key of headprep's own fits, so a
    new field there would change every cached fit's key; this one enters only the key of an
    imported fit (``source``, ``scan_frame``), never that of an own fit.
    """

    source: Literal["fit", "imported"] = Field(
        "fit",
        description="'fit': headprep's own fit-flame outputs; 'imported': the <id>_flame.pkl files "
        "of `dir`, imported with 'headprep import ganhead-fits DIR' (their key is the pkl's, "
        "not the landmarks')",
    )
    dir: str | None = Field(
        None,
        description="folder of the <id>_flame.pkl (or <id>/<id>_flame.pkl) files; relative to the "
        "current folder; only their bytes enter keys",
        json_schema_extra={"cache": False},
    )
    scan_frame: Literal["auto", "beside", "manifest"] = Field(
        "auto",
        description="which mesh a pkl describes: 'manifest': the manifest's scan file (the authors' "
        "FaceVerse fits); 'beside': the <id>.obj next to the pkl (what 'headprep export ganhead' "
        "writes), tied to the manifest's scan by its vertices; 'auto': 'beside' when that OBJ exists",
    )


def _stage_sections() -> dict:
    """One section per registered stage, in stage order: ``[<config_key>]`` holds its Config."""
    sections = {}
    for stage in STAGES:
        cls = get_spec(stage.name).config_cls
        sections[stage.config_key] = (cls, cls())
    return sections


# The whole pipeline: [run], [flame], one section per stage (headprep.stages.STAGES), [fit_import].
PipelineConfig = create_model(
    "PipelineConfig",
    __base__=StageConfig,
    __doc__="The whole pipeline.",
    __module__=__name__,
    name=(str, Field("default", json_schema_extra={"cache": False})),
    run=(RunConfig, RunConfig()),
    flame=(FlameConfig, FlameConfig()),
    **_stage_sections(),
    fit_import=(FitImportConfig, FitImportConfig()),
)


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
        try:
            raw = path.read_bytes()
        except (FileNotFoundError, IsADirectoryError, NotADirectoryError) as exc:
            raise ConfigError("E402", f"{what} file {path} not found", hint) from exc
        except OSError as exc:
            raise ConfigError("E402", f"{what} file {path}: cannot read it ({exc.strerror})", hint) from exc
        try:
            data = tomllib.loads(raw.decode("utf-8"))
        except UnicodeDecodeError as exc:
            raise ConfigError(
                "E402",
                f"{what} file {path} is not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start})",
                "save it as UTF-8 (TOML files are UTF-8)",
            ) from exc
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
        msgs = "; ".join(_error_text(model_cls, e) for e in exc.errors())
        raise ConfigError("E402", f"bad {what} value(s): {msgs}", "see 'headprep config show'") from exc


def _field_info(model_cls, loc):
    """The pydantic FieldInfo a validation error's location points at (for an item of a
    tuple field, the tuple field), or None."""
    finfo = None
    for part in loc:
        fields = getattr(model_cls, "model_fields", None)
        if not isinstance(part, str) or not fields or part not in fields:
            break
        finfo = fields[part]
        model_cls = finfo.annotation
    return finfo


def value_range(finfo) -> str:
    """A field's allowed range from its bounds: ``"64 to 4096"``, ``"> 0"``, ``"1 to 64 items"``
    ('' without bounds)."""
    b = {}
    for m in finfo.metadata:
        for attr in ("ge", "gt", "le", "lt", "min_length", "max_length"):
            if getattr(m, attr, None) is not None:
                b[attr] = getattr(m, attr)
    if "min_length" in b or "max_length" in b:
        lo, hi = b.get("min_length", 0), b.get("max_length")
        return f"{lo} to {hi} items" if hi is not None else f"at least {lo} items"
    lo = f">= {b['ge']}" if "ge" in b else f"> {b['gt']}" if "gt" in b else ""
    hi = f"<= {b['le']}" if "le" in b else f"< {b['lt']}" if "lt" in b else ""
    if "ge" in b and "le" in b:
        return f"{b['ge']} to {b['le']}"
    return " and ".join(x for x in (lo, hi) if x)


def _error_text(model_cls, e: dict) -> str:
    loc = ".".join(str(p) for p in e["loc"])
    finfo = _field_info(model_cls, e["loc"])
    rng = value_range(finfo) if finfo is not None else ""
    got = f" (got {e['input']!r})" if "input" in e and not isinstance(e["input"], dict | list) else ""
    return f"{loc}: {e['msg']}{got}" + (f"; allowed: {rng}" if rng else "")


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
            rng = value_range(finfo)
            text = finfo.description or ""
            rows.append((prefix + name, value, f"{text} [{rng}]" if rng else text))
    return rows
