"""The ``[flame]`` config section: which FLAME model the stages, training and export use.

Read by :mod:`headprep.flame.source` (``get_flame(cfg)``); part of the pipeline and training
configs (:class:`headprep.pipeline.config.PipelineConfig`, ``headprep.train.run_config``).
:func:`standin_notice` (the stand-in line every command prints) lives here, not in
``flame.source``: a run's coordinator prints it and must not import torch.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

from pydantic import Field

from headprep.config_base import MAX_SEED, StageConfig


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
    standin_seed: int = Field(0, ge=0, le=MAX_SEED, description="seed of the stand-in model")

    def resolved_dir(self) -> Path | None:
        d = self.dir or os.environ.get("HEADPREP_FLAME_DIR")
        return Path(d) if d else None


def standin_notice(cfg: FlameConfig, name: str | None = None) -> str:
    """The one line that says the seeded stand-in is in use and how to use the real files."""
    name = name or f"standin-seed{cfg.standin_seed}"
    files = ", ".join(f for f in (cfg.model_file, cfg.embedding_file, cfg.masks_file) if f)
    return (
        f"note: FLAME is the seeded stand-in model {name!r}, not the real FLAME (fits are for tests and "
        f'the demo only); for the real model set flame.source = "files" and flame.dir (or '
        f"HEADPREP_FLAME_DIR) to a folder with {files} (README, 'FLAME files')"
    )
