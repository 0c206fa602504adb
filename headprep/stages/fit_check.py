"""Checks shared by the stages that read a fit-flame Output together with the FLAME model."""

import numpy as np

from headprep.errors import StageError


def fitted_vertices(fit, flame, scan_id: str, stage: str, code: str, topology_code: str) -> np.ndarray:
    """(V, 3) float64 fitted FLAME vertices, after checking that the stage got the FLAME
    model and that the fit has its topology (codes are the calling stage's)."""
    if flame is None:
        raise StageError(
            code,
            f"scan {scan_id!r}: {stage} needs the FLAME model",
            "the runner passes it (SPEC.needs_flame); check flame.source in the config",
        )
    vertices = np.asarray(fit.vertices, dtype=np.float64)
    if vertices.shape != (flame.n_vertices, 3):
        raise StageError(
            topology_code,
            f"scan {scan_id!r}: fit-flame vertices {vertices.shape} do not match "
            f"FLAME model {flame.name!r} ({flame.n_vertices} vertices)",
            "re-run 'headprep fit-flame' with the same flame settings",
        )
    return vertices
