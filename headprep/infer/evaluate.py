"""``headprep evaluate``: GANHead's Table 2 on the scans of a manifest.

Rows (methods), as in the paper's fitting comparison:

- **FLAME**: the fitted FLAME mesh of the ``fit-flame`` stage, moved to the training frame
  with the ``sample`` stage's ``T_flame_to_train`` and sampled area-uniformly
  (``n_points``). FLAME has no colour, so its colour distance is not applicable (NaN in
  the JSON, ``--`` in the tables), as in the paper.
- **GANHead**: the model's reconstruction of the scan, when fit-scan results are given
  (``recon_dir``); otherwise the row is skipped with a message.

Ground truth: the ``sample`` stage's area-uniform scan surface points ``surf_points`` and
their colours ``surf_colors`` (training frame, [0, 1]), randomly subsampled to
``n_points`` when there are more. Metrics are those of :mod:`headprep.infer.metrics`
(by default frame FLAME6, Chamfer x 10^-2 units, F-score in percent at 0.05 units = 8.33
mm, colour x 255), for the full avatar and the face region, averaged over the scans (the
mean of per-scan values, as the paper's test-set means).

**Table-2 protocol switches** (:class:`EvalSettings`; ``headprep evaluate --frame
--chamfer --color-unit --face-rule --face-crop``). The paper states none of them; the
defaults are the readings under which its own FLAME row (full 4.883e-2 / 72.78 %, face
1.755e-2 / 89.59 %) describes a plausible FLAME fit:

============ ================================ ========== ==========================================
switch       values                           default    why the default
============ ================================ ========== ==========================================
frame        ``flame6``: training frame        flame6     FLAME6: the FLAME row's Chamfer is 8.1 mm
             (FLAME m x 6), ``flame_m``: FLAME            full / 2.9 mm face (FLAME has no hair or
             metres, ``mm``: FLAME millimetres            shoulders; a good face fit); in metres it
                                                          would be 49 / 18 mm, and the 0.05 threshold
                                                          (5 cm) would put the face F-score near 100,
                                                          not 89.59. GANHead fits in FLAME6 too.
chamfer      ``l1``: (acc + comp) / 2,         l1         squared distances make the face row an RMS
             ``l1_sum``: acc + comp,                      of 15.6 (l2sq_sum) to 22 mm (l2sq), no fit
             ``l2sq`` / ``l2sq_sum``: the same            that scores 89.59 % within 8.3 mm. Between
             with squared distances                       the L1 two the face row decides: a mean
                                                          directional distance of 2.9 mm (l1) gives
                                                          94-98 % within 8.3 mm for exponential to
                                                          half-normal tails, 1.46 mm (l1_sum) gives
                                                          99.7-100 %; the paper has 89.59 (heavier
                                                          tail still, nearer l1). l1 is also
                                                          Occupancy Networks' "Chamfer-L1".
color_unit   ``8bit`` (x 255), ``percent``     8bit       the table's 6.4-8.8 exceed the largest
             (x 100), ``unit`` (x 1),                     possible RGB distance in [0, 1] (1.73)
             ``signed`` (x 2, [-1, 1])                    and in [-1, 1] (3.46); 8-bit levels (2.5-
                                                          3.5 % of full scale) and percent both fit;
                                                          8-bit is how images store colour.
face_rule    ``flame_face``, ``z_half``        flame_face one region for every method, taken from
                                                          the scan's fitted FLAME (FLAME's own face
                                                          mask); z_half is GANHead's *sampling*
                                                          rule (more samples in front), which takes
                                                          in ears, forehead and hair in front.
face_crop    False: region queries against     False      a face point next to the region border is
             the whole other set; True: both              not charged for a neighbour just outside.
             sets cropped first
============ ================================ ========== ==========================================

The frame is a scale of the training frame (:attr:`~headprep.infer.metrics.EvalFrame.from_train`):
the point sets are scaled after the face masks are found (in the training frame, where
``z_half`` is defined), and ``threshold`` is in the chosen frame's units (the paper's
0.05 read in that frame). ``l2sq`` Chamfers are in squared frame units (their ``*_mm``
columns are not lengths). Every result records the switches.

Face region (``face_rule``): ``"flame_face"`` (default): a point whose nearest vertex of
the scan's fitted FLAME mesh (training frame) lies in the FLAME ``face`` mask;
``"z_half"``: GANHead's sampling rule, training-frame ``z > z_max / 2`` with ``z_max`` of
the scan's points. Both sets of a scan use the same rule and the same reference.

Reconstruction files (``recon_dir``, training frame), first found of:
``<recon_dir>/<scan_id>/recon.npz`` with ``points`` (N, 3) and optionally ``colors``
(N, 3) in [0, 1] (any method); ``posed.ply``, what ``headprep.infer.fit_scan`` writes into
its output folder (the fitted canonical mesh skinned to the scan's fitted pose, vertex
colours); any other ``*.ply`` / ``*.obj`` but ``canonical.ply``. Meshes are sampled
area-uniformly (``n_points``) with colours interpolated from the vertex colours; a mesh
with one colour everywhere (a stage-1 model has no texture net: grey) gets no colour
distance.

Outputs: ``evaluation.json`` (settings, per-method means, per-scan values, skipped scans),
``evaluation.csv`` (one row per method) and ``evaluation_per_scan.csv``.

Error codes: E751 no scan of the manifest has cached ``fit-flame`` + ``sample`` outputs;
E752 ``face_rule = "flame_face"`` but the FLAME model has no ``face`` mask; E753 a
reconstruction file is malformed.
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from headprep.artifacts import load_npz
from headprep.cache import Cache
from headprep.errors import HeadprepError, StageError
from headprep.geometry.frames import apply
from headprep.geometry.mesh_sampling import bary_points, face_areas_normals, sample_area
from headprep.infer import metrics as M
from headprep.pipeline.outputs import config_keys, find_outputs, load_outputs

LOG = logging.getLogger("headprep")
METHOD_FLAME = "FLAME"
METHOD_MODEL = "GANHead"
REGIONS = ("full", "face")
COLUMNS = ("cd_full", "cd_face", "fscore_full", "fscore_face", "color_full", "color_face")


FACE_RULES = ("flame_face", "z_half")


@dataclass(frozen=True)
class EvalSettings:
    """Evaluation settings (recorded in ``evaluation.json``; the switches: module docstring).

    Attributes:
        n_points: points per set and scan (scan samples are subsampled, meshes sampled).
        threshold: F-score threshold in ``frame`` units (0.05 FLAME6 units = 8.33 mm).
        frame: "flame6", "flame_m" or "mm" (:data:`headprep.infer.metrics.FRAMES`).
        chamfer: "l1", "l1_sum", "l2sq" or "l2sq_sum" (:func:`headprep.infer.metrics.chamfer_of`).
        color_unit: "8bit", "percent", "unit" or "signed" (:data:`headprep.infer.metrics.COLOR_UNITS`).
        face_rule: "flame_face" or "z_half" (module docstring).
        crop_targets: face metrics with both sets cropped (True) or region queries only.
        flame_drop_regions: FLAME mask regions left out of the FLAME row's mesh.
        seed: base seed of the point sampling (each scan derives its own).
        latest: use each scan's most recent cached outputs instead of the config's keys.
    """

    n_points: int = 100_000
    threshold: float = M.DEFAULT_THRESHOLD
    frame: Literal["flame6", "flame_m", "mm"] = "flame6"
    chamfer: Literal["l1", "l1_sum", "l2sq", "l2sq_sum"] = "l1"
    color_unit: Literal["8bit", "percent", "unit", "signed"] = "8bit"
    face_rule: Literal["flame_face", "z_half"] = "flame_face"
    crop_targets: bool = False
    flame_drop_regions: tuple[str, ...] = ()
    seed: int = 0
    latest: bool = False

    def __post_init__(self) -> None:
        for name, allowed in (
            ("frame", tuple(M.FRAMES)),
            ("chamfer", M.CHAMFER_VARIANTS),
            ("color_unit", tuple(M.COLOR_UNITS)),
            ("face_rule", FACE_RULES),
        ):
            if getattr(self, name) not in allowed:
                raise HeadprepError(
                    "E902", f"evaluate {name} {getattr(self, name)!r}", f"one of {', '.join(allowed)}"
                )

    @property
    def color_scale(self) -> float:
        """Factor on RGB distances of colours in [0, 1] (255 for ``8bit``)."""
        return M.COLOR_UNITS[self.color_unit]

    @property
    def eval_frame(self) -> M.EvalFrame:
        """The :class:`~headprep.infer.metrics.EvalFrame` of ``frame``."""
        return M.FRAMES[self.frame]


@dataclass
class EvalResult:
    """Per-method means, per-scan values and skipped scans."""

    settings: EvalSettings
    frame: M.EvalFrame
    means: dict[str, dict[str, float]] = field(default_factory=dict)  # method -> column -> mean
    n_scans: dict[str, int] = field(default_factory=dict)  # method -> scans averaged
    per_scan: list[dict] = field(default_factory=list)  # {scan_id, method, full: {...}, face: {...}}
    skipped: list[dict] = field(default_factory=list)  # {scan_id, method, reason}
    notes: list[str] = field(default_factory=list)
    recon_dir: str | None = None  # where the model row's reconstructions came from


# ---------------------------------------------------------------------------- point sets


def scan_rng(seed: int, scan_id: str, what: str) -> np.random.Generator:
    digest = hashlib.sha256(f"{scan_id}\0evaluate\0{what}".encode()).digest()
    return np.random.default_rng([seed, int.from_bytes(digest[:8], "little")])


def sample_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    n: int,
    rng: np.random.Generator,
    vertex_colors: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """``n`` area-uniform points on a mesh (and colours interpolated from vertex colours)."""
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    areas, _ = face_areas_normals(V, F)
    fid, bary = sample_area(V, F, n, rng, areas=areas)
    colors = (
        None if vertex_colors is None else bary_points(np.asarray(vertex_colors, np.float64), F, fid, bary)
    )
    return bary_points(V, F, fid, bary), colors


def subsample(points, colors, n: int, rng: np.random.Generator):
    """At most ``n`` rows of (points, colours), drawn without replacement."""
    if len(points) <= n:
        return np.asarray(points, np.float64), None if colors is None else np.asarray(colors, np.float64)
    idx = np.sort(rng.choice(len(points), n, replace=False))
    return np.asarray(points, np.float64)[idx], None if colors is None else np.asarray(colors, np.float64)[
        idx
    ]


def flame_face_drop(faces: np.ndarray, flame, regions: tuple[str, ...]) -> np.ndarray:
    """Faces of the FLAME mesh kept for the FLAME row (those not touching a dropped region)."""
    if not regions:
        return faces
    drop = np.zeros(int(faces.max()) + 1, dtype=bool)
    drop[flame.region_vertices(*regions)] = True
    return faces[~drop[faces].any(axis=1)]


def recon_mesh_path(d: Path) -> Path | None:
    """fit-scan's ``posed.ply`` in ``d``, else the first other mesh (``canonical.ply`` never:
    it is in the canonical pose, not the scan's)."""
    if (d / "posed.ply").is_file():
        return d / "posed.ply"
    meshes = sorted(p for p in [*d.glob("*.ply"), *d.glob("*.obj")] if p.name != "canonical.ply")
    return meshes[0] if d.is_dir() and meshes else None


