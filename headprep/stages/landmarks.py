"""Stage ``landmarks``: dlib's 68 iBUG points on every rendered view, lifted to the scan.

Per view: dlib's HOG frontal detector (``upsample``, top-scoring box above
``score_threshold``; searched inside the view's mask box for speed) and the 68-point
predictor at sub-pixel precision (:mod:`headprep.imaging.face2d`). Each point is lifted by casting
its camera ray onto the scan mesh (embree; exact face id + barycentrics) and the views are
fused per landmark with outlier rejection (:mod:`headprep.stages.lift`). Points are in
iBUG order: 0-16 jaw line (dlib follows the 2D silhouette there: weak), 17-67 inner.

Detection image: ``image = "auto"`` uses the unlit albedo when the scan has a texture or
vertex colours and the lit render otherwise.

Unit: the stage also finds the scan's unit (:mod:`headprep.scan.units`): the outer eye corners
lifted in every view give the inter-ocular distance in scan units, which against the
human prior gives metres per unit; snapped to mm/cm/dm/m/in or kept as the estimate, and
compared with the declared unit (``unit_source``, ``flags``). The lengths of the config
(``*_m``) are converted with that unit, and every later stage works in it.

Error codes:
    E611 no view has a face (names the scan and the views tried).
    E615 ``unit = "auto"`` and no view lifted both outer eye corners (the unit cannot be found).
    E612 faces were found but no landmark ray hit the mesh where it faces the camera.
    E613 the render output does not belong to this scan (id or mesh size differ).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Annotated, ClassVar, Literal

import numpy as np
from jaxtyping import Bool, Float64, Int64, UInt8
from pydantic import Field

from headprep.config_base import StageConfig
from headprep.errors import ContractError, StageError
from headprep.geometry.cameras import project
from headprep.geometry.raycast import MeshRaycaster
from headprep.imaging import face2d
from headprep.imaging.qa import CYAN, GREEN, RED, YELLOW, contact_sheet, draw_points
from headprep.scan import units
from headprep.scan.load import UNIT_TO_M, Scan
from headprep.stages import lift
from headprep.stages.output_io import Png, StageOutput

LOG = logging.getLogger("headprep")
STAGE_VERSION = 2  # 2: the unit is found here
N_LMK = 68
INNER = np.arange(17, 68)  # iBUG inner points (brows, nose, eyes, mouth)
ORANGE = (240, 150, 30)
QA_TILE = 320  # px per view in qa_landmarks.png


_FacingAngle = Annotated[float, Field(gt=0.0, le=90.0)]  # degrees between a view ray and the surface normal


class Config(StageConfig):
    """Landmark detection and lifting settings (defaults = the reference values)."""

    upsample: int = Field(1, ge=0, le=3, description="dlib detector upsampling (1 finds faces >= ~40 px)")
    score_threshold: float = Field(0.0, description="minimum dlib detector score of the kept (top) box")
    image: Literal["auto", "lit", "unlit"] = Field(
        "auto", description="render used for detection; auto = unlit if the scan has colours, else lit"
    )
    subpixel: int = Field(4, ge=1, le=8, description="crop upsampling for sub-pixel landmark positions")
    max_angle_deg: _FacingAngle = Field(
        75.0, description="a lift counts only where the surface faces the camera within this angle"
    )
    outlier_k: float = Field(
        3.0, gt=0.0, description="outlier if farther than k x median distance to the median"
    )
    outlier_floor_m: float = Field(0.004, ge=0.0, description="never reject lifts closer than this (m)")
    min_views: int = Field(1, ge=1, le=128, description="views needed for a valid landmark")
    backoff_m: float = Field(
        0.02, gt=0.0, description="re-projection ray starts this far in front of the point (m)"
    )
    hole_tol_m: float = Field(
        0.01,
        gt=0.0,
        description="drop a lift whose depth differs from the median rendered "
        "depth of its pixel window by more than this (m): its ray went through a hole",
    )
    hole_window_px: int = Field(8, ge=1, le=256, description="half size (px) of that window")


@dataclass(frozen=True)
class Output(StageOutput):
    """68 landmarks of one scan: per-view 2D detections and the fused 3D points."""

    STAGE: ClassVar[str] = "landmarks"
    VERSION: ClassVar[int] = 2
    READS: ClassVar[tuple[int, ...]] = (1,)  # 1: written before the unit was found here
    SIDECARS: ClassVar[dict] = {"qa_sheet": Png("qa_landmarks.png")}

    scan_id: str
    unit: str  # the scan's unit as found (units.UnitChoice.unit); every length below is in it
    view_names: tuple[str, ...]  # V view names (from render)
    score: Float64[np.ndarray, " v"]  # dlib detector score of the kept box, NaN = no face
    detected: Bool[np.ndarray, " v"]
    box: Int64[np.ndarray, "v 4"]  # face box (left, top, right, bottom) px, 0 = none
    pts2d: Float64[np.ndarray, "v 68 2"]  # iBUG points (u, v) px, pixel centres at integers; NaN = none
    lift_ok: Bool[np.ndarray, "v 68"]  # ray hit the mesh facing the camera
    lift_points: Float64[np.ndarray, "v 68 3"]  # per-view lifts, scan frame, scan units; 0 = none
    lmk3d: Float64[np.ndarray, "68 3"]  # fused surface points, scan frame, scan units; 0 = not valid
    valid: Bool[np.ndarray, " 68"]
    spread: Float64[np.ndarray, " 68"]  # RMS distance of the inlier lifts to lmk3d, scan units
    face_ids: Int64[np.ndarray, " 68"]  # scan face of lmk3d, -1 = not valid
    bary: Float64[np.ndarray, "68 3"]  # barycentrics of lmk3d on face_ids
    used: Bool[np.ndarray, "68 v"]  # views whose lift entered the fused point
    qa_sheet: UInt8[np.ndarray, "h w 3"]  # contact sheet (saved as qa_landmarks.png only)
    image_kind: str = "unlit"  # "lit" or "unlit": which render dlib saw
    warnings: tuple[str, ...] = ()
    m_per_unit: float = float("nan")  # metres per scan unit (NaN: only in hand-made outputs)
    unit_source: str = "declared"  # declared | snapped | estimated | unchecked (headprep.scan.units)
    declared_unit: str = ""  # the manifest's unit ("auto" when not declared)
    unit_estimate: float = float("nan")  # metres per unit from the inter-ocular distance

    @property
    def unit_choice(self) -> units.UnitChoice:
        m = self.m_per_unit if np.isfinite(self.m_per_unit) else UNIT_TO_M[self.unit]
        return units.UnitChoice(
            self.unit, float(m), self.unit_source, self.declared_unit or self.unit, self.unit_estimate
        )

    def check(self) -> None:
        if len(self.view_names) != len(self.score):
            raise ContractError(
                f"landmarks.Output.view_names of scan {self.scan_id!r}: {len(self.view_names)} names "
                f"for {len(self.score)} views"
            )
        if not self.detected.any() or not self.valid.any():
            raise ContractError(f"landmarks.Output of scan {self.scan_id!r}: no detection / no valid point")
        if (self.face_ids[self.valid] < 0).any() or (self.face_ids[~self.valid] != -1).any():
            raise ContractError(
                f"landmarks.Output.face_ids of scan {self.scan_id!r}: inconsistent with valid"
            )
        b = self.bary[self.valid]
        if (b < -1e-6).any() or np.abs(b.sum(1) - 1.0).max() > 1e-6:
            raise ContractError(f"landmarks.Output.bary of scan {self.scan_id!r}: not barycentric")
        if not np.isfinite(self.lmk3d).all() or not np.isfinite(self.pts2d[self.detected]).all():
            raise ContractError(f"landmarks.Output of scan {self.scan_id!r}: non-finite points")

    @property
    def inter_ocular(self) -> float:
        """Outer inter-ocular distance |p36 - p45| in scan units (NaN if either is invalid)."""
        if not (self.valid[36] and self.valid[45]):
            return float("nan")
        return float(np.linalg.norm(self.lmk3d[36] - self.lmk3d[45]))

    def encode(self, arrays: dict, meta: dict) -> None:
        """The unit as one ``unit_choice`` record, counts and frames for people."""
        for name in ("m_per_unit", "unit_source", "declared_unit", "unit_estimate"):
            del meta[name]
        meta.update(
            unit_choice=self.unit_choice.as_dict(),
            n_detected=int(self.detected.sum()),
            n_valid=int(self.valid.sum()),
            inter_ocular=self.inter_ocular if np.isfinite(self.inter_ocular) else None,
            frames={
                "lmk3d": "scan frame, scan units",
                "pts2d": "pixels (u, v), centres at integers",
                "order": "iBUG 68 (0-16 jaw, 17-67 inner)",
            },
        )

    @classmethod
    def decode(cls, arrays: dict, meta: dict, version: int) -> None:
        uc = meta.get("unit_choice") or {  # an entry written before the unit was found here
            "m_per_unit": UNIT_TO_M.get(meta["unit"], float("nan")),
            "source": "declared",
            "declared": meta["unit"],
            "estimate": None,
        }
        meta.update(
            m_per_unit=float(uc["m_per_unit"]),
            unit_source=uc["source"],
            declared_unit=uc["declared"],
            unit_estimate=float("nan") if uc["estimate"] is None else float(uc["estimate"]),
        )


def _mask_box(mask: np.ndarray, pad: int) -> tuple[int, int, int, int]:
    rows, cols = np.nonzero(mask)
    h, w = mask.shape
    return (
        max(int(cols.min()) - pad, 0),
        max(int(rows.min()) - pad, 0),
        min(int(cols.max()) + pad + 1, w),
        min(int(rows.max()) + pad + 1, h),
    )


def detect_views(images: np.ndarray, masks: np.ndarray, cfg: Config):
    """dlib on every view: scores (V,), boxes (V, 4), points (V, 68, 2) (NaN = no face)."""
    n = len(images)
    score = np.full(n, np.nan)
    box = np.zeros((n, 4), dtype=np.int64)
    pts = np.full((n, N_LMK, 2), np.nan)
    for v in range(n):
        if not masks[v].any():
            continue
        x0, y0, x1, y1 = _mask_box(masks[v], pad=16)
        det = face2d.detect(images[v, y0:y1, x0:x1], cfg.upsample, cfg.score_threshold)
        if det is None or det.score < cfg.score_threshold:
            continue
        b = (det.box[0] + x0, det.box[1] + y0, det.box[2] + x0, det.box[3] + y0)
        score[v], box[v] = det.score, b
        pts[v] = face2d.landmarks68(images[v], b, cfg.subpixel)
    return score, box, pts


def _tiles(images, rend, detected, pts2d, fused: lift.Fused, tile: int):
    """QA tiles (``tile`` px): dlib's points (yellow) and the fused 3D points re-projected
    (cyan), drawn after resizing so they stay visible."""
    from PIL import Image

    for v in range(len(rend.view_names)):
        k = tile / images.shape[2]
        img = np.asarray(Image.fromarray(images[v]).resize((tile, tile), Image.BILINEAR))
        if detected[v]:
            img = draw_points(img, (pts2d[v] + 0.5) * k - 0.5, YELLOW, radius=1.6)
        if fused.valid.any():
            uv, _ = project(rend.K[v], rend.c2w[v], fused.points[fused.valid])
            img = draw_points(img, (uv + 0.5) * k - 0.5, CYAN, radius=1.0)
        yield img


def run(
    cfg: Config, inputs: dict[str, object], scan: Scan, *, rng: np.random.Generator, flame=None
) -> Output:
    """Detect, lift and fuse the 68 landmarks of one scan (deterministic; ``rng`` unused)."""
    rend = inputs["render"]
    if (
        rend.scan_id != scan.scan_id
        or rend.n_faces != len(scan.faces)
        or rend.n_vertices != len(scan.vertices)
    ):
        raise StageError(
            "E613",
            f"scan {scan.scan_id!r}: render output is of scan {rend.scan_id!r} "
            f"({rend.n_vertices} vertices, {rend.n_faces} faces), the scan has {len(scan.vertices)}, "
            f"{len(scan.faces)}",
            "rerun 'headprep render' for this scan (or use --force)",
        )
    use_lit = cfg.image == "lit" or (cfg.image == "auto" and rend.color_source == "none")
    images = rend.rgb_lit if use_lit else rend.rgb_unlit
    score, box, pts2d = detect_views(images, rend.mask, cfg)
    detected = np.isfinite(score)
    if not detected.any():
        where = f" ({scan.source})" if scan.source else ""
        raise StageError(
            "E611",
            f"scan {scan.scan_id!r}{where}: no face found in any of the {len(rend.view_names)} views tried"
            f" ({', '.join(rend.view_names)}; up={rend.up}, forward={rend.forward} from "
            f"{rend.axes_source}, unit={scan.unit})",
            "check the scan's up/forward axes and unit in the manifest (or let render probe them), "
            "and that the scan is a head with the face visible",
        )
    caster = MeshRaycaster(scan.vertices, scan.faces)
    choice = find_unit(scan, caster, rend, pts2d, detected, cfg)
    to_units = 1.0 / choice.m_per_unit
    depth = rend.depth.astype(np.float64)  # scan units
    lifts = lift.lift_views(
        caster,
        rend.K,
        rend.c2w,
        np.nan_to_num(pts2d),
        detected,
        cfg.max_angle_deg,
        depth=depth,
        mask=rend.mask,
        hole_tol=cfg.hole_tol_m * to_units,
        window=cfg.hole_window_px,
    )
    fused = lift.fuse(
        caster,
        lifts,
        cfg.outlier_k,
        cfg.outlier_floor_m * to_units,
        cfg.min_views,
        cfg.backoff_m * to_units,
    )
    if not fused.valid.any():
        raise StageError(
            "E612",
            f"scan {scan.scan_id!r}: faces found in {int(detected.sum())} views but no "
            "landmark ray hit the mesh facing the camera",
            "check that the render output is of this scan's geometry (rerun render)",
        )
    warnings = []
    if choice.flags:
        warnings.append(f"{choice.describe()}: {', '.join(choice.flags)}")
    if (~fused.valid[INNER]).any():
        warnings.append(f"{int((~fused.valid[INNER]).sum())} inner landmarks could not be lifted")
    # Frame: green = view used by the fusion, orange = face found but unused, red = no face.
    sheet = contact_sheet(
        list(_tiles(images, rend, detected, pts2d, fused, QA_TILE)),
        [
            f"{n} " + (f"s={score[v]:.2f} used {int(fused.used[:, v].sum())}" if detected[v] else "no face")
            for v, n in enumerate(rend.view_names)
        ],
        [
            GREEN if fused.used[:, v].any() else (ORANGE if detected[v] else RED)
            for v in range(len(rend.view_names))
        ],
        tile=QA_TILE,
        cols=4,
    )
    return Output(
        scan_id=scan.scan_id,
        unit=choice.unit,
        view_names=tuple(rend.view_names),
        score=score,
        detected=detected,
        box=box,
        pts2d=pts2d,
        lift_ok=lifts.ok & detected[:, None],
        lift_points=np.where(lifts.hit[..., None], lifts.points, 0.0),
        lmk3d=fused.points,
        valid=fused.valid,
        spread=fused.spread,
        face_ids=fused.face_id,
        bary=fused.bary,
        used=fused.used,
        qa_sheet=sheet,
        image_kind="lit" if use_lit else "unlit",
        warnings=tuple(warnings),
        m_per_unit=choice.m_per_unit,
        unit_source=choice.source,
        declared_unit=choice.declared,
        unit_estimate=choice.estimate,
    )


def find_unit(scan: Scan, caster, rend, pts2d, detected, cfg: Config) -> units.UnitChoice:
    """The scan's unit from the outer eye corners lifted in every view (no hole test: that
    needs the unit; the median over views absorbs a stray lift)."""
    raw = lift.lift_views(caster, rend.K, rend.c2w, np.nan_to_num(pts2d), detected, cfg.max_angle_deg)
    iod = units.iod_from_lifts(raw.points, raw.ok & detected[:, None])
    declared = scan.unit if scan.unit in UNIT_TO_M else "auto"
    choice = units.resolve(declared, iod)
    if choice is None:
        raise StageError(
            "E615",
            f"scan {scan.scan_id!r}{f' ({scan.source})' if scan.source else ''}: unit 'auto' but no view "
            "lifted both outer eye corners (iBUG 36, 45), so the unit cannot be found",
            "declare the unit in the manifest's unit column (mm, cm, dm, m or in), "
            "and check the landmarks QA sheet",
        )
    LOG.info("landmarks %s: %s", scan.scan_id, choice.describe())
    return choice
