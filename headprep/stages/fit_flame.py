"""Stage ``fit-flame``: FLAME shape, expression and pose fitted to a raw scan.

Steps (reference/flame.md sections 5-7):

1. **Similarity** (:mod:`headprep.fit.align`): Umeyama from the FLAME mean-shape 51 inner
   landmarks (zero pose) to the valid lifted scan landmarks, trimming pairs beyond 2.5x the
   median residual. The declared unit fixes the scale when Umeyama agrees with it; else the
   nearest common unit (m, dm, cm, mm, inch) is taken; else the scale is estimated and kept
   free in the fit. The scan is moved into the FLAME frame (option A of flame.md 5.3).
2. **Non-rigid fit** (:mod:`headprep.fit.optimize`): Levenberg-Marquardt, float64, staged as
   rigid (global rotation + translation on landmarks and the scan, 2 cm gate) -> + shape
   (100), expression (50), neck and jaw pose, first on the landmarks alone with strong
   priors (flame-fitting ``fit_lmk3d``: this puts an open mouth's lips in place before the
   dense gates tighten), then with the scan terms (1 cm gate) -> all 15 pose values (5 mm
   gate). Terms: validity-weighted landmarks, robust scan-to-model and model-to-scan on the
   face region, priors; gates against hair, shoulders, eyes and the mouth interior
   (:mod:`headprep.fit.correspond`).
3. **Report**: landmark RMS and scan-to-model median / p90 on the FLAME face region (mm,
   FLAME frame), flags and ``plausible``; a QA image.

Flags (``Output.flags``): ``lmk_rms_high``, ``s2m_median_high``, ``s2m_p90_high``,
``betas_extreme``, ``expression_extreme``, ``pose_extreme``, ``low_face_coverage`` and
``no_face_pairs`` (bounds in Config) make ``plausible`` False; ``unit_corrected:<unit>``,
``scale_estimated``, ``many_landmark_outliers`` and ``scan_normals_flipped`` are notes.

Error codes:
    E621 too few valid inner landmarks to align.
    E622 the landmarks do not look like a face (alignment residual or scale out of bounds).
    E623 non-finite values or divergence during the fit (no Output is returned).
    E624 no scan surface near the aligned FLAME head (not a head, or wrong landmarks).
    E625 the stage was called without a FLAME model.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Annotated, ClassVar, Literal

import numpy as np
from jaxtyping import Float, Integer, UInt8
from pydantic import Field

from headprep.config_base import StageConfig
from headprep.errors import ContractError, StageError
from headprep.fit.result import FitResult
from headprep.geometry.frames import apply
from headprep.stages.output_io import Png, StageOutput

LOG = logging.getLogger("headprep")
STAGE_VERSION = 2  # 2: artifact.npz deflated (same arrays)


def _f(default, description: str, **kw):
    return Field(default, description=description, **kw)


_Iters = Annotated[int, Field(ge=0, le=1000)]  # LM iterations of one solver pass


class Config(StageConfig):
    """fit-flame settings; defaults follow flame-fitting ``fit_scan.py`` (flame.md 6.1, 6.6)."""

    n_shape: int = _f(100, "identity components fitted", ge=1, le=300)
    n_expr: int = _f(50, "expression components fitted", ge=0, le=100)
    # -- similarity alignment
    min_landmarks: int = _f(12, "fewest valid inner landmarks to align (else E621)", ge=4, le=51)
    align_trim: float = _f(2.5, "trim landmark pairs beyond this x the median residual", gt=1)
    align_max_iter: int = _f(10, "trimming rounds at most", ge=1, le=1000)
    max_align_rms_mm: float = _f(20.0, "mean-shape alignment RMS above this is not a face (E622)", gt=0)
    scale_mode: Literal["auto", "declared", "estimate"] = _f(
        "auto",
        "'auto': the unit the landmarks stage found (declared or snapped: the scale is fixed; "
        "estimated: free, held near the estimate by w_scale), checked against the mean-head "
        "alignment; 'declared': trust the unit as given; 'estimate': mean-head Umeyama scale, "
        "free in the fit with no prior (trades off against the shape: for experiments)",
    )
    w_scale: float = _f(
        1e-4,
        "prior on log(scale / estimate)^2 when the scale is free (1e-4: a 5 % scale change "
        "costs as much as a 10-sigma identity coefficient, so the shape cannot trade size "
        "against it)",
        ge=0,
    )
    unit_tolerance: float = _f(0.35, "relative scale disagreement still accepted as the same unit", gt=0)
    spread_mm: float = _f(5.0, "landmark confidence 1 / (1 + (spread / spread_mm)^2)", gt=0)
    max_spread_mm: float = _f(25.0, "landmarks whose multi-view spread exceeds this are invalid", gt=0)
    contour_weight: float = _f(0.0, "weight of the 17 contour landmarks relative to the inner 51", ge=0)
    # -- scan samples and gates
    n_samples: int = _f(12000, "area-uniform scan samples for the scan-to-model term", ge=100, le=1_000_000)
    crop_radius_m: float = _f(0.2, "crop sphere around the landmark centroid (FLAME frame)", gt=0)
    sample_plane_margin_m: float = _f(0.03, "sample down to this far below the template neck plane", ge=0)
    neck_plane_margin_m: float = _f(0.005, "pairs must lie this far above the fitted neck plane", ge=-0.1)
    max_normal_deg: float = _f(60.0, "largest scan / FLAME normal angle of a pair", gt=0, le=180)
    lips_normal_deg: float = _f(45.0, "normal gate on the lips (mouth interior)", gt=0, le=180)
    exclude_regions: tuple[str, ...] = _f(
        ("left_eyeball", "right_eyeball", "boundary", "scalp"),
        "FLAME mask regions whose faces take no scan pair (eyes, neck cut, hair)",
    )
    exclude_mouth_ring: bool = _f(True, "drop pairs on faces around the mouth hole (inner lips)")
    # -- solver passes: rigid; landmarks only (+ shape, expression, neck, jaw); + scan terms; + eyes
    iterations: tuple[_Iters, _Iters, _Iters, _Iters] = _f(
        (8, 10, 25, 10), "LM iterations at most per pass: rigid, landmarks, shape, full (each 0 to 1000)"
    )
    gate_mm: tuple[float, float, float, float] = _f(
        (20.0, 20.0, 10.0, 5.0), "distance gate per pass (annealed; unused by the landmark pass)"
    )
    w_lmk: tuple[float, float, float, float] = _f(
        (1e-2, 1.0, 1e-4, 1e-4), "landmark weight per pass (1/m^2; flame-fitting: 1 landmark-only, 1e-4 scan)"
    )
    lmk_prior_scale: float = _f(
        100.0, "prior multiplier in the landmark-only pass (flame-fitting fit_lmk3d: 1e-6 on beta, psi)", gt=0
    )
    corr_every: int = _f(1, "recompute correspondences every k iterations", ge=1, le=1000)
    w_s2m: float = _f(4.0, "scan-to-model weight (flame-fitting 2.0^2)", ge=0)
    w_m2s: float = _f(2.0, "model-to-scan weight on the face region", ge=0)
    knee_mm: float = _f(10.0, "Geman-McClure knee", gt=0)
    face_weight: float = _f(2.0, "extra weight of scan pairs on the FLAME face region", gt=0)
    w_shape: float = _f(1e-8, "prior on |beta|^2 (flame-fitting 1e-4^2)", ge=0)
    w_expr: float = _f(1e-8, "prior on |psi|^2", ge=0)
    w_neck: float = _f(1e-6, "prior on |theta_neck|^2 (flame-fitting 1e-3^2)", ge=0)
    w_jaw: float = _f(1e-6, "prior on |theta_jaw|^2", ge=0)
    w_eyes: float = _f(1e-6, "prior on the eye rotations", ge=0)
    lm_lambda: float = _f(1e-3, "initial Levenberg-Marquardt damping", gt=0)
    ftol: float = _f(1e-4, "stop a stage after two steps with a smaller relative energy drop", gt=0)
    xtol_mm: float = _f(0.01, "... or that moves no vertex further than this", gt=0)
    max_abs_param: float = _f(100.0, "any fitting value beyond this is divergence (E623)", gt=0)
    # -- report and plausibility bounds
    report_gate_mm: float = _f(20.0, "distance gate of the reported scan-to-model errors", gt=0)
    max_lmk_rms_mm: float = _f(8.0, "flag: landmark RMS above this", gt=0)
    max_s2m_median_mm: float = _f(2.5, "flag: face scan-to-model median above this", gt=0)
    max_s2m_p90_mm: float = _f(8.0, "flag: face scan-to-model p90 above this", gt=0)
    max_abs_beta: float = _f(5.0, "flag: |beta| above this (standard deviations)", gt=0)
    max_abs_expr: float = _f(5.0, "flag: |psi| above this", gt=0)
    max_pose_rad: float = _f(1.0, "flag: a neck / jaw / eye rotation angle above this", gt=0)
    min_face_coverage: float = _f(0.5, "flag: share of FLAME face vertices the scan covers below this", ge=0)
    qa_size: int = _f(256, "QA panel side in pixels (0: no QA image)", ge=0, le=4096)


FRAMES = {
    "T_scan_to_flame": "scan frame (scan units) -> FLAME frame (metres): "
    "FlameLayer(params).vertices ~ apply(T_scan_to_flame, scan points)",
    "vertices": "fitted FLAME mesh, FLAME frame, metres (+y up, face along +z, +x subject's left)",
    "fitted_flame.ply": "FLAME frame, metres (float32 copy of `vertices`)",
    "fitted_scan.ply": "scan frame, scan units (float32)",
    "errors": "millimetres of the FLAME frame (metric when the scan unit is known)",
}
POSE_FIELDS = ("global_orient", "neck_pose", "jaw_pose", "leye_pose", "reye_pose", "transl")


@dataclass(frozen=True)
class Output(StageOutput):
    """A FLAME fit of one scan. FLAME parameters live in the FLAME frame (metres, radians)."""

    STAGE: ClassVar[str] = "fit-flame"
    VERSION: ClassVar[int] = 1
    # qa_fit.png at zlib's default level (6), as it has always been written
    SIDECARS: ClassVar[dict] = {"qa_image": Png("qa_fit.png", level=6)}
    # deflated (issue 16): the FLAME faces and float64 arrays shrink to a third, exactly
    NPZ: ClassVar[dict] = {"compress": True}

    betas: Float[np.ndarray, " n_shape"]  # float64 identity coefficients, standard-deviation units
    expression: Float[np.ndarray, " n_expr"]  # float64 expression coefficients
    global_orient: Float[np.ndarray, " 3"]  # axis-angle about the root joint J0, radians
    neck_pose: Float[np.ndarray, " 3"]  # axis-angle, radians
    jaw_pose: Float[np.ndarray, " 3"]  # axis-angle, radians
    leye_pose: Float[np.ndarray, " 3"]  # subject's left eye, radians
    reye_pose: Float[np.ndarray, " 3"]  # subject's right eye, radians
    transl: Float[np.ndarray, " 3"]  # metres, FLAME frame, added after skinning
    scale: float  # FLAME metres per scan unit: T_scan_to_flame[:3, :3] = scale * R
    T_scan_to_flame: Float[np.ndarray, "4 4"]  # similarity, scan frame (scan units) -> FLAME frame (metres)
    vertices: Float[np.ndarray, "nv 3"]  # fitted FLAME mesh, FLAME frame, metres
    faces: Integer[np.ndarray, "f 3"]  # int64 FLAME triangles
    lmk_residual_mm: Float[np.ndarray, " 68"]  # fitted-to-lifted landmark distance, mm (NaN: not used)
    lmk_rms_mm: float  # RMS over the landmarks used by the fit, mm
    s2m_median_mm: float  # scan-to-model median on the FLAME face region, gated scan samples, mm
    s2m_p90_mm: float  # ... 90th percentile, mm
    face_coverage: float  # share of FLAME face-region vertices with scan surface nearby, [0, 1]
    iterations: tuple[int, ...]  # LM iterations run per solver stage
    unit_source: str  # "declared", "corrected:<unit>" or "estimated": where the scale came from
    flags: tuple[str, ...]  # problems found (bounds exceeded, unit corrected, ...)
    plausible: bool  # no flag that marks the fit as untrustworthy
    qa_image: UInt8[np.ndarray, "h w 3"] | None = None  # QA picture or None
    scan_unit: str = ""  # the scan's unit as the landmarks stage found it ("" = not recorded)
    m_per_unit: float = float("nan")  # metres per scan unit of that unit (NaN = not recorded)

    def check(self) -> None:
        def bad(what: str) -> ContractError:
            return ContractError(f"fit-flame Output.{what}", "this is a bug in fit-flame; report it")

        T = np.asarray(self.T_scan_to_flame)
        R = T[:3, :3] / self.scale if self.scale > 0 else T[:3, :3] * np.nan
        if not (
            self.scale > 0 and np.allclose(R @ R.T, np.eye(3), atol=1e-8) and np.allclose(T[3], [0, 0, 0, 1])
        ):
            raise bad("T_scan_to_flame: expected a similarity whose scale equals `scale`")
        if int(np.max(self.faces)) >= len(self.vertices):
            raise bad("faces: index past the vertices")
        for name in ("betas", "expression", *POSE_FIELDS, "T_scan_to_flame", "vertices"):
            if not np.isfinite(getattr(self, name)).all():
                raise bad(f"{name}: non-finite values")
        if not all(isinstance(f, str) for f in self.flags):
            raise bad("flags: expected a tuple of strings")

    def params(self):
        """The fit as :class:`~headprep.flame.model.FlameParams` (batch 1, float64)."""
        import torch

        from headprep.flame.model import FlameParams

        t = lambda a: torch.as_tensor(np.array(a, dtype=np.float64))[None]  # noqa: E731 (copy: read-only npz)
        return FlameParams(t(self.betas), t(self.expression), *(t(getattr(self, k)) for k in POSE_FIELDS))

    def vertices_in_scan(self) -> np.ndarray:
        """(V, 3) fitted mesh in the scan frame (scan units)."""
        return apply(np.linalg.inv(self.T_scan_to_flame), self.vertices)

    def encode(self, arrays: dict, meta: dict) -> None:
        meta.update(frames=FRAMES, m_per_unit=self.m_per_unit if np.isfinite(self.m_per_unit) else None)

    @classmethod
    def decode(cls, arrays: dict, meta: dict, version: int) -> None:
        if meta.get("m_per_unit") is None:
            meta["m_per_unit"] = float("nan")

    def write_extras(self, dir: Path) -> None:
        """``fitted_flame.ply`` and ``fitted_scan.ply`` (float32 viewing copies)."""
        import trimesh

        for name, verts in (
            ("fitted_flame.ply", self.vertices),
            ("fitted_scan.ply", self.vertices_in_scan()),
        ):
            mesh = trimesh.Trimesh(verts, self.faces, process=False)
            (dir / name).write_bytes(trimesh.exchange.ply.export_ply(mesh, encoding="binary"))


def output_of(fit: FitResult) -> Output:
    """The stage's Output of a fit the library returned (its own or an imported one)."""
    errors = {f.name: getattr(fit.errors, f.name) for f in fields(fit.errors)}
    return Output(
        **fit.params,
        **errors,
        scale=fit.scale,
        T_scan_to_flame=fit.T_scan_to_flame,
        vertices=fit.vertices,
        faces=fit.faces,
        iterations=fit.iterations,
        unit_source=fit.unit_source,
        flags=fit.flags,
        plausible=fit.plausible,
        qa_image=fit.qa_image,
        scan_unit=fit.scan_unit,
        m_per_unit=fit.m_per_unit,
    )


def run(cfg: Config, inputs: dict[str, object], scan, *, rng: np.random.Generator, flame=None) -> Output:
    """Fit FLAME to one scan. See the module docstring; raises StageError E621-E625."""
    from headprep.fit.pipeline import fit_flame_to_scan  # torch and igl: only where a fit runs

    if flame is None:
        raise StageError(
            "E625",
            f"fit-flame for scan {scan.scan_id!r} needs a FLAME model",
            "set [flame] in the config (source = 'files' or 'standin')",
        )
    lm = inputs["landmarks"]
    if getattr(lm, "unit_choice", None) is not None:  # the unit the landmarks stage found
        scan = scan.with_unit(lm.unit_choice)
    return output_of(fit_flame_to_scan(cfg, scan, lm.lmk3d, lm.valid, lm.spread, flame, rng))
