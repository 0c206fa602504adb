"""The stage registry: the one place a stage is named.

:data:`STAGES` lists the stages in order with what the command line and the runner need to
know before the stage's module is imported (name, CLI help, upstream stages, FLAME use,
which mesh it gets); the module ``headprep.stages.<config_key>`` supplies ``Config``,
``Output``, ``STAGE_VERSION`` and ``run`` (:mod:`headprep.stages.base`). From this table come
the per-stage commands (:mod:`headprep.cli`), the ``PipelineConfig`` sections
(:mod:`headprep.pipeline.config`) and the :class:`~headprep.stages.base.StageSpec` the runner
drives (:func:`get_spec`). Importing this package imports no stage (``headprep --help``
stays fast).
"""

import functools
import importlib
from dataclasses import dataclass


@dataclass(frozen=True)
class Stage:
    """A registry row."""

    name: str  # CLI command, e.g. "fit-flame"
    help: str  # the command's help line
    upstream: tuple[str, ...] = ()  # stages whose outputs `run` reads
    needs_flame: bool = False
    scan: str = "working"  # which mesh `run` gets (StageSpec.scan)
    implicit: bool = False  # run before a requested stage that depends on it (clean)

    @property
    def config_key(self) -> str:
        """Its PipelineConfig section / TOML table (and module name), e.g. "fit_flame"."""
        return self.name.replace("-", "_")


STAGES = (
    Stage(
        "clean",
        "Repair each scan (pymeshlab); a decimated working copy above clean.face_budget.",
        scan="raw",
        implicit=True,
    ),
    # render's key holds clean's; the runner passes it clean's working copy
    Stage(
        "render",
        "Render each scan: RGB (lit, unlit), depth, mask per view (normals, face ids: render.keep).",
        ("clean",),
    ),
    Stage(
        "landmarks",
        "dlib 68 landmarks on every view, lifted to exact 3D surface points and fused.",
        ("render",),
    ),
    Stage(
        "fit-flame",
        "Similarity alignment, then the FLAME shape 100 / expression 50 / pose 15 fit.",
        ("landmarks",),
        needs_flame=True,
    ),
    Stage(
        "sample",
        "Occupancy, surface colour/normal samples and 9 training views (training frame).",
        ("fit-flame",),
        needs_flame=True,
        scan="full",
    ),
    Stage(
        "skin-targets",
        "Nearest fitted-FLAME surface point of every sample (skinning targets).",
        ("sample", "fit-flame"),
        needs_flame=True,
        scan="full",
    ),
)
STAGE_ORDER = tuple(s.name for s in STAGES)
_ROWS = {s.name: s for s in STAGES}


def get_spec(name: str):
    """The StageSpec of a stage (its module imported), or None for a name not registered."""
    return _spec(name) if name in _ROWS else None


@functools.cache
def _spec(name: str):
    from headprep.stages.base import StageSpec

    row = _ROWS[name]
    module = importlib.import_module(f"headprep.stages.{row.config_key}")
    return StageSpec(
        row.name,
        row.config_key,
        module.STAGE_VERSION,
        row.upstream,
        row.needs_flame,
        module.Output,
        module.run,
        scan=row.scan,
        implicit=row.implicit,
        config_cls=module.Config,
    )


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