def load_recon(recon_dir: Path, scan_id: str, n: int, rng: np.random.Generator):
    """A method's reconstruction of a scan as (points, colours or None), or None if absent."""
    d = Path(recon_dir) / scan_id
    npz = d / "recon.npz"
    if npz.is_file():
        arrays = load_npz(npz)
        pts = arrays.get("points")
        cols = arrays.get("colors")
        if (
            pts is None
            or pts.ndim != 2
            or pts.shape[1] != 3
            or (cols is not None and cols.shape != pts.shape)
        ):
            raise StageError(
                "E753",
                f"scan {scan_id!r}: {npz} needs 'points' (N, 3) and optional 'colors' (N, 3)",
                "rewrite it with headprep.artifacts.save_npz",
            )
        return subsample(pts, cols, n, rng)
    mesh_path = recon_mesh_path(d)
    if mesh_path is None:
        return None
    import trimesh

    try:
        mesh = trimesh.load(mesh_path, process=False, force="mesh")
    except Exception as exc:
        raise StageError(
            "E753", f"scan {scan_id!r}: cannot read {mesh_path}: {exc}", "re-run fit-scan"
        ) from exc
    if len(mesh.faces) == 0:
        raise StageError("E753", f"scan {scan_id!r}: {mesh_path} has no triangles", "re-run fit-scan")
    vc = None
    if getattr(mesh.visual, "kind", None) == "vertex":
        vc = np.asarray(mesh.visual.vertex_colors, dtype=np.float64)[:, :3] / 255.0
        if np.ptp(vc, axis=0).max() == 0:  # one colour everywhere (a model without texture net)
            LOG.info(
                "scan %s: %s has a single vertex colour; colour distance not applicable", scan_id, mesh_path
            )
            vc = None
    return sample_mesh(mesh.vertices, mesh.faces, n, rng, vc)


