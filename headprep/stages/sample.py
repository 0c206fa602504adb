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
   Labels: libigl's fast winding number > 0.5 (orientation-corrected; see
   :mod:`headprep.geometry.winding`), not ray parity: raw scans are not watertight. The
   labels are those of libigl's default evaluation; a cheaper tree walk gives the numbers
   away from 0.5 (``WindingTree.for_labels``: within 0.021 of the default's, measured).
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
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Literal

import numpy as np
from jaxtyping import Bool, Float, Float32, Float64, Int64, UInt8
from pydantic import Field
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from headprep.artifacts import box_grid, from_grid, pack_bool, to_grid, unpack_bool
from headprep.config_base import StageConfig
from headprep.errors import ContractError, StageError
from headprep.geometry.frames import apply, flame_to_train
from headprep.geometry.mesh_sampling import bary_points, face_areas_normals, sample_area, vertex_normals
from headprep.geometry.winding import WindingTree, inside_labels
from headprep.imaging.ortho import render_yaw_views, yaw_rotation
from headprep.scan.load import Scan
from headprep.stages.fit_check import fitted_vertices
from headprep.stages.output_io import ImageStack, StageOutput
from headprep.stages.sample_qa import qa_sample_image

LOG = logging.getLogger("headprep")
STAGE_VERSION = 3  # 2: occupancy points on a 16-bit grid, compact storage; 3: banded winding numbers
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
class Output(StageOutput):
    """Training samples of one scan. Arrays in the training frame unless stated."""

    STAGE: ClassVar[str] = "sample"
    VERSION: ClassVar[int] = 2
    VERSION_KEY: ClassVar[str] = "VERSION"
    READS: ClassVar[tuple[int, ...]] = (1,)  # 1: arrays as computed, views inside artifact.npz
    SIDECARS: ClassVar[dict] = {"view_rgb": ImageStack("view_mask"), "view_normal": ImageStack("view_mask")}
    # the occupancy grid steps are noise to deflate: stored (no time, 0.1 % more bytes)
    NPZ: ClassVar[dict] = {"compress": True, "levels": {"occ_q": 0}}

    occ_points: Float32[np.ndarray, "n 3"]  # occupancy points, training frame; face, rest, uniform
    #   (on a 16-bit grid over their box: module docstring, "Storage")
    occ_labels: UInt8[np.ndarray, " n"]  # 1 = inside the scan (winding number > inside_threshold)
    occ_winding: Float32[np.ndarray, " n"] | None  # orientation-corrected generalised winding number
    #   (None when loaded and not in Config.keep)
    surf_points: Float32[np.ndarray, "m 3"]  # points on the scan surface, training frame
    surf_normals: Float32[np.ndarray, "m 3"]  # unit outward face normals of the sampled triangles
    surf_colors: Float32[np.ndarray, "m 3"]  # unlit colour in [0, 1] (texture at the point's UV)
    surf_face_ids: Int64[np.ndarray, " m"]  # scan face of each surface point
    view_rgb: UInt8[np.ndarray, "k s s 3"]  # unlit colour, white background
    view_normal: UInt8[np.ndarray, "k s s 3"]  # 0.5 n + 0.5 (normals in the turned mesh's frame)
    view_mask: Bool[np.ndarray, "k s s"]  # pixel sees the scan
    view_yaw: Float[np.ndarray, " k"]  # yaw of each view, radians about +y through J0
    view_global_orient: Float[np.ndarray, "k 3"]  # axis-angle log(R_y(yaw_k) R_fit), FLAME global pose
    T_scan_to_train: Float[np.ndarray, "4 4"]  # scan frame (scan units) -> training frame
    T_flame_to_train: Float[np.ndarray, "4 4"]  # FLAME frame (metres) -> training frame
    root_joint: Float[np.ndarray, " 3"]  # fitted FLAME root joint J0 (posed), training frame
    qa_slice: Float[np.ndarray, "q q"]  # winding numbers on the plane x = J0_x, rows y 1..-1, cols z -1..1
    n_near_face: int  # points drawn from the face region (first rows of occ_points)
    n_near_rest: int  # points drawn from the rest (next rows); then the uniform points
    face_region: str  # rule used ("z_half" | "flame_face")
    surface_sampling: str  # base points of near-surface samples ("vertex" | "area")
    color_source: str  # "texture" | "vertex" | "none"
    orientation_sign: float  # +1 if the scan's triangles face outwards, -1 if inwards (corrected)
    inside_threshold: float  # winding-number threshold of occ_labels
    view_extent: float  # half-width of the orthographic view window, training units
    occ_grid: Float64[np.ndarray, "2 3"] | None = None  # [lo; step] of occ_points' 16-bit grid,
    #   training units (None: built by hand; save() then puts the points on their box's grid)
    keep: tuple[str, ...] = ()  # optional arrays save() stores ("occ_winding")
    frame: str = FRAME
    inside_test: str = "igl.fast_winding_number"
    normal_kind: str = "surface: face normal of the sampled triangle; views: interpolated vertex normal"

    def check(self) -> None:
        m = len(self.surf_points)
        if self.n_near_face + self.n_near_rest > len(self.occ_points):
            raise ContractError(
                "sample Output: expected n_near_face + n_near_rest <= N", "re-run 'headprep sample'"
            )
        if not (np.isfinite(self.occ_points).all() and np.isfinite(self.surf_points).all()):
            raise ContractError("sample Output: non-finite sample points", "re-run 'headprep sample'")
        if not np.isin(self.occ_labels, (0, 1)).all():
            raise ContractError("sample Output.occ_labels: expected 0/1", "")
        if m and np.abs(np.linalg.norm(self.surf_normals, axis=1) - 1.0).max() > 1e-4:
            raise ContractError("sample Output.surf_normals: expected unit vectors", "")
        if m and (self.surf_colors.min() < 0.0 or self.surf_colors.max() > 1.0):
            raise ContractError("sample Output.surf_colors: expected values in [0, 1]", "")

    def encode(self, arrays: dict, meta: dict) -> None:
        """The compact storage of the module docstring; occ_winding only when kept."""
        if "occ_winding" not in self.keep:
            arrays.pop("occ_winding", None)
        grid = arrays.get("occ_grid")
        if grid is None:
            grid = box_grid(self.occ_points)
        arrays.update(
            occ_grid=grid,
            occ_q=to_grid(arrays.pop("occ_points"), grid),
            occ_label_bits=pack_bool(arrays.pop("occ_labels")),
            view_mask_bits=pack_bool(arrays.pop("view_mask")),
            view_mask_shape=np.array(self.view_mask.shape, dtype=np.int64),
            surf_face_ids=self.surf_face_ids.astype(np.int32),
            **{k: arrays[k].astype(np.float16) for k in _FLOAT16 if k in arrays},
        )

    @classmethod
    def decode(cls, arrays: dict, meta: dict, version: int) -> None:
        if version != cls.VERSION:
            return  # a version-1 entry holds the arrays as computed (and loads with occ_grid None)
        arrays["occ_points"] = from_grid(arrays.pop("occ_q"), arrays["occ_grid"])
        n_occ = len(arrays["occ_points"])
        arrays["occ_labels"] = unpack_bool(arrays.pop("occ_label_bits"), (n_occ,)).astype(np.uint8)
        arrays["view_mask"] = unpack_bool(arrays.pop("view_mask_bits"), arrays.pop("view_mask_shape"))
        arrays["surf_face_ids"] = arrays["surf_face_ids"].astype(np.int64)
        for k in _FLOAT16:
            if k in arrays:
                arrays[k] = arrays[k].astype(np.float32)
        nrm = arrays["surf_normals"]
        arrays["surf_normals"] = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)

    def write_extras(self, dir: Path) -> None:
        from headprep.imaging.qa import write_png

        write_png(dir / "qa_sample.png", qa_sample_image(self))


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
    tree = WindingTree(V, F)  # once: the labels and the QA slice query the same mesh
    inside, w, sign = inside_labels(V, F, occ.astype(np.float64), threshold=cfg.inside_threshold, tree=tree)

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
    qa_slice = (sign * tree.for_labels(plane)).reshape(q, q)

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
