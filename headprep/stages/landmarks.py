"""Stage ``landmarks``: dlib's 68 iBUG points on every rendered view, lifted to the scan.

Per view: dlib's HOG frontal detector (``upsample``, top-scoring box above
``score_threshold``; searched inside the view's mask box for speed) and the 68-point
predictor at sub-pixel precision (:mod:`headprep.imaging.face2d`). Each point is lifted by casting
its camera ray onto the scan mesh (embree; exact face id + barycentrics) and the views are
fused per landmark with outlier rejection (:mod:`headprep.stages.lift`). Points are in
iBUG order: 0-16 contour (jaw line), 17-67 inner.

1. **Boxes from geometry.** The views where the detector found a face give a first fusion;
   its inner landmarks, projected into every other view, give that view's box for the
   68-point predictor (the detector box's offset and size relative to the projected
   landmarks, learned on the detected views), so oblique views where HOG finds nothing
   still vote (``box_source`` 2). Where the detector's box disagrees with the geometric
   one (IoU below ``box_agree_iou``) the geometric box is used too. When HOG finds no face
   in any view, dlib's CNN detector is tried (``cnn_fallback``; ``box_source`` 3; ~1.7 s
   a view, so never by default on views HOG handles).
2. **The face view** (``face_view``, off by default): after that first fusion, one more view is ray cast along
   the face's front at the inner landmarks' centre (:mod:`headprep.stages.face_view`,
   named ``face``, appended after the ring's views in every per-view array); the detector
   searches it only around where the face projects; it weighs ``face_view_weight`` in
   the fusion and casts no contour vote.
3. **Contour points** are lifted on each view's silhouette (:mod:`headprep.stages.contour`)
   and fused only from views within ``contour_max_deg`` of the face's front that agree
   (:func:`headprep.stages.lift.fuse_contour`); a contour point no view lifts reliably is
   invalid with a reason (``reason``). The per-view 2D points with the cameras (``K``,
   ``c2w``) are kept for fits that treat the contour as 2D correspondences.
4. **Weighted fusion** of the inner points: each view's lift weighs
   ``cos(surface angle)^facing_power x cos(face angle)^frontal_power`` (x
   ``geometry_box_weight`` for a box from geometry, x ``face_view_weight`` for the face
   view); outliers from the weighted component-wise median are dropped, and the fused point
   is the inliers' weighted geometric median (``fuse_point = "median"``) or mean.
5. ``residual2d``: per view, the pixel distance between the predictor's point and the fused
   landmark re-projected; on the QA sheet (legend under it).

Detection image: ``image = "auto"`` uses the unlit albedo when the scan has a texture or
vertex colours and the lit render otherwise.

Unit: the stage also finds the scan's unit (:mod:`headprep.scan.units`): the outer eye corners
lifted in every view give the inter-ocular distance in scan units, which against the
human prior gives metres per unit; snapped to mm/cm/dm/m/in or kept as the estimate, and
compared with the declared unit (``unit_source``, ``flags``). The lengths of the config
(``*_m``) are converted with that unit, and every later stage works in it.

Error codes:
    E611 no view has a face, for HOG nor for the CNN fallback (names the scan and the views tried).
    E615 ``unit = "auto"`` and no view lifted both outer eye corners (the unit cannot be found).
    E612 faces were found but no landmark ray hit the mesh where it faces the camera.
    E613 the render output does not belong to this scan (id or mesh size differ).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Annotated, ClassVar, Literal

import numpy as np
from jaxtyping import Bool, Float64, Int8, Int64, UInt8
from pydantic import Field

from headprep.config_base import StageConfig
from headprep.errors import ContractError, StageError
from headprep.geometry.cameras import project
from headprep.geometry.mesh_sampling import vertex_normals
from headprep.geometry.raycast import MeshRaycaster
from headprep.imaging import face2d
from headprep.imaging.qa import CYAN, GREEN, RED, YELLOW, contact_sheet, draw_points, legend
from headprep.scan import units
from headprep.scan.load import UNIT_TO_M, Scan
from headprep.stages import face_view, lift, mouth_gap
from headprep.stages.output_io import Png, StageOutput

LOG = logging.getLogger("headprep")
STAGE_VERSION = 4  # 2: the unit is found here; 3: boxes from geometry, silhouette contour, weights;
# 4: inner lips cast from the mouth gap's rim, the fused point is the geometric median
N_LMK = 68
INNER = np.arange(17, 68)  # iBUG inner points (brows, nose, eyes, mouth)
CONTOUR = np.arange(17)  # iBUG contour (jaw line)
ORANGE = (240, 150, 30)
BLUE = (70, 120, 250)
MAGENTA = (230, 60, 220)
DETECTOR, GEOMETRY, CNN = 1, 2, 3  # Output.box_source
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
    fuse_point: Literal["median", "mean"] = Field(
        "median",
        description="fused point: the inlier lifts' weighted geometric median or their weighted "
        "mean, re-projected onto the surface (headprep.stages.lift)",
    )
    backoff_m: float = Field(
        0.02, gt=0.0, description="re-projection ray starts this far in front of the point (m)"
    )
    lip_gap_m: float = Field(
        0.004,
        ge=0.0,
        description="half width (m) of the mouth gaps bridged: an inner-lip point in one is cast "
        "from its lip's rim (headprep.stages.mouth_gap); 0 = off",
    )
    lip_gap_depth_m: float = Field(
        0.003, gt=0.0, description="a pixel this far behind the opened depth is in a gap (m)"
    )
    hole_tol_m: float = Field(
        0.01,
        gt=0.0,
        description="drop a lift whose depth differs from the median rendered "
        "depth of its pixel window by more than this (m): its ray went through a hole",
    )
    hole_window_px: int = Field(8, ge=1, le=256, description="half size (px) of that window")
    cnn_fallback: bool = Field(
        True, description="when HOG finds no face in any view, try dlib's CNN detector (~1.7 s a view)"
    )
    cnn_threshold: float = Field(0.5, description="minimum confidence of the CNN detector's box")
    geometry_boxes: bool = Field(
        True, description="give views without a (or with a disagreeing) detection a box from the 3D landmarks"
    )
    box_agree_iou: float = Field(
        0.3,
        ge=0.0,
        le=1.0,
        description="a detector box with a lower IoU against the geometric box is replaced",
    )
    geometry_box_weight: float = Field(
        0.5, ge=0.0, le=1.0, description="fusion weight factor of a view whose box came from geometry"
    )
    facing_power: float = Field(1.0, ge=0.0, le=16.0, description="fusion weight: cos(surface angle)^p")
    frontal_power: float = Field(8.0, ge=0.0, le=64.0, description="fusion weight: cos(face angle)^p")
    contour_radius_px: float = Field(
        8.0, gt=0.0, le=64.0, description="silhouette points within this distance (px) of a contour point"
    )
    contour_step_m: float = Field(
        0.003, gt=0.0, description="a silhouette point must lie this far in front of the ray's own hit (m)"
    )
    contour_vis_tol_m: float = Field(
        0.001, gt=0.0, description="visibility tolerance of a silhouette point (m)"
    )
    contour_max_deg: _FacingAngle = Field(
        25.0, description="contour points are fused from views within this angle of the face's front"
    )
    contour_agree_m: float = Field(
        0.008, gt=0.0, description="near-frontal contour lifts must agree within this distance (m)"
    )
    contour_min_views: int = Field(
        2, ge=1, le=128, description="agreeing near-frontal views for a valid contour point"
    )
    face_view: bool = Field(
        False,
        description="after the first fusion, ray cast one more view along the face's front and use "
        "it, weighted (headprep.stages.face_view; off: its points, one dlib pass that dominates "
        "the fusion, move more with small changes of the scan than the ring's fused ones)",
    )
    face_view_weight: float = Field(
        4.0,
        ge=0.0,
        le=1000.0,
        description="fusion weight factor of the face view (it replaces geometry_box_weight there, "
        "whichever box its points came from)",
    )


@dataclass(frozen=True)
class Output(StageOutput):
    """68 landmarks of one scan: per-view 2D detections and the fused 3D points."""

    STAGE: ClassVar[str] = "landmarks"
    VERSION: ClassVar[int] = 3  # 3: box_source, lift_kind, weight, residual2d, reason, cameras
    READS: ClassVar[tuple[int, ...]] = ()
    SIDECARS: ClassVar[dict] = {"qa_sheet": Png("qa_landmarks.png")}

    scan_id: str
    unit: str  # the scan's unit as found (units.UnitChoice.unit); every length below is in it
    view_names: tuple[str, ...]  # V view names (from render)
    score: Float64[np.ndarray, " v"]  # dlib detector score of the kept box, NaN = no detection
    detected: Bool[np.ndarray, " v"]  # the view has 68 points (from either box)
    box_source: Int8[np.ndarray, " v"]  # 0 none, 1 dlib's HOG detector, 2 projected 3D landmarks, 3 CNN
    box: Int64[np.ndarray, "v 4"]  # face box (left, top, right, bottom) px, 0 = none
    pts2d: Float64[np.ndarray, "v 68 2"]  # iBUG points (u, v) px, pixel centres at integers; NaN = none
    K: Float64[np.ndarray, "v 3 3"]  # the views' intrinsics (from render)
    c2w: Float64[np.ndarray, "v 4 4"]  # camera-to-scan poses, scan units (from render)
    lift_ok: Bool[np.ndarray, "v 68"]  # lifted: ray hit facing the camera, or a silhouette point
    lift_kind: Int8[np.ndarray, "v 68"]  # 0 none, 1 ray hit, 2 silhouette, 3 ray from a mouth-gap rim
    lift_points: Float64[np.ndarray, "v 68 3"]  # per-view lifts, scan frame, scan units; 0 = none
    lmk3d: Float64[np.ndarray, "68 3"]  # fused surface points, scan frame, scan units; 0 = not valid
    valid: Bool[np.ndarray, " 68"]
    spread: Float64[np.ndarray, " 68"]  # RMS distance of the inlier lifts to lmk3d, scan units
    face_ids: Int64[np.ndarray, " 68"]  # scan face of lmk3d, -1 = not valid
    bary: Float64[np.ndarray, "68 3"]  # barycentrics of lmk3d on face_ids
    used: Bool[np.ndarray, "68 v"]  # views whose lift entered the fused point
    weight: Float64[np.ndarray, "68 v"]  # each view's share in the fused point's weights (0 = unused)
    residual2d: Float64[np.ndarray, "v 68"]  # px from pts2d to the re-projected lmk3d; NaN = none
    view_angle_deg: Float64[np.ndarray, " v"]  # angle between each view and the face's front
    reason: tuple[str, ...]  # (68,) why a landmark is not valid ("" where valid)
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
        if len(self.reason) != N_LMK or any(bool(r) == bool(ok) for r, ok in zip(self.reason, self.valid)):
            raise ContractError(
                f"landmarks.Output.reason of scan {self.scan_id!r}: one reason per invalid landmark"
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
            n_detector_boxes=int((self.box_source == DETECTOR).sum()),
            n_cnn_boxes=int((self.box_source == CNN).sum()),
            n_geometry_boxes=int((self.box_source == GEOMETRY).sum()),
            n_valid=int(self.valid.sum()),
            n_valid_contour=int(self.valid[CONTOUR].sum()),
            inter_ocular=self.inter_ocular if np.isfinite(self.inter_ocular) else None,
            frames={
                "lmk3d": "scan frame, scan units",
                "pts2d": "pixels (u, v), centres at integers",
                "residual2d": "pixels",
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


def detect_views(images: np.ndarray, masks: np.ndarray, cfg: Config, cnn: bool = False):
    """dlib on every view: scores (V,), boxes (V, 4), points (V, 68, 2) (NaN = no face).
    ``cnn``: dlib's CNN detector (the fallback) instead of HOG."""
    n = len(images)
    score = np.full(n, np.nan)
    box = np.zeros((n, 4), dtype=np.int64)
    pts = np.full((n, N_LMK, 2), np.nan)
    for v in range(n):
        if not masks[v].any():
            continue
        if cnn:
            det = face2d.detect_cnn(images[v], cfg.cnn_threshold)
            x0 = y0 = 0
        else:
            x0, y0, x1, y1 = _mask_box(masks[v], pad=16)
            det = face2d.detect(images[v, y0:y1, x0:x1], cfg.upsample, cfg.score_threshold)
            if det is not None and det.score < cfg.score_threshold:
                det = None
        if det is None:
            continue
        b = (det.box[0] + x0, det.box[1] + y0, det.box[2] + x0, det.box[3] + y0)
        score[v], box[v] = det.score, b
        pts[v] = face2d.landmarks68(images[v], b, cfg.subpixel)
    return score, box, pts


