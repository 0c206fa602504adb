"""Stage ``skin-targets``: nearest point on the fitted FLAME surface for every sample point.

For every occupancy and surface point of the ``sample`` stage (training frame) this finds
the exact nearest point on the **posed, fitted** FLAME mesh in the same frame
(``apply(sample.T_flame_to_train, fit.vertices)``, faces ``flame.faces``): its face id,
barycentrics and distance (libigl AABB tree, :mod:`headprep.geometry.closest`).

Only (face id, barycentrics, distance) are stored; skinning weights (5), pose correctives
(36 x 3) and expression bases (50 x 3) are gathered from the FLAME model at load time with
:func:`gather` (dense they would be 200k x 263 floats, about 200 MB a scan).

Storage (issue 16, deflated ``artifact.npz``): face ids as uint16 (FLAME has fewer than 65,536
faces; int32 otherwise), exact; barycentrics on a 1/65535 grid (the first two weights, the
third the remainder: >= 0, sum 1, error <= 7.7e-6 on the first two, <= 2.6e-5 on the third);
distances as float16 (relative error <= 2^-11); see :data:`headprep.tolerances.STORE`.

Error codes: E671 no FLAME model / fit and model disagree; E672 targets do not match the
FLAME model given to :func:`gather`.
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np
from jaxtyping import Float32, Int32

from headprep.artifacts import dequantize_unit_bary, quantize_unit_bary
from headprep.config_base import StageConfig
from headprep.errors import ContractError, StageError
from headprep.geometry.closest import ClosestPointQuery
from headprep.geometry.frames import TRAIN_SCALE, apply
from headprep.scan.load import Scan
from headprep.stages.fit_check import fitted_vertices
from headprep.stages.output_io import StageOutput

LOG = logging.getLogger("headprep")
STAGE_VERSION = 2  # 2: compact storage
BARY_SUM_TOL = 1e-5  # stored float32 barycentrics sum to 1 within this
GATHER_CHUNK = 8192  # rows per block in gather()


class Config(StageConfig):
    """skin-targets settings. The computation has no tunables (exact nearest points); the
    config exists for the stage protocol and future options."""


def faces_sha256(faces: np.ndarray) -> str:
    """Fingerprint of a FLAME topology (int64 faces), stored with the targets."""
    return hashlib.sha256(np.ascontiguousarray(faces, dtype=np.int64).tobytes()).hexdigest()


@dataclass(frozen=True)
class PointTargets:
    """Nearest points on the fitted FLAME surface of one point set."""

    face_ids: np.ndarray  # (N,) int32 FLAME face of the nearest point
    bary: np.ndarray  # (N, 3) float32 barycentrics of the nearest point on that face
    dist: np.ndarray  # (N,) float32 distance to it, training units


@dataclass(frozen=True)
class Output(StageOutput):
    """Skinning targets of one scan (rows follow the sample stage's point order)."""

    STAGE: ClassVar[str] = "skin-targets"
    VERSION: ClassVar[int] = 2
    VERSION_KEY: ClassVar[str] = "VERSION"
    READS: ClassVar[tuple[int, ...]] = (1,)  # 1: arrays as computed
    NPZ: ClassVar[dict] = {"compress": True}

    occ_face_ids: Int32[np.ndarray, " n"]  # FLAME face nearest to sample.occ_points[i]
    occ_bary: Float32[np.ndarray, "n 3"]  # barycentrics of the nearest point (sum 1, >= 0)
    occ_dist: Float32[np.ndarray, " n"]  # distance, training units (posed FLAME, training frame)
    surf_face_ids: Int32[np.ndarray, " m"]  # FLAME face nearest to sample.surf_points[i]
    surf_bary: Float32[np.ndarray, "m 3"]
    surf_dist: Float32[np.ndarray, " m"]  # training units
    flame_name: str  # FLAME model the targets refer to
    flame_faces_sha256: str  # its topology fingerprint (faces_sha256)
    n_flame_faces: int
    frame: str = "training (FLAME6); nearest points on the posed fitted FLAME mesh"

    def check(self) -> None:
        for prefix in ("occ", "surf"):
            fid, bary, dist = (getattr(self, f"{prefix}_{s}") for s in ("face_ids", "bary", "dist"))
            n = len(fid)
            if n and (fid.min() < 0 or fid.max() >= self.n_flame_faces):
                raise ContractError(
                    f"skin-targets Output.{prefix}_face_ids: outside the {self.n_flame_faces} FLAME faces",
                    "re-run 'headprep skin-targets'",
                )
            if n and (bary.min() < 0 or np.abs(bary.sum(axis=1) - 1.0).max() > BARY_SUM_TOL):
                raise ContractError(
                    f"skin-targets Output.{prefix}_bary: expected non-negative rows summing to 1",
                    "re-run 'headprep skin-targets'",
                )
            if n and not (np.isfinite(dist).all() and dist.min() >= 0):
                raise ContractError(f"skin-targets Output.{prefix}_dist: expected finite, >= 0", "")

    @property
    def occupancy(self) -> PointTargets:
        return PointTargets(self.occ_face_ids, self.occ_bary, self.occ_dist)

    @property
    def surface(self) -> PointTargets:
        return PointTargets(self.surf_face_ids, self.surf_bary, self.surf_dist)

    def encode(self, arrays: dict, meta: dict) -> None:
        """Face ids uint16 (int32 past 65,536 faces), barycentrics on the 1/65535 grid,
        distances float16 (module docstring)."""
        ids = np.uint16 if self.n_flame_faces <= 65536 else np.int32
        for prefix in ("occ", "surf"):
            arrays[f"{prefix}_face_ids"] = arrays[f"{prefix}_face_ids"].astype(ids)
            arrays[f"{prefix}_bary_q"] = quantize_unit_bary(arrays.pop(f"{prefix}_bary"))
            arrays[f"{prefix}_dist"] = arrays[f"{prefix}_dist"].astype(np.float16)

    @classmethod
    def decode(cls, arrays: dict, meta: dict, version: int) -> None:
        if version == cls.VERSION:
            for prefix in ("occ", "surf"):
                arrays[f"{prefix}_face_ids"] = arrays[f"{prefix}_face_ids"].astype(np.int32)
                arrays[f"{prefix}_bary"] = dequantize_unit_bary(arrays.pop(f"{prefix}_bary_q"))
                arrays[f"{prefix}_dist"] = arrays[f"{prefix}_dist"].astype(np.float32)


def gather(
    targets,
    flame,
    idx: np.ndarray | None = None,
    *,
    points: Literal["occupancy", "surface"] = "occupancy",
    dtype=np.float32,
) -> dict[str, np.ndarray]:
    """FLAME attributes at the stored nearest points (barycentric interpolation).

    GANHead computes its skinning / blend-shape supervision **live**, against the current
    *predicted canonical* points of the deformer (reference/ganhead.md 8, trainer item 6).
    This precomputation pairs each *posed* sample point with its nearest point on the posed
    fitted FLAME mesh instead; it serves the first epochs (before the canonical prediction
    is meaningful) and the data checks, and approximates the live targets only.

    Frame: the canonical-pose (jaw 0.2 rad) training frame the trainer uses. Skinning weights
    are frame-free; pose correctives and expression bases are FLAME's per-vertex displacement
    directions in the rest template frame, scaled by 6 like the training frame (GANHead's
    FLAME6 scales template, shapedirs and posedirs by 6), so ``6 * posedirs`` / ``6 *
    exprdirs`` per unit coefficient, in training units.

    Args:
        targets: a skin-targets :class:`Output` (then ``points`` picks the set), or any object
            with ``face_ids`` and ``bary`` (e.g. :class:`PointTargets`).
        flame: the :class:`~headprep.flame.model.FlameModel` the targets were computed with.
        idx: optional row indices (a minibatch); default all rows.
        points: ``"occupancy"`` or ``"surface"`` when ``targets`` is an :class:`Output`.
        dtype: output float dtype.

    Returns:
        ``weights`` (N, 5) (non-negative, rows sum to 1), ``posedirs`` (N, 36, 3),
        ``exprdirs`` (N, 50, 3).

    Raises:
        StageError: E672 when the targets refer to another FLAME topology.
    """
    if isinstance(targets, Output):
        if targets.n_flame_faces != len(flame.faces) or targets.flame_faces_sha256 != faces_sha256(
            flame.faces
        ):
            raise StageError(
                "E672",
                f"skin targets were computed for FLAME {targets.flame_name!r} "
                f"({targets.n_flame_faces} faces), not {flame.name!r} ({len(flame.faces)} faces)",
                "use the same flame settings as 'headprep skin-targets', or re-run it",
            )
        targets = targets.occupancy if points == "occupancy" else targets.surface
    fid = np.asarray(targets.face_ids, dtype=np.int64)
    bary = np.asarray(targets.bary, dtype=np.float64)
    if idx is not None:
        fid, bary = fid[idx], bary[idx]
    if len(fid) and (fid.min() < 0 or fid.max() >= len(flame.faces)):
        raise StageError(
            "E672",
            f"skin targets refer to face {fid.max()} of a {len(flame.faces)}-face FLAME model {flame.name!r}",
            "re-run 'headprep skin-targets' with this model",
        )
    bary = bary / bary.sum(axis=1, keepdims=True)  # undo float32 rounding of the stored weights
    tri = np.asarray(flame.faces, dtype=np.int64)[fid]  # (N, 3) corner vertex ids
    n = len(fid)
    weights = np.zeros((n, flame.weights.shape[1]), dtype=dtype)
    posedirs = np.zeros((n, 36, 3), dtype=dtype)
    exprdirs = np.zeros((n, 50, 3), dtype=dtype)
    for s in range(0, n, GATHER_CHUNK):  # chunks keep the (n, 3, 3, 50) temporaries small
        b, t = bary[s : s + GATHER_CHUNK], tri[s : s + GATHER_CHUNK]
        # out[n, ...] = sum_c b[n, c] attr[t[n, c], ...]
        weights[s : s + GATHER_CHUNK] = np.einsum("nc,ncj->nj", b, flame.weights[t])
        posedirs[s : s + GATHER_CHUNK] = TRAIN_SCALE * np.einsum("nc,ncdk->nkd", b, flame.posedirs[t])
        exprdirs[s : s + GATHER_CHUNK] = TRAIN_SCALE * np.einsum(
            "nc,ncdk->nkd", b, flame.exprdirs[:, :, :50][t]
        )
    return {"weights": weights, "posedirs": posedirs, "exprdirs": exprdirs}


def run(
    cfg: Config, inputs: dict[str, object], scan: Scan, *, rng: np.random.Generator, flame=None
) -> Output:
    """Nearest points on the posed fitted FLAME mesh (training frame) of all sample points."""
    sample, fit = inputs["sample"], inputs["fit-flame"]
    fit_vertices = fitted_vertices(fit, flame, scan.scan_id, "skin-targets", "E671", "E671")
    V = apply(np.asarray(sample.T_flame_to_train, dtype=np.float64), fit_vertices)
    query = ClosestPointQuery(V, flame.faces)
    n_occ = len(sample.occ_points)
    res = query(
        np.concatenate(
            [
                np.asarray(sample.occ_points, dtype=np.float64),
                np.asarray(sample.surf_points, dtype=np.float64),
            ]
        )
    )
    bary = res.bary.astype(np.float32)
    fid = res.face_id.astype(np.int32)
    dist = res.dist.astype(np.float32)
    LOG.debug(
        "skin-targets %s: median distance occ %.4f, surf %.4f (training units)",
        scan.scan_id,
        float(np.median(dist[:n_occ])) if n_occ else 0.0,
        float(np.median(dist[n_occ:])) if len(dist) > n_occ else 0.0,
    )
    return Output(
        occ_face_ids=fid[:n_occ],
        occ_bary=bary[:n_occ],
        occ_dist=dist[:n_occ],
        surf_face_ids=fid[n_occ:],
        surf_bary=bary[n_occ:],
        surf_dist=dist[n_occ:],
        flame_name=flame.name,
        flame_faces_sha256=faces_sha256(flame.faces),
        n_flame_faces=len(flame.faces),
    )
