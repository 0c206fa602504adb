"""Reconstruction metrics of GANHead's Table 2: symmetric Chamfer, F-score, colour distance.

The paper (ganhead_paper.tex, section 4.4, Table 2) reports for a method's reconstruction
``P`` of a test scan ``G``, over the full avatar and over the face region:

- **Ch.**: symmetric Chamfer distance, printed x 10^-2;
- **F-Score** at a threshold of 0.05;
- **Color**: symmetric colour distance.

It states neither the frame, the Chamfer variant nor the colour unit. What we infer and
use (each choice is an explicit parameter or documented convention below):

- **Frame and length unit**: GANHead fits and evaluates in its training frame FLAME6
  (FLAME metres x 6, template z-range centred; :func:`headprep.geometry.frames.flame_to_train`),
  where 1 unit = 1/6 m = 166.7 mm. The table's values only make sense there: the FLAME
  row's full-avatar Chamfer 4.883e-2 is 8.1 mm in FLAME6 (49 mm in metres would be no
  fit at all), its face Chamfer 1.755e-2 is 2.9 mm, and the F-score threshold 0.05 is
  8.3 mm (in metres, 5 cm, every face point would pass and F would be ~100). Every
  length here is in the units of the points passed in; :class:`EvalFrame` names the
  frame and converts to millimetres (``units_per_metre``, 6 for FLAME6).
- **Chamfer**: the L1 (unsquared) variant, the mean of the two directional mean
  nearest-neighbour distances: ``CD = (mean_p d(p, G) + mean_g d(g, P)) / 2``. Squared
  distances would put the FLAME row at sqrt(4.9e-2) = 0.22 units = 37 mm, which is not a
  FLAME fit. With the ``/ 2`` a copy of a set shifted by ``d`` (sparser than ``2 d``) has
  ``CD = d``.
- **F-score** (Tatarchenko et al. 2019): precision = share of ``P`` within ``tau`` of
  ``G`` (strictly ``d < tau``), recall = share of ``G`` within ``tau`` of ``P``,
  ``F = 2 P R / (P + R)``, in **percent** (0-100, as the table: 72.78, 99.23); 0 when both
  are 0.
- **Colour distance**: the Euclidean RGB distance between a point's colour and the colour
  of its geometric nearest neighbour in the other set, averaged over each set, then the
  two directions averaged (as the Chamfer). Colours come in [0, 1]; the distance is
  multiplied by ``color_scale``, 255 by default (8-bit levels; the table's 6-9 would be
  2.5-3.5 % of full scale). This unit is a guess; it is recorded with every result.
- **Face region**: a boolean mask per point on each set. By default a direction's queries
  are restricted to the region while their nearest neighbours are searched in the whole
  other set (``crop_targets=False``), so a face point next to the region border is not
  charged for a neighbour that lies just outside it; ``crop_targets=True`` crops both
  sets to the region first.

The other readings are switches (what :mod:`headprep.infer.evaluate` exposes, with the
defaults argued there): :data:`FRAMES` (``flame6`` default, ``flame_m``, ``mm``),
:data:`CHAMFER_VARIANTS` (``l1`` default, ``l1_sum``, ``l2sq``, ``l2sq_sum``) and
:data:`COLOR_UNITS` (``8bit`` default, ``percent``, ``unit``, ``signed``).

Nearest neighbours: :class:`scipy.spatial.cKDTree` (exact, float64). Points are compared
as given; sampling density sets a floor (two independent samplings of the same surface
have a Chamfer of about half the mean point spacing).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial import cKDTree

DEFAULT_THRESHOLD = 0.05  # F-score threshold, evaluation-frame units (FLAME6: 8.33 mm)
DEFAULT_COLOR_SCALE = 255.0  # colour distance in 8-bit levels (colours given in [0, 1])
FLAME6_UNITS_PER_METRE = 6.0  # GANHead's training frame: FLAME metres x 6
# Chamfer variants from the directional nearest-neighbour distances d_pg (reconstruction ->
# ground truth) and d_gp: the mean of the two means (default), their sum, and the same with
# squared distances (then the value is in frame units squared).
CHAMFER_VARIANTS = ("l1", "l1_sum", "l2sq", "l2sq_sum")
# Colour unit -> factor on the RGB distance of colours in [0, 1]: 8-bit levels (default),
# percent of full scale, [0, 1] itself, and [-1, 1] (the reference trainer's colour range,
# without its per-scan min-max normalisation).
COLOR_UNITS = {"8bit": 255.0, "percent": 100.0, "unit": 1.0, "signed": 2.0}


@dataclass(frozen=True)
class EvalFrame:
    """The frame metrics are computed in and its length unit.

    Attributes:
        name: human-readable frame name.
        units_per_metre: lengths in this frame per metre (6 for FLAME6, 1000 for mm).
    """

    name: str = "training (FLAME6: 6 x FLAME metres, template z-range centred)"
    units_per_metre: float = FLAME6_UNITS_PER_METRE

    def to_mm(self, length: float) -> float:
        """A length of this frame in millimetres."""
        return float(length) * 1000.0 / self.units_per_metre

    def from_mm(self, mm: float) -> float:
        """Millimetres as a length of this frame."""
        return float(mm) * self.units_per_metre / 1000.0

    @property
    def from_train(self) -> float:
        """Lengths of this frame per training-frame (FLAME6) length: the frames differ by a
        scale (and a shift, which no distance sees)."""
        return self.units_per_metre / FLAME6_UNITS_PER_METRE


# The frames lengths can be measured in (each a scale of the training frame).
FRAMES = {
    "flame6": EvalFrame(),
    "flame_m": EvalFrame("FLAME frame (metres)", 1.0),
    "mm": EvalFrame("FLAME frame in millimetres", 1000.0),
}


def chamfer_of(d_pg: np.ndarray, d_gp: np.ndarray, variant: str = "l1") -> float:
    """A Chamfer variant (:data:`CHAMFER_VARIANTS`) of the two directional distance arrays."""
    if variant not in CHAMFER_VARIANTS:
        raise ValueError(f"Chamfer variant {variant!r}: one of {', '.join(CHAMFER_VARIANTS)}")
    power = 2 if variant.startswith("l2sq") else 1
    a, b = _mean(np.asarray(d_pg) ** power), _mean(np.asarray(d_gp) ** power)
    return a + b if variant.endswith("_sum") else 0.5 * (a + b)


@dataclass(frozen=True)
class RegionMetrics:
    """Metrics of one region (lengths in evaluation-frame units; NaN = not applicable).

    Attributes:
        chamfer: symmetric Chamfer distance, by default L1 ``(acc + comp) / 2`` (the
            variant is the caller's: :func:`chamfer_of`).
        accuracy: mean distance of the reconstruction's points to the ground truth.
        completeness: mean distance of the ground truth's points to the reconstruction.
        fscore: F-score in percent at ``threshold``.
        precision / recall: percent of points within ``threshold`` (each direction).
        color: symmetric colour distance x ``color_scale``; NaN without colours on both sides.
        n_pred / n_gt: query points of each set in the region.
    """

    chamfer: float
    accuracy: float
    completeness: float
    fscore: float
    precision: float
    recall: float
    color: float
    n_pred: int
    n_gt: int

    def as_dict(self) -> dict:
        return asdict(self)


def nearest(queries: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact nearest neighbour of each query among ``targets`` (cKDTree).

    Returns:
        (distances (N,) float64, indices (N,) int64 into ``targets``).
    """
    q = np.asarray(queries, dtype=np.float64).reshape(-1, 3)
    t = np.asarray(targets, dtype=np.float64).reshape(-1, 3)
    if len(t) == 0:
        return np.full(len(q), np.inf), np.full(len(q), -1, dtype=np.int64)
    if len(q) == 0:
        return np.zeros(0), np.zeros(0, dtype=np.int64)
    d, i = cKDTree(t).query(q, k=1)
    return np.asarray(d, dtype=np.float64), np.asarray(i, dtype=np.int64)


def _mean(x: np.ndarray) -> float:
    return float(np.mean(x)) if len(x) else float("nan")


def fscore_from_distances(
    d_pred: np.ndarray, d_gt: np.ndarray, threshold: float
) -> tuple[float, float, float]:
    """(F, precision, recall) in percent from directional nearest-neighbour distances.

    Args:
        d_pred: (N,) distance of each reconstruction point to the ground truth.
        d_gt: (M,) distance of each ground-truth point to the reconstruction.
        threshold: a point counts when its distance is strictly below it.
    """
    if len(d_pred) == 0 or len(d_gt) == 0:
        return float("nan"), float("nan"), float("nan")
    p = 100.0 * float(np.mean(d_pred < threshold))
    r = 100.0 * float(np.mean(d_gt < threshold))
    f = 0.0 if p + r == 0 else 2.0 * p * r / (p + r)
    return f, p, r


def chamfer(pred: np.ndarray, gt: np.ndarray, variant: str = "l1") -> float:
    """Symmetric Chamfer distance, by default L1 ``(mean_p d(p, G) + mean_g d(g, P)) / 2``
    (units of the points; squared units for the ``l2sq`` variants)."""
    return region_metrics(pred, gt, chamfer_variant=variant).chamfer


def fscore(pred: np.ndarray, gt: np.ndarray, threshold: float = DEFAULT_THRESHOLD) -> float:
    """F-score in percent at ``threshold`` (units of the points)."""
    return region_metrics(pred, gt, threshold=threshold).fscore


def color_distance(
    pred: np.ndarray,
    pred_colors: np.ndarray,
    gt: np.ndarray,
    gt_colors: np.ndarray,
    color_scale: float = DEFAULT_COLOR_SCALE,
) -> float:
    """Symmetric colour distance: mean RGB L2 distance to the geometric nearest neighbour's
    colour, averaged over both directions, times ``color_scale`` (colours in [0, 1])."""
    return region_metrics(
        pred, gt, pred_colors=pred_colors, gt_colors=gt_colors, color_scale=color_scale
    ).color


def region_metrics(
    pred: np.ndarray,
    gt: np.ndarray,
    *,
    pred_colors: np.ndarray | None = None,
    gt_colors: np.ndarray | None = None,
    pred_mask: np.ndarray | None = None,
    gt_mask: np.ndarray | None = None,
    threshold: float = DEFAULT_THRESHOLD,
    color_scale: float = DEFAULT_COLOR_SCALE,
    crop_targets: bool = False,
    chamfer_variant: str = "l1",
) -> RegionMetrics:
    """All metrics of one region.

    Args:
        pred: (N, 3) reconstruction points, evaluation frame.
        gt: (M, 3) ground-truth (scan) points, same frame.
        pred_colors / gt_colors: (N, 3) / (M, 3) colours in [0, 1], or None (colour = NaN).
        pred_mask / gt_mask: (N,) / (M,) bool region of each point (None = all points).
        threshold: F-score threshold, frame units.
        color_scale: multiplies colour distances (255: 8-bit levels).
        crop_targets: False: region queries, nearest neighbours in the whole other set;
            True: both sets cropped to the region first.
        chamfer_variant: one of :data:`CHAMFER_VARIANTS` (``accuracy`` / ``completeness``
            stay the L1 means).

    Returns:
        :class:`RegionMetrics`.
    """
    pred = np.asarray(pred, dtype=np.float64).reshape(-1, 3)
    gt = np.asarray(gt, dtype=np.float64).reshape(-1, 3)
    pm = np.ones(len(pred), bool) if pred_mask is None else np.asarray(pred_mask, bool)
    gm = np.ones(len(gt), bool) if gt_mask is None else np.asarray(gt_mask, bool)
    if pm.shape != (len(pred),) or gm.shape != (len(gt),):
        raise ValueError(f"region masks {pm.shape} / {gm.shape} do not match the point sets")
    p_idx, g_idx = np.flatnonzero(pm), np.flatnonzero(gm)
    p_targets = p_idx if crop_targets else np.arange(len(pred))
    g_targets = g_idx if crop_targets else np.arange(len(gt))
    d_pg, j_pg = nearest(pred[p_idx], gt[g_targets])  # reconstruction -> ground truth
    d_gp, j_gp = nearest(gt[g_idx], pred[p_targets])  # ground truth -> reconstruction
    acc, comp = _mean(d_pg), _mean(d_gp)
    f, prec, rec = fscore_from_distances(d_pg, d_gp, threshold)
    color = float("nan")
    if pred_colors is not None and gt_colors is not None and len(p_idx) and len(g_idx):
        pc, gc = np.asarray(pred_colors, np.float64), np.asarray(gt_colors, np.float64)
        a = np.linalg.norm(pc[p_idx] - gc[g_targets[j_pg]], axis=1)
        b = np.linalg.norm(gc[g_idx] - pc[p_targets[j_gp]], axis=1)
        color = color_scale * 0.5 * (float(a.mean()) + float(b.mean()))
    return RegionMetrics(
        chamfer=chamfer_of(d_pg, d_gp, chamfer_variant),
        accuracy=acc,
        completeness=comp,
        fscore=f,
        precision=prec,
        recall=rec,
        color=color,
        n_pred=len(p_idx),
        n_gt=len(g_idx),
    )


def face_mask_from_mesh(
    points: np.ndarray, mesh_vertices: np.ndarray, region_vertices: np.ndarray
) -> np.ndarray:
    """(N,) bool: the mesh vertex nearest each point lies in the region (e.g. FLAME ``face``).

    Both sets of one scan take their region from the same mesh (the scan's fitted FLAME
    in the evaluation frame), so the region is defined the same way for every method.
    """
    in_region = np.zeros(len(mesh_vertices), dtype=bool)
    in_region[np.asarray(region_vertices, dtype=np.int64)] = True
    _, idx = nearest(points, mesh_vertices)
    return in_region[idx]


def face_mask_z_half(points: np.ndarray, z_max: float) -> np.ndarray:
    """(N,) bool GANHead's face rule: training-frame ``z > z_max / 2`` (``z_max`` of the scan)."""
    return np.asarray(points, dtype=np.float64)[:, 2] > z_max / 2.0