# ---------------------------------------------------------------------------- evaluation


def face_mask(settings: EvalSettings, points: np.ndarray, flame_train: np.ndarray, face_ids, gt: np.ndarray):
    """(N,) bool face region of ``points`` under ``settings.face_rule`` (module docstring)."""
    if settings.face_rule == "z_half":
        return M.face_mask_z_half(points, float(gt[:, 2].max()))
    return M.face_mask_from_mesh(points, flame_train, face_ids)


def evaluate_scan(
    fit, sample, flame, settings: EvalSettings, scan_id: str, recon: tuple | None = None
) -> dict[str, dict[str, M.RegionMetrics]]:
    """Table-2 metrics of one scan: method -> region -> :class:`~headprep.infer.metrics.RegionMetrics`."""
    gt, gt_c = subsample(
        sample.surf_points, sample.surf_colors, settings.n_points, scan_rng(settings.seed, scan_id, "gt")
    )
    flame_train = apply(np.asarray(sample.T_flame_to_train), np.asarray(fit.vertices, np.float64))
    faces = flame_face_drop(np.asarray(fit.faces, np.int64), flame, settings.flame_drop_regions)
    fl, _ = sample_mesh(flame_train, faces, settings.n_points, scan_rng(settings.seed, scan_id, "flame"))
    face_ids = None
    if settings.face_rule == "flame_face":
        face_ids = flame.region_vertices("face") if flame is not None else np.zeros(0, np.int64)
        if len(face_ids) == 0:
            raise StageError(
                "E752",
                f"scan {scan_id!r}: face_rule 'flame_face' needs the FLAME model's 'face' mask "
                f"({getattr(flame, 'name', 'no model')!r} has none)",
                "add FLAME_masks.pkl to the FLAME folder or pass --face-rule z_half",
            )
    methods = {METHOD_FLAME: (fl, None)}
    if recon is not None:
        methods[METHOD_MODEL] = recon
    out = {}
    gt_mask = face_mask(settings, gt, flame_train, face_ids, gt)  # masks in the training frame
    k = settings.eval_frame.from_train  # then lengths in the chosen frame
    kw = dict(
        threshold=settings.threshold,
        color_scale=settings.color_scale,
        crop_targets=settings.crop_targets,
        chamfer_variant=settings.chamfer,
    )
    for name, (pts, cols) in methods.items():
        mask = face_mask(settings, pts, flame_train, face_ids, gt)
        p, g = k * np.asarray(pts, np.float64), k * gt
        out[name] = {
            "full": M.region_metrics(p, g, pred_colors=cols, gt_colors=gt_c, **kw),
            "face": M.region_metrics(
                p, g, pred_colors=cols, gt_colors=gt_c, pred_mask=mask, gt_mask=gt_mask, **kw
            ),
        }
    return out