def _point_box(uv: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre (2,) and size (max side) of the bounding box of 2D points."""
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    return 0.5 * (lo + hi), float(max(hi - lo))


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    w = min(a[2], b[2]) - max(a[0], b[0])
    h = min(a[3], b[3]) - max(a[1], b[1])
    if w <= 0 or h <= 0:
        return 0.0
    inter = float(w * h)
    area = lambda r: float((r[2] - r[0]) * (r[3] - r[1]))  # noqa: E731
    return inter / (area(a) + area(b) - inter)


def geometry_boxes(rend, points: np.ndarray, det_box: np.ndarray, has_det: np.ndarray) -> np.ndarray | None:
    """(V, 4) face boxes from 3D landmarks ``points`` (N, 3) projected into every view.

    The detector box's centre offset and size relative to the projected points' bounding
    box are learned on the views with a detection (median over them) and applied to all
    views; None when no view can teach it or the points do not project in front of every
    camera."""
    projected = [project(rend.K[v], rend.c2w[v], points) for v in range(len(rend.view_names))]
    if any((z <= 0).any() for _, z in projected):
        return None
    boxes = [_point_box(uv) for uv, _ in projected]  # (centre, size) per view
    rel = []
    for v in np.flatnonzero(has_det):
        c, size = boxes[v]
        b = det_box[v].astype(np.float64)
        if size > 0:
            rel.append([*(0.5 * (b[:2] + b[2:]) - c) / size, (b[2] - b[0]) / size, (b[3] - b[1]) / size])
    if not rel:
        return None
    off_u, off_v, w, h = np.median(np.asarray(rel), axis=0)
    out = np.zeros((len(boxes), 4), dtype=np.int64)
    size_px = rend.images.shape[2]
    for v, (c, size) in enumerate(boxes):
        cu, cv = c[0] + off_u * size, c[1] + off_v * size
        box = np.rint([cu - 0.5 * w * size, cv - 0.5 * h * size, cu + 0.5 * w * size, cv + 0.5 * h * size])
        out[v] = np.clip(box, 0, size_px - 1).astype(np.int64)
    return out


def _tiles(images, rend, box_source, box, pts2d, fused: lift.Fused, tile: int):
    """QA tiles (``tile`` px): the predictor's points (yellow; the contour ones orange), the
    fused 3D points re-projected (cyan; valid contour points magenta) and the face box
    (white: the detector's, blue: from geometry), drawn after resizing so they stay visible."""
    from PIL import Image, ImageDraw

    for v in range(len(rend.view_names)):
        k = tile / images.shape[2]
        img = np.asarray(Image.fromarray(images[v]).resize((tile, tile), Image.BILINEAR))
        if box_source[v]:
            im = Image.fromarray(img)
            b = (box[v].astype(np.float64) + 0.5) * k - 0.5
            ImageDraw.Draw(im).rectangle(
                list(b), outline=(255, 255, 255) if box_source[v] == DETECTOR else BLUE
            )
            img = np.asarray(im)
            p = (pts2d[v] + 0.5) * k - 0.5
            img = draw_points(img, p[INNER], YELLOW, radius=1.6)
            img = draw_points(img, p[CONTOUR], ORANGE, radius=1.6)
        for idx, colour in ((INNER, CYAN), (CONTOUR, MAGENTA)):
            ok = idx[fused.valid[idx]]
            if len(ok):
                uv, _ = project(rend.K[v], rend.c2w[v], fused.points[ok])
                img = draw_points(img, (uv + 0.5) * k - 0.5, colour, radius=1.0)
        yield img


QA_LEGEND = (
    (YELLOW, "predictor's 68 points (inner)"),
    (ORANGE, "predictor's contour points"),
    (CYAN, "fused 3D landmark, re-projected"),
    (MAGENTA, "fused contour point (valid)"),
    (GREEN, "frame: view used (detector's box)"),
    (BLUE, "frame: view used (box from geometry)"),
    (ORANGE, "frame: points but unused"),
    (RED, "frame: no face"),
)


def _predict(images: np.ndarray, boxes: np.ndarray, views, cfg: Config, pts2d: np.ndarray) -> None:
    for v in views:
        pts2d[v] = face2d.landmarks68(images[v], tuple(int(x) for x in boxes[v]), cfg.subpixel)


def _lift_and_fuse(caster, rend, pts2d, has_pts, box_source, cfg, to_units, depth, contour_opts):
    """Lift every view with points, fuse the inner landmarks (weighted) and the contour
    (``rend``: a :class:`headprep.stages.face_view.ViewSet`)."""
    cast2d, rim = mouth_gap.bridge(
        pts2d, has_pts, depth, rend.mask, rend.K, cfg.lip_gap_m * to_units, cfg.lip_gap_depth_m * to_units
    )
    lifts = lift.lift_views(
        caster,
        rend.K,
        rend.c2w,
        np.nan_to_num(cast2d),
        has_pts,
        cfg.max_angle_deg,
        depth=depth,
        mask=rend.mask,
        hole_tol=cfg.hole_tol_m * to_units,
        window=cfg.hole_window_px,
        contour=contour_opts,
        rim=rim,
    )
    centres = rend.c2w[:, :3, 3]
    box_w = np.where(box_source == GEOMETRY, cfg.geometry_box_weight, 1.0)
    is_face = np.array([n == face_view.FACE_VIEW for n in rend.view_names])
    box_w = np.where(is_face, cfg.face_view_weight, box_w)  # its box is from geometry by design
    fuse = lambda w: lift.fuse(  # noqa: E731
        caster,
        lifts,
        cfg.outlier_k,
        cfg.outlier_floor_m * to_units,
        cfg.min_views,
        cfg.backoff_m * to_units,
        weights=w,
        index=INNER,
        point=cfg.fuse_point,
    )
    # Facing weights alone first: they give the face's front, which the view weights need.
    first = fuse(lift.view_weights(lifts, np.zeros(len(centres)), box_w, cfg.facing_power, 0.0))
    forward = lift.face_forward(first.points, first.valid, centres[has_pts])
    target = (
        first.points[INNER][first.valid[INNER]].mean(axis=0) if first.valid[INNER].any() else centres.mean(0)
    )
    angles = lift.view_angles(forward, centres, target)
    fused = fuse(lift.view_weights(lifts, angles, box_w, cfg.facing_power, cfg.frontal_power))
    if contour_opts is None:
        return lifts, fused, angles
    # The face view is not a contour view: it sees the outline from within a few degrees
    # of the ring's front view, so its vote would make two near-frontal lifts "agree"
    # where only one independent view saw the outline there.
    ring_angles = np.where(is_face, np.inf, angles)
    fused = lift.fuse_contour(
        lifts,
        caster,
        CONTOUR,
        ring_angles,
        cfg.contour_max_deg,
        cfg.contour_agree_m * to_units,
        cfg.contour_min_views,
        fused,
    )
    return lifts, fused, angles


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
    ring = rend
    rend = face_view.ViewSet.of_render(ring, use_lit)  # what is read of the render below
    images = rend.images
    score, box, pts2d = detect_views(images, rend.mask, cfg)
    has_det = np.isfinite(score)
    box_source = np.where(has_det, DETECTOR, 0).astype(np.int8)
    if not has_det.any() and cfg.cnn_fallback:
        score, box, pts2d = detect_views(images, rend.mask, cfg, cnn=True)
        has_det = np.isfinite(score)
        box_source = np.where(has_det, CNN, 0).astype(np.int8)
        if has_det.any():
            LOG.info(
                "landmarks %s: HOG found no face; the CNN detector found %d", scan.scan_id, has_det.sum()
            )
    if not has_det.any():
        where = f" ({scan.source})" if scan.source else ""
        raise StageError(
            "E611",
            f"scan {scan.scan_id!r}{where}: no face found in any of the {len(rend.view_names)} views tried"
            f"{' (HOG and CNN detectors)' if cfg.cnn_fallback else ''}"
            f" ({', '.join(rend.view_names)}; up={ring.up}, forward={ring.forward} from "
            f"{ring.axes_source}, unit={scan.unit})",
            "check the scan's up/forward axes and unit in the manifest (or let render probe them), "
            "and that the scan is a head with the face visible",
        )
    caster = MeshRaycaster.shared(scan.vertices, scan.faces)
    choice = find_unit(scan, caster, rend, pts2d, has_det, cfg)
    to_units = 1.0 / choice.m_per_unit
    depth = rend.depth  # scan units
    # First pass without the contour: the inner points give the boxes from geometry and
    # the region of the head where the outlines are looked for.
    _, fused, _ = _lift_and_fuse(caster, rend, pts2d, has_det, box_source, cfg, to_units, depth, None)
    inner = fused.points[INNER][fused.valid[INNER]]
    if cfg.face_view and len(inner) >= 6:
        more = _with_face_view(scan, caster, ring, rend, fused, has_det, use_lit)
        if more is not None:
            rend, images, depth = more, more.images, more.depth
            # The detector searches the face view only around where the face projects.
            s, b, p = detect_views(images[-1:], _face_window(rend, inner, box, has_det)[None], cfg)
            score, box, pts2d = (
                np.concatenate([score, s]),
                np.concatenate([box, b]),
                np.concatenate([pts2d, p]),
            )
            has_det = np.isfinite(score)
            box_source = np.append(box_source, np.int8(DETECTOR if has_det[-1] else 0))
    if cfg.geometry_boxes and len(inner) >= 6:
        geo = geometry_boxes(rend, inner, box, has_det)
        if geo is not None:
            redo = [
                v
                for v in range(len(box))
                if rend.mask[v].any() and (not has_det[v] or _iou(box[v], geo[v]) < cfg.box_agree_iou)
            ]
            box[redo] = geo[redo]
            box_source[redo] = GEOMETRY
            _predict(images, box, redo, cfg, pts2d)
    contour_opts = None
    if len(inner):
        # Outlines are looked for on the head around the face only: the normals are those of
        # the faces within 2x the inner landmarks' extent (zero elsewhere: no outline there).
        centre = inner.mean(axis=0)
        reach = 2.0 * np.linalg.norm(inner - centre, axis=1).max()
        near = np.linalg.norm(scan.vertices - centre, axis=1) <= reach
        contour_opts = lift.ContourOptions(
            CONTOUR,
            vertex_normals(scan.vertices, scan.faces[near[scan.faces].any(axis=1)]),
            cfg.contour_radius_px,
            cfg.contour_step_m * to_units,
            cfg.contour_vis_tol_m * to_units,
        )
    lifts, fused, angles = _lift_and_fuse(
        caster, rend, pts2d, box_source > 0, box_source, cfg, to_units, depth, contour_opts
    )
    detected = box_source > 0
    if not fused.valid.any():
        raise StageError(
            "E612",
            f"scan {scan.scan_id!r}: faces found in {int(detected.sum())} views but no "
            "landmark ray hit the mesh facing the camera",
            "check that the render output is of this scan's geometry (rerun render)",
        )
    residual = np.full((len(box), N_LMK), np.nan)
    for v in np.flatnonzero(detected):
        uv, _ = project(rend.K[v], rend.c2w[v], fused.points)
        residual[v, fused.valid] = np.linalg.norm(uv - pts2d[v], axis=1)[fused.valid]
    warnings = []
    if choice.flags:
        warnings.append(f"{choice.describe()}: {', '.join(choice.flags)}")
    if (~fused.valid[INNER]).any():
        warnings.append(f"{int((~fused.valid[INNER]).sum())} inner landmarks could not be lifted")
    sheet = _sheet(images, rend, box_source, box, pts2d, fused, score, residual)
    return Output(
        scan_id=scan.scan_id,
        unit=choice.unit,
        view_names=tuple(rend.view_names),
        score=score,
        detected=detected,
        box_source=box_source,
        box=box,
        pts2d=pts2d,
        K=np.asarray(rend.K, dtype=np.float64),
        c2w=np.asarray(rend.c2w, dtype=np.float64),
        lift_ok=lifts.ok & detected[:, None],
        lift_kind=np.where(detected[:, None], lifts.kind, 0).astype(np.int8),
        lift_points=np.where(lifts.hit[..., None], lifts.points, 0.0),
        lmk3d=fused.points,
        valid=fused.valid,
        spread=fused.spread,
        face_ids=fused.face_id,
        bary=fused.bary,
        used=fused.used,
        weight=fused.weight,
        residual2d=residual,
        view_angle_deg=angles,
        reason=fused.reason,
        qa_sheet=sheet,
        image_kind="lit" if use_lit else "unlit",
        warnings=tuple(warnings),
        m_per_unit=choice.m_per_unit,
        unit_source=choice.source,
        declared_unit=choice.declared,
        unit_estimate=choice.estimate,
    )


def _face_window(views, inner: np.ndarray, box: np.ndarray, has_det: np.ndarray) -> np.ndarray:
    """The face view's mask cut to its box from geometry grown by half its size each way
    (the whole mask when no box can be made)."""
    mask = views.mask[-1]
    geo = geometry_boxes(
        views, inner, np.vstack([box, np.zeros((1, 4), np.int64)]), np.append(has_det, False)
    )
    if geo is None:
        return mask
    x0, y0, x1, y1 = geo[-1]
    gx, gy = (x1 - x0) // 2, (y1 - y0) // 2
    window = np.zeros_like(mask)
    window[max(y0 - gy, 0) : y1 + gy + 1, max(x0 - gx, 0) : x1 + gx + 1] = True
    return mask & window


def _with_face_view(scan, caster, ring, views, fused, has_det, use_lit):
    """The views with the face view appended, or None (no face front, no lighting to match,
    or nothing seen)."""
    forward = lift.face_forward(fused.points, fused.valid, views.c2w[has_det, :3, 3])
    if forward is None:
        return None
    if use_lit and ring.ambient is None:
        LOG.info("landmarks %s: no face view (the render entry does not say its lighting)", scan.scan_id)
        return None
    target = fused.points[INNER][fused.valid[INNER]].mean(axis=0)
    return face_view.render_face_view(scan, caster, ring, views, target, forward, use_lit)


def _sheet(images, rend, box_source, box, pts2d, fused, score, residual) -> np.ndarray:
    """The QA contact sheet with its legend under it."""

    def label(v: int, name: str) -> str:
        if not box_source[v]:
            return f"{name} no face"
        src = {DETECTOR: f"s={score[v]:.2f}", CNN: f"cnn={score[v]:.2f}"}.get(int(box_source[v]), "geom box")
        r = residual[v][np.isfinite(residual[v])]
        res = f" r={np.median(r):.1f}px" if len(r) else ""
        return f"{name} {src} used {int(fused.used[:, v].sum())}{res}"

    def frame(v: int):
        if fused.used[:, v].any():
            return BLUE if box_source[v] == GEOMETRY else GREEN
        return ORANGE if box_source[v] else RED

    n = len(rend.view_names)
    sheet = contact_sheet(
        list(_tiles(images, rend, box_source, box, pts2d, fused, QA_TILE)),
        [label(v, name) for v, name in enumerate(rend.view_names)],
        [frame(v) for v in range(n)],
        tile=QA_TILE,
        cols=4,
    )
    return legend(sheet, QA_LEGEND)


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
