"""What a FLAME fit of one scan returns: the fitted parameters, the mesh, its errors and flags.

The fit library (:func:`headprep.fit.pipeline.fit_flame_to_scan`, and the GANHead pkl import
:func:`headprep.fit.ganhead_params.fit_from_ganhead`) returns a :class:`FitResult`; the
``fit-flame`` stage turns it into its stored ``Output`` (``headprep.stages.fit_flame``). The
library knows nothing of the stage contract (cache, versions, files).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# flags that mark a fit as untrustworthy (the others, e.g. a corrected unit, are notes)
IMPLAUSIBLE = (
    "lmk_rms_high",
    "s2m_median_high",
    "s2m_p90_high",
    "betas_extreme",
    "expression_extreme",
    "pose_extreme",
    "low_face_coverage",
    "no_face_pairs",
)


@dataclass(frozen=True)
class FitErrors:
    """How far the fit lies from its scan, in millimetres of the FLAME frame (NaN: not measured)."""

    lmk_residual_mm: np.ndarray  # (68,) fitted-to-lifted landmark distances (NaN: landmark not used)
    lmk_rms_mm: float  # RMS over the landmarks the fit used
    s2m_median_mm: float  # scan-to-model median over gated scan samples on the FLAME face region
    s2m_p90_mm: float  # ... their 90th percentile
    face_coverage: float  # share of FLAME face-region vertices with scan surface nearby, [0, 1]


@dataclass(frozen=True)
class FitResult:
    """One scan's FLAME fit. Parameters and mesh live in the FLAME frame (metres, radians)."""

    params: dict[str, np.ndarray]  # FlameParams field name -> float64 values (betas, ..., transl)
    scale: float  # FLAME metres per scan unit
    T_scan_to_flame: np.ndarray  # (4, 4) similarity, scan frame (scan units) -> FLAME frame (metres)
    vertices: np.ndarray  # (V, 3) fitted FLAME mesh
    faces: np.ndarray  # (F, 3) int64 FLAME triangles
    errors: FitErrors
    iterations: tuple[int, ...]  # solver iterations per pass (empty: no solver ran)
    unit_source: str  # where the scale came from: "declared", "snapped", "corrected:<unit>", ...
    flags: tuple[str, ...]  # problems and notes found (bounds exceeded, unit corrected, ...)
    qa_image: np.ndarray | None = None  # (H, W, 3) uint8 QA picture or None
    scan_unit: str = ""  # the scan's unit ("" = not known)
    m_per_unit: float = float("nan")  # metres per scan unit of that unit (NaN = not known)

    @property
    def plausible(self) -> bool:
        """No flag of :data:`IMPLAUSIBLE`: the fit can be trusted."""
        return not any(f in IMPLAUSIBLE for f in self.flags)
