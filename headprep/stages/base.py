"""The stage protocol the runner drives.

A stage module exports ``Config`` (a :class:`~headprep.config_base.StageConfig`),
``Output`` (a frozen dataclass on :class:`~headprep.stages.output_io.StageOutput`: ``save(dir)``
/ ``load(dir)``, shapes checked), ``STAGE_VERSION`` and a pure per-scan
``run(cfg, inputs, scan, *, rng, flame) -> Output``; the registry
(:mod:`headprep.stages`) names it and turns it into a :class:`StageSpec`. ``inputs`` maps
each upstream stage name to its loaded ``Output``. A stage knows nothing of the cache, the
CLI or the console.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class StageSpec:
    """A stage as the runner drives it (:func:`headprep.stages.get_spec` builds it from the
    registry and the stage's module)."""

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
    config_cls: type | None = None  # the stage's Config: its PipelineConfig section
