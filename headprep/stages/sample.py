"""Stage ``sample``: occupancy, surface and multi-view training samples of one scan.

Everything is in the **training frame** (GANHead's FLAME6, :func:`flame_to_train`):
``T_scan_to_train = flame_to_train(flame.v_template) @ fit.T_scan_to_flame`` (scan units ->
FLAME metres -> x6 with the template z-range centred), stored in the Output with
``T_flame_to_train``. In this frame the scan coincides with FLAME6 of the fitted
parameters (``6 transl`` included).

1. **Occupancy** (reference/ganhead.md 2.4 item 4): ``n_near_face`` points from the face
   region and ``n_near_rest`` from the rest of the scan, each plus isotropic Gaussian noise
   (``near_sigma``, training units), then ``n_uniform`` points uniform in
   ``[-uniform_bound, uniform_bound]^3``; order: face, rest, uniform. Base points are scan
   vertices drawn uniformly with replacement (``surface_sampling = "vertex"``, GANHead's
   rule) or area-uniform surface points (``"area"``, better on scans of uneven density).
   Face region: ``"z_half"`` (GANHead: training-frame z > z_max / 2) or ``"flame_face"``
   (the nearest fitted-FLAME vertex is in the ``face`` mask); with area sampling a face
   takes the region of most of its corners.
   Labels: ``igl.fast_winding_number`` > 0.5 (orientation-corrected; see
   :mod:`headprep.geometry.winding`), not ray parity: raw scans are not watertight.
2. **Surface**: ``n_surface`` area-uniform points with the unit **face normal of the sampled
   triangle** (as pytorch3d's ``sample_points_from_meshes``) and the unlit colour at the
   point (``Scan.colors_at``: the texture sampled bilinearly at the point's UV; vertex
   colours without a texture; grey without either), float32 in [0, 1]. Normals are flipped
   with the mesh when its triangles face inwards, so they always point outwards.
3. **Views** (2.4 item 6): view k turns the scan by ``yaw_k = 2 pi k / n_views`` about +y
   through the fitted FLAME root joint ``J0`` (training frame): ``x' = R_y (x - J0) + J0``.
   Since FLAME's global rotation pivots about J0 this equals re-posing FLAME with global
   orientation ``R_y R_fit``; ``view_global_orient[k] = log(R_y R_fit)`` is stored (GANHead's
   ``rectify_pose``). Orthographic over [-1, 1]^2 from +z, image right = +x, up = +y,
   ``view_size`` px; unlit RGB and normal maps ``0.5 n + 0.5``, white background, uint8
   (:mod:`headprep.imaging.ortho`, embree).
4. **QA**: ``qa_sample.png`` (views, normals, a winding-number slice through J0 and the
   near-surface points next to it).

Storage (issue 16): occupancy points are drawn, then snapped to a 16-bit grid over their
bounding box (step = extent / 65535 per axis, about 8 um in the scan at the defaults)
*before* they are labelled, so the stored points and labels agree exactly; they are stored
as the grid steps. Views as lossless WebP, masks and labels as bits, surface face ids as
int32, ``surf_points`` float32: all exact. ``surf_colors`` (float16, error <= 2^-12),
``surf_normals`` (float16, renormalised on load, <= 1e-3 a component), ``occ_winding``
(float16, <= 2^-10; stored only with ``sample.keep = ["occ_winding"]``, else None when loaded:
nothing downstream reads it) and ``qa_slice`` (float16) are within
:data:`headprep.tolerances.STORE`.

Error codes: E661 no FLAME model passed; E662 fit and FLAME model disagree; E663 a
near-surface region is empty; E664 ``flame_face`` needs the model's ``face`` mask.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, fields
from pathlib import Path
from typing import ClassVar, Literal

import numpy as np
from pydantic import Field
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from headprep.artifacts import (
    box_grid,
    from_grid,
    load_npz,
    pack_bool,
    read_image_stack,
    read_json,
    save_npz,
    to_grid,
    unpack_bool,
    write_image_stack,
    write_json,
)
from headprep.errors import ContractError, StageError
from headprep.geometry.frames import apply, flame_to_train
from headprep.geometry.mesh_sampling import bary_points, face_areas_normals, sample_area, vertex_normals
from headprep.geometry.winding import inside_labels, winding_numbers
from headprep.imaging.ortho import render_yaw_views, yaw_rotation
from headprep.scan.load import Scan
from headprep.stages.base import StageConfig, StageSpec
from headprep.stages.fit_check import fitted_vertices
from headprep.stages.sample_qa import qa_sample_image

LOG = logging.getLogger("headprep")
STAGE_VERSION = 2  # 2: occupancy points on a 16-bit grid, compact storage
FRAME = "training (FLAME6: 6 x FLAME metres, template z-range centred)"
MAX_POINTS = 10_000_000  # upper bound of every point count below (memory: ~40 bytes a point)


class Config(StageConfig):
    """sample settings (defaults = GANHead's preprocess.py)."""

    n_near_face: int = Field(
        70000, ge=0, le=MAX_POINTS, description="near-surface points drawn from the face region"
    )
    n_near_rest: int = Field(
        30000, ge=0, le=MAX_POINTS, description="near-surface points drawn from the rest of the scan"
    )
    near_sigma: float = Field(
        0.01,
        gt=0,
        description="std of the Gaussian offset of near-surface points "
        "(training units; 6 units ~ 1 m, so 0.01 ~ 1.7 mm)",
    )
    n_uniform: int = Field(
        100000, ge=0, le=MAX_POINTS, description="points uniform in the training-frame cube"
    )
    uniform_bound: float = Field(1.0, gt=0, description="half-size of the uniform cube (training units)")
    face_region: Literal["z_half", "flame_face"] = Field(
        "z_half",
        description="face-region rule: 'z_half' = GANHead's z > z_max/2 (training frame); "
        "'flame_face' = nearest fitted-FLAME vertex lies in the FLAME 'face' mask",
    )
    surface_sampling: Literal["vertex", "area"] = Field(
        "vertex",
        description="base points of the near-surface samples: 'vertex' = scan vertices "
        "uniformly (GANHead), 'area' = area-uniform surface points",
    )
    inside_threshold: float = Field(0.5, description="inside where the generalised winding number exceeds it")
    n_surface: int = Field(
        100000, ge=1, le=MAX_POINTS, description="area-uniform surface points with normal and colour"
    )
    n_views: int = Field(9, ge=1, le=72, description="training views; view k has yaw 2 pi k / n_views")
    view_size: int = Field(256, ge=8, le=2048, description="training view size in pixels")
    view_extent: float = Field(
        1.0, gt=0, description="half-width of the orthographic window (training units)"
    )
    qa_slice_size: int = Field(128, ge=8, le=2048, description="resolution of the QA winding-number slice")
    keep: tuple[Literal["occ_winding"], ...] = Field(
        (),
        max_length=1,
        description="optional arrays to store as well: 'occ_winding' (the labels' winding numbers, "
        "float16; nothing downstream reads them)",
    )


@dataclass(frozen=True)
class Output:
    """Training samples of one scan. Arrays in the training frame unless stated."""

    VERSION: ClassVar[int] = 2

    occ_points: np.ndarray  # (N, 3) float32 occupancy points, training frame; face, rest, uniform
    #   (on a 16-bit grid over their box: module docstring, "Storage")
    occ_labels: np.ndarray  # (N,) uint8 1 = inside the scan (winding number > inside_threshold)
    occ_winding: np.ndarray | None  # (N,) float32 orientation-corrected generalised winding number
    #   (None when loaded and not in Config.keep)
    surf_points: np.ndarray  # (M, 3) float32 points on the scan surface, training frame
    surf_normals: np.ndarray  # (M, 3) float32 unit outward face normals of the sampled triangles
    surf_colors: np.ndarray  # (M, 3) float32 unlit colour in [0, 1] (texture at the point's UV)
    surf_face_ids: np.ndarray  # (M,) int64 scan face of each surface point
    view_rgb: np.ndarray  # (K, S, S, 3) uint8 unlit colour, white background
    view_normal: np.ndarray  # (K, S, S, 3) uint8 0.5 n + 0.5 (normals in the turned mesh's frame)
    view_mask: np.ndarray  # (K, S, S) bool pixel sees the scan
    view_yaw: np.ndarray  # (K,) float64 yaw of each view, radians about +y through J0
    view_global_orient: np.ndarray  # (K, 3) float64 axis-angle log(R_y(yaw_k) R_fit), FLAME global pose
    T_scan_to_train: np.ndarray  # (4, 4) float64 scan frame (scan units) -> training frame
    T_flame_to_train: np.ndarray  # (4, 4) float64 FLAME frame (metres) -> training frame
    root_joint: np.ndarray  # (3,) float64 fitted FLAME root joint J0 (posed), training frame
    qa_slice: np.ndarray  # (Q, Q) float32 winding numbers on the plane x = J0_x, rows y 1..-1, cols z -1..1
    n_near_face: int  # points drawn from the face region (first rows of occ_points)
    n_near_rest: int  # points drawn from the rest (next rows); then the uniform points
    face_region: str  # rule used ("z_half" | "flame_face")
    surface_sampling: str  # base points of near-surface samples ("vertex" | "area")
    color_source: str  # "texture" | "vertex" | "none"
    orientation_sign: float  # +1 if the scan's triangles face outwards, -1 if inwards (corrected)
    inside_threshold: float  # winding-number threshold of occ_labels
    view_extent: float  # half-width of the orthographic view window, training units
    occ_grid: np.ndarray | None = None  # (2, 3) float64 [lo; step] of occ_points' 16-bit grid,
    #   training units (None: built by hand; save() then puts the points on their box's grid)
    keep: tuple[str, ...] = ()  # optional arrays save() stores ("occ_winding")
    frame: str = FRAME
    inside_test: str = "igl.fast_winding_number"
    normal_kind: str = "surface: face normal of the sampled triangle; views: interpolated vertex normal"

    def __post_init__(self) -> None:
        n, m = len(self.occ_points), len(self.surf_points)
        k = len(self.view_yaw)
        checks = [
            (
                self.occ_points.shape == (n, 3) and self.occ_points.dtype == np.float32,
                "occ_points (N, 3) float32",
            ),
            (self.occ_labels.shape == (n,) and self.occ_labels.dtype == np.uint8, "occ_labels (N,) uint8"),
            (
                self.occ_winding is None
                or (self.occ_winding.shape == (n,) and self.occ_winding.dtype == np.float32),
                "occ_winding (N,) float32",
            ),
            (self.surf_points.shape == (m, 3) and self.surf_points.dtype == np.float32, "surf_points (M, 3)"),
            (
                self.surf_normals.shape == (m, 3) and self.surf_normals.dtype == np.float32,
                "surf_normals (M, 3)",
            ),
            (self.surf_colors.shape == (m, 3) and self.surf_colors.dtype == np.float32, "surf_colors (M, 3)"),
            (self.surf_face_ids.shape == (m,), "surf_face_ids (M,)"),
            (
                self.view_rgb.ndim == 4
                and self.view_rgb.shape[0] == k
                and self.view_rgb.shape[3] == 3
                and self.view_rgb.dtype == np.uint8,
                "view_rgb (K, S, S, 3) uint8",
            ),
            (
                self.view_normal.shape == self.view_rgb.shape and self.view_normal.dtype == np.uint8,
                "view_normal",
            ),
            (self.view_mask.shape == self.view_rgb.shape[:3] and self.view_mask.dtype == bool, "view_mask"),
            (self.view_global_orient.shape == (k, 3), "view_global_orient (K, 3)"),
            (
                self.T_scan_to_train.shape == (4, 4) and self.T_flame_to_train.shape == (4, 4),
                "4x4 transforms",
            ),
            (self.root_joint.shape == (3,), "root_joint (3,)"),
            (self.n_near_face + self.n_near_rest <= n, "n_near_face + n_near_rest <= N"),
        ]
        for ok, what in checks:
            if not ok:
                raise ContractError(f"[E301] sample Output: expected {what}", "re-run 'headprep sample'")
        if not (np.isfinite(self.occ_points).all() and np.isfinite(self.surf_points).all()):
            raise ContractError("[E301] sample Output: non-finite sample points", "re-run 'headprep sample'")
        if not np.isin(self.occ_labels, (0, 1)).all():
            raise ContractError("[E301] sample Output.occ_labels: expected 0/1", "")
        if m and np.abs(np.linalg.norm(self.surf_normals, axis=1) - 1.0).max() > 1e-4:
            raise ContractError("[E301] sample Output.surf_normals: expected unit vectors", "")
        if m and (self.surf_colors.min() < 0.0 or self.surf_colors.max() > 1.0):
            raise ContractError("[E301] sample Output.surf_colors: expected values in [0, 1]", "")

    def save(self, dir: Path) -> None:
        """Write ``artifact.npz`` (arrays, compact: module docstring), ``view_rgb.webp``,
        ``view_normal.webp``, ``output.json`` (scalars) and ``qa_sample.png``."""
        from headprep.imaging.qa import write_png

        dir = Path(dir)
        arrays, scalars = {}, {"VERSION": self.VERSION}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "keep":
                scalars[f.name] = list(value)
            elif f.name != "occ_grid" and (f.name != "occ_winding" or "occ_winding" in self.keep):
                (arrays if isinstance(value, np.ndarray) else scalars)[f.name] = value
        for name in ("view_rgb", "view_normal"):
            write_image_stack(dir, name, arrays.pop(name))
        grid = box_grid(self.occ_points) if self.occ_grid is None else self.occ_grid
        arrays.update(
            occ_grid=grid,
            occ_q=to_grid(arrays.pop("occ_points"), grid),
            occ_label_bits=pack_bool(arrays.pop("occ_labels")),
            view_mask_bits=pack_bool(arrays.pop("view_mask")),
            view_mask_shape=np.array(self.view_mask.shape, dtype=np.int64),
            surf_face_ids=self.surf_face_ids.astype(np.int32),
            **{k: arrays[k].astype(np.float16) for k in _FLOAT16 if arrays.get(k) is not None},
        )
        # the occupancy grid steps are noise to deflate: stored (no time, 0.1 % more bytes)
        save_npz(dir / "artifact.npz", arrays, compress=True, levels={"occ_q": 0})
        write_json(dir / "output.json", scalars)
        write_png(dir / "qa_sample.png", qa_sample_image(self))

    @classmethod
    def load(cls, dir: Path) -> Output:
        dir = Path(dir)
        arrays = dict(load_npz(dir / "artifact.npz"))
        scalars = read_json(dir / "output.json")
        version = scalars.pop("VERSION", None)
        if version not in (1, cls.VERSION):
            raise ContractError(
                f"[E301] sample Output in {dir}: version {version}, expected {cls.VERSION}",
                "re-run 'headprep sample --force'",
            )
        if version == cls.VERSION:
            n = int(arrays["view_mask_shape"][0])
            for name in ("view_rgb", "view_normal"):
                arrays[name] = read_image_stack(dir, name, n)
            arrays["occ_points"] = from_grid(arrays.pop("occ_q"), arrays["occ_grid"])
            n_occ = len(arrays["occ_points"])
            arrays["occ_labels"] = unpack_bool(arrays.pop("occ_label_bits"), (n_occ,)).astype(np.uint8)
            arrays["view_mask"] = unpack_bool(arrays.pop("view_mask_bits"), arrays.pop("view_mask_shape"))
            arrays["surf_face_ids"] = arrays["surf_face_ids"].astype(np.int64)
            for k in _FLOAT16:
                if k in arrays:
                    arrays[k] = arrays[k].astype(np.float32)
            arrays.setdefault("occ_winding", None)
            scalars["keep"] = tuple(scalars.get("keep", ()))
            nrm = arrays["surf_normals"]
            arrays["surf_normals"] = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
        return cls(**arrays, **scalars)  # a version-1 entry loads with occ_grid None


_FLOAT16 = ("surf_colors", "surf_normals", "occ_winding", "qa_slice")  # stored as float16


def _near_base_points(
    cfg: Config,
    V: np.ndarray,
    F: np.ndarray,
    areas: np.ndarray,
    in_face_v: np.ndarray,
    rng: np.random.Generator,
    scan_id: str,
) -> np.ndarray:
    """(n_near_face + n_near_rest, 3) base points on the scan before the noise."""
    if cfg.surface_sampling == "vertex":
        face_pool = np.flatnonzero(in_face_v)
        rest_pool = np.flatnonzero(~in_face_v)
    else:  # a face belongs to the region of the majority of its corners
        in_face_f = in_face_v[F].sum(axis=1) >= 2
        face_pool = np.flatnonzero(in_face_f & (areas > 0))
        rest_pool = np.flatnonzero(~in_face_f & (areas > 0))
    parts = []
    for pool, count, name in ((face_pool, cfg.n_near_face, "face"), (rest_pool, cfg.n_near_rest, "rest")):
        if count == 0:
            continue
        if len(pool) == 0:
            raise StageError(
                "E663",
                f"scan {scan_id!r}: the {name} region ({cfg.face_region}) holds no "
                f"scan {'vertex' if cfg.surface_sampling == 'vertex' else 'face'}",
                f"check the FLAME fit (fit-flame QA), or set sample.face_region / sample.n_near_{name}=0",
            )
        if cfg.surface_sampling == "vertex":
            parts.append(V[pool[rng.integers(0, len(pool), count)]])
        else:
            fid, bary = sample_area(V, F, count, rng, subset=pool, areas=areas)
            parts.append(bary_points(V, F, fid, bary))
    return np.concatenate(parts) if parts else np.zeros((0, 3))


def _face_region_vertices(
    cfg: Config, V: np.ndarray, flame_train: np.ndarray, flame, scan_id: str
) -> np.ndarray:
    """(V,) bool: scan vertex lies in the face region."""
    if cfg.face_region == "z_half":
        return V[:, 2] > V[:, 2].max() / 2.0
    if "face" not in flame.masks or len(flame.masks["face"]) == 0:
        raise StageError(
            "E664",
            f"scan {scan_id!r}: sample.face_region='flame_face' but FLAME model "
            f"{flame.name!r} has no 'face' mask",
            "add FLAME_masks.pkl or use face_region='z_half'",
        )
    in_mask = np.zeros(len(flame_train), dtype=bool)
    in_mask[np.asarray(flame.masks["face"], dtype=np.int64)] = True
    _, nearest = cKDTree(flame_train).query(V)
    return in_mask[nearest]


def _color_source(scan: Scan) -> str:
    if scan.texture is not None and scan.uv is not None:
        return "texture"
    return "vertex" if scan.vertex_colors is not None else "none"


def run(
    cfg: Config, inputs: dict[str, object], scan: Scan, *, rng: np.random.Generator, flame=None
) -> Output:
    """Sample one scan (see the module docstring)."""
    fit = inputs["fit-flame"]
    fit_vertices = fitted_vertices(fit, flame, scan.scan_id, "the sample stage", "E661", "E662")
    # 1. frames: scan -> FLAME (fit) -> training
    T_f2t = flame_to_train(flame.v_template)
    T_s2t = T_f2t @ np.asarray(fit.T_scan_to_flame, dtype=np.float64)
    V = apply(T_s2t, scan.vertices)
    F = np.ascontiguousarray(scan.faces, dtype=np.int64)
    flame_train = apply(T_f2t, fit_vertices)
    areas, face_n = face_areas_normals(V, F)

    # 2. occupancy points and winding-number labels
    in_face_v = _face_region_vertices(cfg, V, flame_train, flame, scan.scan_id)
    near = _near_base_points(cfg, V, F, areas, in_face_v, rng, scan.scan_id)
    near = near + cfg.near_sigma * rng.standard_normal(near.shape)
    uniform = rng.uniform(-cfg.uniform_bound, cfg.uniform_bound, size=(cfg.n_uniform, 3))
    # snapped to the storage grid before labelling: stored points and labels agree exactly
    occ = np.concatenate([near, uniform]).astype(np.float32)
    grid = box_grid(occ)
    occ = from_grid(to_grid(occ, grid), grid)
    inside, w, sign = inside_labels(V, F, occ.astype(np.float64), threshold=cfg.inside_threshold)

    # 3. surface points: face normals (outward) and texture colour at the point's UV
    fid, bary = sample_area(V, F, cfg.n_surface, rng, areas=areas)
    surf = bary_points(V, F, fid, bary)
    colors = np.clip(scan.colors_at(fid, bary), 0.0, 1.0)

    # 4. views about the fitted root joint J0 (posed; equals rest J0 + transl)
    import torch  # here, not at import: the config (and a run's main process) need no torch

    with torch.no_grad():
        joints = flame.layer()(fit.params())["joints"][0].numpy().astype(np.float64)
    J0 = apply(T_f2t, joints[:1])[0]
    yaws = 2.0 * np.pi * np.arange(cfg.n_views) / cfg.n_views
    R_fit = Rotation.from_rotvec(np.array(fit.global_orient, dtype=np.float64).reshape(3)).as_matrix()
    view_go = np.stack([Rotation.from_matrix(yaw_rotation(y) @ R_fit).as_rotvec() for y in yaws])
    views = render_yaw_views(
        V,
        F,
        scan.colors_at,
        yaws,
        J0,
        size=cfg.view_size,
        extent=cfg.view_extent,
        normals=sign * vertex_normals(V, F),
    )

    # 5. QA slice: winding numbers on the sagittal plane through J0
    q = cfg.qa_slice_size
    zs = np.linspace(-1.0, 1.0, q)
    ys = np.linspace(1.0, -1.0, q)
    Y, Z = np.meshgrid(ys, zs, indexing="ij")
    plane = np.stack([np.full(Y.size, J0[0]), Y.ravel(), Z.ravel()], axis=1)
    qa_slice = (sign * winding_numbers(V, F, plane)).reshape(q, q)

    LOG.debug(
        "sample %s: %d occupancy points (%.1f%% inside), %d surface points, %d views",
        scan.scan_id,
        len(occ),
        100.0 * inside.mean() if len(occ) else 0.0,
        len(surf),
        cfg.n_views,
    )
    return Output(
        occ_points=occ,
        occ_labels=inside.astype(np.uint8),
        occ_winding=w.astype(np.float32),
        surf_points=surf.astype(np.float32),
        surf_normals=(sign * face_n[fid]).astype(np.float32),
        surf_colors=colors.astype(np.float32),
        surf_face_ids=fid.astype(np.int64),
        view_rgb=views.rgb,
        view_normal=views.normal,
        view_mask=views.mask,
        view_yaw=yaws,
        view_global_orient=view_go,
        T_scan_to_train=T_s2t,
        T_flame_to_train=T_f2t,
        root_joint=J0,
        qa_slice=qa_slice.astype(np.float32),
        occ_grid=grid,
        keep=tuple(cfg.keep),
        n_near_face=cfg.n_near_face,
        n_near_rest=cfg.n_near_rest,
        face_region=cfg.face_region,
        surface_sampling=cfg.surface_sampling,
        color_source=_color_source(scan),
        orientation_sign=float(sign),
        inside_threshold=float(cfg.inside_threshold),
        view_extent=float(cfg.view_extent),
    )


SPEC = StageSpec(
    name="sample",
    config_key="sample",
    version=STAGE_VERSION,
    upstream=("fit-flame",),
    needs_flame=True,
    output_cls=Output,
    run=run,
    scan="full",
)
