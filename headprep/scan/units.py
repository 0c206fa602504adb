"""The scan's unit: declared in the manifest, or found from the face (``unit = "auto"``).

A scan file carries numbers, not metres. The manifest may declare the unit (``mm``,
``cm``, ``dm``, ``m``, ``in``) or leave it to headprep (``auto``, the default). Either way
the landmarks stage measures the face: the outer inter-ocular distance (iBUG 36-45, the
outer eye corners, lifted onto the scan) against an anthropometric prior gives an estimate
of metres per scan unit,

    estimate = IOD_PRIOR_M / iod_in_scan_units.

Prior: adult biocular width (exocanthion-exocanthion) 88 mm, standard deviation 5 mm
(Farkas' norms: about 87 mm in women and 91 mm in men, SD 3-4 mm each; 5 mm covers both
and the detector's eye-corner placement). The six demo heads measure 82.5-91.0 mm.

The estimate is then **snapped** to the common unit within ``UNIT_TOL`` (30 % relative,
about 5 SD of the prior; the closest two units, cm and inch, are a factor 2.54 apart, so
at most one unit can be within 30 %), or **kept** as the estimated scale when no unit is
that close (a scan exported at an arbitrary scale). A declared unit is kept when the
estimate agrees with it within the tolerance; when it does not, the nearest unit (or the
estimate) is used and the scan is flagged ``unit_disagrees`` (a warning, not a silent
success, and never a silent failure either: a mm scan declared ``m`` is fitted in mm).

Sources recorded in the outputs: ``declared`` (the manifest's unit, confirmed by the face),
``snapped`` (auto, or a declared unit that disagreed: the nearest common unit),
``estimated`` (no common unit fits: metres per unit = the estimate itself; flagged
``scale_estimated``), ``unchecked`` (a declared unit where the eye corners could not be
lifted to check it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

UNIT_TO_M = {"m": 1.0, "dm": 0.1, "cm": 0.01, "mm": 0.001, "in": 0.0254}
DECLARABLE = (*UNIT_TO_M, "auto")
ESTIMATED = "est"  # unit name of a scan whose metres-per-unit is the estimate itself
IOD_PRIOR_M = 0.088  # outer inter-ocular distance of an adult face (m); SD 5 mm (module docstring)
UNIT_TOL = 0.30  # relative disagreement still accepted as the same unit


@dataclass(frozen=True)
class UnitChoice:
    """The unit a scan is processed in, and why."""

    unit: str  # a UNIT_TO_M key, or ESTIMATED
    m_per_unit: float  # metres per scan unit
    source: str  # "declared" | "snapped" | "estimated" | "unchecked"
    declared: str  # the manifest's unit ("auto" when not declared)
    estimate: float  # metres per unit from the face (NaN when it could not be measured)

    @property
    def flags(self) -> tuple[str, ...]:
        out = []
        if self.declared != "auto" and self.source in ("snapped", "estimated"):
            out.append(f"unit_disagrees:{self.declared}->{self.unit}")
        if self.source == "estimated":
            out.append("scale_estimated")
        if self.source == "unchecked":
            out.append("unit_unchecked")
        return tuple(out)

    def describe(self) -> str:
        est = f"{self.estimate:.4g} m/unit" if math.isfinite(self.estimate) else "not measured"
        return f"unit {self.unit} ({self.source}; declared {self.declared}; face estimate {est})"

    def as_dict(self) -> dict:
        return {
            "unit": self.unit,
            "m_per_unit": self.m_per_unit,
            "source": self.source,
            "declared": self.declared,
            "estimate": self.estimate if math.isfinite(self.estimate) else None,
        }


def nearest_unit(m_per_unit: float, tol: float = UNIT_TOL) -> str | None:
    """The common unit within ``tol`` (relative) of ``m_per_unit``, or None."""
    best = min(UNIT_TO_M, key=lambda u: abs(math.log(m_per_unit / UNIT_TO_M[u])))
    return best if abs(math.log(m_per_unit / UNIT_TO_M[best])) <= math.log1p(tol) else None


def resolve(declared: str, iod_units: float, tol: float = UNIT_TOL) -> UnitChoice | None:
    """Choose the unit from the declared one and the measured inter-ocular distance (scan
    units; NaN when not measured). None when ``declared`` is ``auto`` and nothing was
    measured (the caller raises its coded error)."""
    est = IOD_PRIOR_M / iod_units if np.isfinite(iod_units) and iod_units > 0 else float("nan")
    if not math.isfinite(est):
        if declared == "auto":
            return None
        return UnitChoice(declared, UNIT_TO_M[declared], "unchecked", declared, est)
    if declared != "auto" and abs(math.log(est / UNIT_TO_M[declared])) <= math.log1p(tol):
        return UnitChoice(declared, UNIT_TO_M[declared], "declared", declared, est)
    snap = nearest_unit(est, tol)
    if snap is not None:
        return UnitChoice(snap, UNIT_TO_M[snap], "snapped", declared, est)
    return UnitChoice(ESTIMATED, est, "estimated", declared, est)


def iod_from_lifts(points: np.ndarray, ok: np.ndarray) -> float:
    """Median over views of |p36 - p45| of the per-view lifts ((V, 68, 3), ok (V, 68)); NaN
    when no view lifted both outer eye corners."""
    both = ok[:, 36] & ok[:, 45]
    if not both.any():
        return float("nan")
    return float(np.median(np.linalg.norm(points[both, 36] - points[both, 45], axis=1)))
