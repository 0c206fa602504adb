"""The stage protocol the runner drives.

A stage module exports ``Config`` (pydantic, ``extra="forbid"``), ``Output`` (a frozen
dataclass with ``save(dir)`` / ``load(dir)``), ``STAGE_VERSION`` and a pure per-scan
``run(cfg, inputs, scan, *, rng, flame) -> Output``, and registers a :class:`StageSpec` as
``SPEC``. ``inputs`` maps each upstream stage name to its loaded ``Output``. A stage knows
nothing of the cache, the CLI or the console.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from pydantic import BaseModel, ConfigDict


class StageConfig(BaseModel):
    """Base for stage configs: unknown keys are errors; fields with
    ``json_schema_extra={"cache": False}`` are left out of cache keys."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    def semantic_dict(self) -> dict:
        out = {}
        for name, finfo in type(self).model_fields.items():
            extra = finfo.json_schema_extra or {}
            if isinstance(extra, dict) and extra.get("cache") is False:
                continue
            value = getattr(self, name)
            out[name] = value.semantic_dict() if isinstance(value, StageConfig) else _plain(value)
        return out


def _plain(v):
    if isinstance(v, BaseModel):
        return v.model_dump(mode="json")
    if isinstance(v, tuple | list):
        return [_plain(x) for x in v]
    return v


@dataclass(frozen=True)
class StageSpec:
    """Registry entry of a stage."""

    name: str  # CLI name, e.g. "fit-flame"
    config_key: str  # PipelineConfig field, e.g. "fit_flame"
    version: int  # STAGE_VERSION: bump when the algorithm changes
    upstream: tuple[str, ...]  # stage names whose outputs `run` reads
    needs_flame: bool
    output_cls: type
    run: Callable
    # which mesh `run` gets (headprep.stages.clean.scan_for): "working" (the decimated copy
    # above clean.face_budget: render, landmarks, fit-flame), "full" (the full-resolution
    # cleaned scan: sample, skin-targets) or "raw" (the manifest's file: clean itself)
    scan: str = "working"
    implicit: bool = False  # run before a requested stage that depends on it (clean)
