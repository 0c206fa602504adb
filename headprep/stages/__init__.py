"""Pipeline stages, in order. Each module exports Config, Output, STAGE_VERSION, run, SPEC."""

import importlib

STAGE_ORDER = ("clean", "render", "landmarks", "fit-flame", "sample", "skin-targets")
_MODULES = {
    "clean": "headprep.stages.clean",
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


def with_implicit(stages: list[str], spec_of=None) -> list[str]:
    """``stages`` with the implicit stages (``StageSpec.implicit``: clean) that one of them
    depends on, directly or not, put first: ``headprep render`` cleans the scan first (a
    cached clean is a skip), as ``headprep run --until render`` does."""
    spec_of = spec_of or get_spec
    seen: set[str] = set()

    def visit(name: str) -> None:
        spec = spec_of(name)
        if spec is None or name in seen:
            return
        seen.add(name)
        for up in spec.upstream:
            visit(up)

    for s in stages:
        visit(s)
    extra = [
        s for s in STAGE_ORDER if s in seen and s not in stages and getattr(spec_of(s), "implicit", False)
    ]
    return extra + [s for s in stages if s not in extra]
