"""The pydantic base of every config section (the stages', ``[flame]``, ``[run]``, training's).

One base so that every section behaves alike: unknown keys are errors, values are frozen,
and :meth:`StageConfig.semantic_dict` gives what enters cache keys (fields marked
``json_schema_extra={"cache": False}`` are left out). It sits at the bottom of the import
layers so that lower packages (``headprep.flame``'s :class:`~headprep.flame.config.FlameConfig`)
can derive from it too.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict

MAX_SEED = 2**32 - 1  # seeds are 0 .. 2**32 - 1: what numpy's and torch's generators take


class StageConfig(BaseModel):
    """Base for config sections: unknown keys are errors; fields with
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