def columns(row: dict) -> dict[str, float]:
    """A per-scan row's six table values ``cd_full, cd_face, fscore_*, color_*`` (frame units)."""
    attr = {"cd": "chamfer", "fscore": "fscore", "color": "color"}
    return {f"{k}_{r}": float(row[r][attr[k]]) for k in attr for r in REGIONS}


def evaluate(
    cfg,
    manifest,
    cache_root: Path,
    rows,
    settings: EvalSettings = EvalSettings(),
    recon_dir: Path | None = None,
    flame=None,
) -> EvalResult:
    """Evaluate every scan of ``rows`` with cached ``fit-flame`` + ``sample`` outputs.

    Args:
        cfg: the pipeline config (stage keys, FLAME source).
        manifest: the manifest of ``rows``.
        cache_root: the stage cache.
        rows: manifest rows to evaluate (e.g. the test split).
        settings: :class:`EvalSettings`.
        recon_dir: fit-scan results (module docstring), or None to skip the model row.
        flame: the FLAME model (default: ``get_flame(cfg.flame)`` when the face rule needs it).

    Returns:
        :class:`EvalResult`. Raises E751 when no scan could be evaluated.
    """

    cache = Cache(cache_root)
    result = EvalResult(
        settings, settings.eval_frame, recon_dir=None if recon_dir is None else str(recon_dir)
    )
    if flame is None and settings.face_rule == "flame_face":
        from headprep.flame.source import get_flame

        flame = get_flame(cfg.flame)
    if recon_dir is None:
        result.notes.append(
            f"{METHOD_MODEL} row skipped: no fit-scan results given (run 'headprep fit-scan --checkpoint "
            "CKPT --manifest M --split test --out DIR', then 'headprep evaluate --recon DIR')"
        )
    for row in rows:
        sid = row.scan_id
        stages = ("fit-flame", "sample")
        try:
            keys = None if settings.latest else config_keys(row, stages, cfg, manifest.root)
            entries = find_outputs(cache, sid, stages, keys)
        except HeadprepError as exc:
            result.skipped.append({"scan_id": sid, "method": "*", "reason": str(exc)})
            continue
        missing = [s for s, e in entries.items() if e is None]
        if missing:
            result.skipped.append(
                {"scan_id": sid, "method": "*", "reason": f"no cached {', '.join(missing)} output"}
            )
            continue
        outs = load_outputs(entries)
        fit, sample = outs["fit-flame"], outs["sample"]
        recon = None
        if recon_dir is not None:
            recon = load_recon(recon_dir, sid, settings.n_points, scan_rng(settings.seed, sid, "recon"))
            if recon is None:
                why = f"no reconstruction in {Path(recon_dir) / sid}"
                result.skipped.append({"scan_id": sid, "method": METHOD_MODEL, "reason": why})
        for method, regions in evaluate_scan(fit, sample, flame, settings, sid, recon).items():
            result.per_scan.append(
                {"scan_id": sid, "method": method, **{r: regions[r].as_dict() for r in REGIONS}}
            )
    if not result.per_scan:
        raise HeadprepError(
            "E751",
            f"no scan of {getattr(manifest, 'path', None) or 'the manifest'} has cached fit-flame + "
            f"sample outputs ({len(rows)} scans looked at)",
            "run 'headprep run --until sample' with the same --config (or pass --latest)",
        )
    _means(result)
    return result


def _means(result: EvalResult) -> None:
    """Per-method means over the scans that every method has (a fair comparison, as the
    paper's common test set); what that leaves out goes into the notes."""
    methods = list(dict.fromkeys(r["method"] for r in result.per_scan))
    scans = {m: {r["scan_id"] for r in result.per_scan if r["method"] == m} for m in methods}
    common = set.intersection(*scans.values())
    for method in methods:
        vals = [columns(r) for r in result.per_scan if r["method"] == method and r["scan_id"] in common]
        result.n_scans[method] = len(vals)
        result.means[method] = {c: _nanmean([v[c] for v in vals]) for c in COLUMNS}
        if len(scans[method]) > len(common):
            left = ", ".join(sorted(scans[method] - common))
            result.notes.append(
                f"{method}: means over the {len(common)} scans every method has; per-scan values "
                f"also for {left}"
            )


def _nanmean(x: list[float]) -> float:
    a = np.asarray(x, dtype=np.float64)
    return float(np.nanmean(a)) if np.isfinite(a).any() else float("nan")
