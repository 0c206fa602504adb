"""Pipeline stages, in order. Each module exports Config, Output, STAGE_VERSION, run, SPEC."""

import importlib

STAGE_ORDER = ("render", "landmarks", "fit-flame", "sample", "skin-targets")
_MODULES = {
    "render": "headprep.stages.render",
    "landmarks": "headprep.stages.landmarks",
    "fit-flame": "headprep.stages.fit_flame",
    "sample": "headprep.stages.sample",
    "skin-targets": "headprep.stages.skin_targets",
}


def get_spec(name: str):
    """The StageSpec of a stage, or None while the stage is not built yet."""
    module = importlib.import_module(_MODULES[name])
    return getattr(module, "SPEC", None)


def built_stages() -> list[str]:
    return [s for s in STAGE_ORDER if get_spec(s) is not None]
