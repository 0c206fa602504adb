"""Stage ``render``: a ring of pinhole views of each scan for landmark detection.

Views (defaults): yaw -30, -15, 0, +15, +30 deg about the scan's up axis at pitch 0, and
pitch +15 / -15 deg at yaw 0 (positive yaw: camera towards the subject's left; positive
pitch: camera above, looking down). Each view stores RGB (unlit albedo and head-lit),
depth in scan units, scan-frame normals, a coverage mask, per-pixel face id + barycentrics,
the intrinsics ``K`` and the OpenCV camera-to-world (scan frame, scan units; see
:mod:`headprep.geometry.cameras`).

Framing: cameras look at the head along ``-forward`` with ``up`` up in the image. The head
region is found from the scan's own geometry, never from its declared unit (a mm scan
declared ``m`` frames like any other): it is the top part of the scan along ``up``,
``head_height_per_width`` times the head's left-right width high (the width found where
the crown has widened to the full head, :func:`head_region_height`), capped at the scan's
span. The camera distance makes that region fill the frame (``margin``) at ``fov_deg``.
Everything here is in scan units, depth too (the unit is found later, by the landmarks
stage).

Orientation: the manifest's ``up`` / ``forward`` when the scan has them; otherwise every
perpendicular pair of +-x/+-y/+-z axes (24) is rendered frontally at ``probe_size`` px and
the pair where dlib's face detector scores highest, among those where the nose points at
the camera, is kept (``axes_source = "probe"``, scores in ``output.json``).

Backends: see :mod:`headprep.imaging.backends` (``auto`` = pyrender when an OpenGL context
can be made, else the embree ray caster).

Storage (issue 16): ``rgb_lit.webp`` / ``rgb_unlit.webp`` (lossless WebP, views one under the
other: exact), and in ``artifact.npz`` (deflated) ``mask`` as bits (exact), ``depth`` on a grid of
2^(e-13) scan units behind each view's nearest depth, e = floor(log2(largest depth)), stored
as 16-bit differences along rows (error <= 2^-14 of the largest depth whatever the unit:
<= 0.031 mm on the demo scans at 0.9 m, against the landmarks stage's depth tests of 3-10 mm,
its only reader; about as many bytes as float16 depth, which errs by 0.25 mm there),
``K`` / ``c2w`` float64 (exact).
``normal``, ``face_id`` and ``bary`` are computed but stored only when named in
``render.keep`` (nothing downstream reads them; the landmarks stage casts its own rays), so
in a loaded Output they are None unless kept; kept, they are exact (normal float16 as
computed).

Error codes:
    E610 ``backend = "pyrender"`` but no OpenGL context can be made.
    E614 the scan is not visible in any view (empty renders).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, Literal

import numpy as np
from jaxtyping import Bool, Float16, Float32, Float64, Int32, UInt8
from pydantic import Field

from headprep.artifacts import image_stack_file, pack_bool, unpack_bool
from headprep.config_base import StageConfig
from headprep.errors import ContractError, StageError
from headprep.geometry import cameras
from headprep.geometry.frames import axis_vector
from headprep.imaging import backends as rb
from headprep.imaging.qa import contact_sheet, write_png
from headprep.scan.load import Scan
from headprep.stages.output_io import ImageStack, StageOutput

LOG = logging.getLogger("headprep")
STAGE_VERSION = 4  # 3: framing from the geometry, depth in scan units; 4: compact storage
OPTIONAL = ("normal", "face_id", "bary")  # stored only when named in Config.keep
QA_TILE = 160  # px per view in qa_render.png (the views themselves are in rgb_*.webp)
AXES = ("+x", "-x", "+y", "-y", "+z", "-z")
IMAGE_STACK_NOTE = "lossless WebP, views one under the other"
HEAD_CAP_RATIO = 0.9  # the crown is the full head's width this far below the top (x width)


class Config(StageConfig):
    """Render settings (defaults = the reference values)."""

    backend: Literal["auto", "pyrender", "embree"] = Field(
        "auto",
        description="rasteriser: 'pyrender' (OpenGL: OSMesa, or EGL if PYOPENGL_PLATFORM=egl), "
        "'embree' (ray caster, no GL), 'auto' (pyrender if a GL context can be made, else embree)",
    )
    image_size: int = Field(512, ge=64, le=4096, description="square image size in pixels")
    yaws_deg: tuple[float, ...] = Field(
        (-30.0, -15.0, 0.0, 15.0, 30.0),
        min_length=1,
        max_length=64,
        description="yaw angles (deg) of the pitch-0 ring; + = subject's left",
    )
    pitches_deg: tuple[float, ...] = Field(
        (15.0, -15.0), max_length=64, description="extra views at yaw 0 with these pitches (deg); + = above"
    )
    fov_deg: float = Field(30.0, gt=5.0, lt=120.0, description="horizontal field of view (deg)")
    margin: float = Field(1.1, gt=0.5, description="frame half-width / half-size of the head region")
    head_height_per_width: float = Field(
        1.75,
        gt=0.5,
        le=10.0,
        description="the head region: the top part of the scan along up, this multiple of the "
        "head's left-right width high (about 0.30 m for a 0.17 m wide head)",
    )
    ambient: float = Field(0.35, ge=0.0, le=1.0, description="ambient share of the head-light shading")
    probe_size: int = Field(
        256, ge=64, le=4096, description="image size (px) of the orientation probe renders"
    )
    probe_upsample: int = Field(1, ge=0, le=3, description="dlib upsampling in the orientation probe")
    keep: tuple[Literal["normal", "face_id", "bary"], ...] = Field(
        (),
        max_length=3,
        description="optional per-pixel arrays to store as well (nothing downstream reads them; "
        "about 40 MB a scan at the defaults)",
    )
    compress: bool = Field(
        False,
        description="deflate all of artifact.npz at zlib level 6 instead of 1 (a little smaller, slower)",
        json_schema_extra={"cache": False},
    )


@dataclass(frozen=True)
class Output(StageOutput):
    """Rendered views of one scan. V views, square images of S px."""

    STAGE: ClassVar[str] = "render"
    VERSION: ClassVar[int] = 3
    READS: ClassVar[tuple[int, ...]] = (2,)  # 2: every array as computed, inside artifact.npz
    SIDECARS: ClassVar[dict] = {"rgb_lit": ImageStack("mask"), "rgb_unlit": ImageStack("mask")}

    scan_id: str
    unit: str  # the scan's unit ("mm", "cm", "m"): camera centres below are in it
    rgb_lit: UInt8[np.ndarray, "v s s 3"]  # albedo under the camera head-light
    rgb_unlit: UInt8[np.ndarray, "v s s 3"]  # albedo (texture / vertex colours / grey 0.7)
    depth: Float32[
        np.ndarray, "v s s"
    ]  # camera-frame z in SCAN UNITS of the face_id/bary point, 0 = background
    normal: Float16[np.ndarray, "v s s 3"] | None  # unit normals, scan frame, towards the camera;
    #   0 = none (None when loaded and not in Config.keep)
    mask: Bool[np.ndarray, "v s s"]  # pixel covered by the scan (pyrender: GL coverage; a few
    #   silhouette pixels there have face_id -1 and the raster depth)
    face_id: Int32[np.ndarray, "v s s"] | None  # scan face under the pixel centre, -1 = background
    bary: Float32[np.ndarray, "v s s 3"] | None  # barycentrics of the pixel-centre hit on face_id
    K: Float64[np.ndarray, "v 3 3"]  # intrinsics, pixels, OpenCV (pixel centres at integers)
    c2w: Float64[np.ndarray, "v 4 4"]  # OpenCV camera-to-world, scan frame, scan units
    yaw_deg: Float64[np.ndarray, " v"]
    pitch_deg: Float64[np.ndarray, " v"]
    view_names: tuple[str, ...]  # V names, e.g. "yaw-30", "yaw+0", "pitch+15"
    up: str  # scan axis that is up in the images, e.g. "+y"
    forward: str  # scan axis the face looks along, e.g. "+z"
    axes_source: str  # "manifest" or "probe"
    probe_scores: dict = field(default_factory=dict)  # probe only: "up,forward" -> {"score", "nose_gap"}
    backend: str = "embree"  # backend used ("pyrender:osmesa", "pyrender:egl" or "embree")
    color_source: str = "none"  # "texture", "vertex_colors" or "none"
    n_vertices: int = 0  # of the scan rendered (landmarks checks it matches)
    n_faces: int = 0
    warnings: tuple[str, ...] = ()  # the Scan's load warnings plus this stage's
    compress: bool = False
    keep: tuple[str, ...] = ()  # optional arrays (OPTIONAL) that save() stores
    ambient: float | None = None  # Config.ambient of the lit images (None: an entry written before
    #   it was stored; the landmarks stage's face view then cannot match the lit images)

    def check(self) -> None:
        if len(self.view_names) != len(self.yaw_deg):
            raise ContractError(
                f"render.Output.view_names of scan {self.scan_id!r}: {len(self.view_names)} names "
                f"for {len(self.yaw_deg)} views"
            )
        if (self.depth < 0).any() or not np.isfinite(self.depth).all():
            raise ContractError(f"render.Output.depth of scan {self.scan_id!r}: negative or non-finite")
        if self.face_id is None:
            return
        if (self.face_id < -1).any() or (self.face_id >= max(self.n_faces, 1)).any():
            raise ContractError(
                f"render.Output.face_id of scan {self.scan_id!r}: ids outside [-1, {self.n_faces})"
            )
        if ((self.face_id >= 0) & ~self.mask).any():
            raise ContractError(f"render.Output of scan {self.scan_id!r}: face ids outside the mask")

    def npz_options(self) -> dict:
        # depth steps and mask bits are smooth: zlib level 6 takes a sixth off them
        levels = {"depth_steps": 6, "mask_bits": 6}
        return {"compress": True, "level": 6 if self.compress else 1, "levels": levels}

    def encode(self, arrays: dict, meta: dict) -> None:
        """Storage of the module docstring: depth on its grid, mask as bits, the optional
        arrays only when kept; output.json also says how each is stored and its frame."""
        base, step, steps = encode_depth(arrays.pop("depth"))
        arrays.update(
            depth_base=base,
            depth_step=np.array(step),
            depth_steps=steps,
            mask_bits=pack_bool(arrays.pop("mask")),
            shape=np.array(self.mask.shape, dtype=np.int64),
        )
        keep = [n for n in OPTIONAL if n in self.keep and n in arrays]
        for n in OPTIONAL:
            if n not in keep:
                arrays.pop(n, None)
        meta.update(
            keep=keep,
            storage={
                **{
                    n: f"{image_stack_file(n, getattr(self, n).shape)}: {IMAGE_STACK_NOTE}"
                    for n in self.SIDECARS
                },
                "depth": "depth_base (per view) + (q - 1) x depth_step, q = cumsum of depth_steps "
                "along rows (uint16); q = 0: background",
                "mask": "bits",
                **{n: "as computed" for n in keep},
            },
            frames={
                "depth": "camera-frame z, scan units",
                "normal": "scan frame",
                "c2w": "OpenCV camera (x right, y down, z forward) to scan frame, scan units",
                "K": "pixels, pixel centres at integer coordinates",
            },
        )

    @classmethod
    def decode(cls, arrays: dict, meta: dict, version: int) -> None:
        if version != cls.VERSION:
            meta.setdefault("keep", list(OPTIONAL))  # every array was stored
            return
        shape = tuple(int(x) for x in arrays.pop("shape"))
        step = float(arrays.pop("depth_step"))
        arrays["depth"] = decode_depth(arrays.pop("depth_base"), step, arrays.pop("depth_steps"))
        arrays["mask"] = unpack_bool(arrays.pop("mask_bits"), shape)

    def write_extras(self, dir: Path) -> None:
        labels = [f"{n} lit" for n in self.view_names] + [f"{n} unlit" for n in self.view_names]
        write_png(
            dir / "qa_render.png",
            contact_sheet(
                list(self.rgb_lit) + list(self.rgb_unlit), labels, cols=len(self.view_names), tile=QA_TILE
            ),
        )


DEPTH_BITS = 13  # grid step = 2^(e - DEPTH_BITS), e = floor(log2(largest depth))


def encode_depth(depth: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """(V, S, S) depth -> (base (V,) float64: each view's nearest depth, step, (V, S, S) uint16
    differences along rows of q = 1 + round((depth - base) / step), 0 = background). The step
    is a power of two below the largest depth (any unit); q < 2^14 fits 16 bits; the row
    differences make smooth depth compress like float16 at an eighth of its error."""
    d = np.asarray(depth, dtype=np.float64)
    fg = d > 0
    if not fg.any():
        return np.zeros(len(d)), 1.0, np.zeros(d.shape, dtype=np.uint16)
    step = float(2.0 ** (np.floor(np.log2(d.max())) - DEPTH_BITS))
    near = np.where(fg, d, np.inf).reshape(len(d), -1).min(1)
    base = np.where(np.isfinite(near), near, 0.0)
    q = np.where(fg, np.rint((d - base[:, None, None]) / step) + 1, 0).astype(np.uint16)
    return base, step, np.diff(q, axis=2, prepend=np.uint16(0))  # uint16: wraps, exactly undone


def decode_depth(base: np.ndarray, step: float, steps: np.ndarray) -> np.ndarray:
    """float32 depth of :func:`encode_depth` (0 = background)."""
    q = np.cumsum(steps, axis=2, dtype=np.uint16).astype(np.float64)
    return np.where(q > 0, base[:, None, None] + (q - 1) * step, 0.0).astype(np.float32)


@dataclass(frozen=True)
class Framing:
    """Where the cameras look (scan frame, scan units)."""

    target: np.ndarray  # (3,)
    distance: float  # camera centre to target
    up: np.ndarray  # unit
    forward: np.ndarray  # unit


def head_region_height(height: np.ndarray, across: np.ndarray, ratio: float) -> float:
    """Height (scan units, from the top) of the head region: ``ratio`` x the head's width
    along ``across``, capped at the scan's span. The head's width is the width of the top
    part at the first depth below the top that reaches 0.9 x that part's width (the crown
    has then widened to the full head, ears included, and the shoulders are still far
    below; depths above a fifth of the scan's span do not count, so that a stray vertex at the
    top cannot end it). Scale-free: scaling the scan scales the result."""
    order = np.argsort(-height, kind="stable")
    h = height.max() - height[order]  # depth below the top, ascending
    a = across[order]
    width = np.maximum.accumulate(a) - np.minimum.accumulate(a)
    ok = np.flatnonzero((h >= HEAD_CAP_RATIO * width) & (h >= 0.2 * h[-1]))
    head_width = width[ok[0]] if len(ok) else width[-1]
    if head_width <= 0.0:  # a flat sheet seen edge-on from this axis pair: frame all of it
        return float(h[-1])
    return float(min(ratio * head_width, h[-1]))


def frame_head(scan: Scan, up: str, forward: str, cfg: Config) -> Framing:
    """Frame the head region (module docstring) so it fills the image."""
    u, f = axis_vector(up), axis_vector(forward)
    left = np.cross(u, f)
    v = scan.vertices
    height = v @ u
    region = head_region_height(height, v @ left, cfg.head_height_per_width)
    sel = height >= height.max() - region
    p = v[sel]
    coords = np.stack([p @ left, p @ u, p @ f], axis=1)
    lo, hi = coords.min(0), coords.max(0)
    mid = 0.5 * (lo + hi)
    target = mid[0] * left + mid[1] * u + mid[2] * f
    half = cfg.margin * 0.5 * max(hi[0] - lo[0], hi[1] - lo[1])
    if not half > 0.0:  # a degenerate region (one point, a line along the view): the whole scan
        half = cfg.margin * 0.5 * max(float(np.ptp(v, axis=0).max()), 1e-12)
    distance = 0.5 * (hi[2] - lo[2]) + half / np.tan(np.deg2rad(cfg.fov_deg) / 2.0)
    return Framing(target, float(distance), u, f)


def view_cameras(fr: Framing, cfg: Config, size: int, views: list[tuple[str, float, float]]):
    """K (V, 3, 3) and c2w (V, 4, 4) for (name, yaw, pitch) views."""
    K = cameras.intrinsics(cameras.focal_from_fov(cfg.fov_deg, size), size, size)
    c2w = [
        cameras.look_at(
            fr.target + fr.distance * cameras.orbit_direction(fr.up, fr.forward, y, p), fr.target, fr.up
        )
        for _, y, p in views
    ]
    return np.repeat(K[None], len(views), axis=0), np.stack(c2w)


def default_views(cfg: Config) -> list[tuple[str, float, float]]:
    views = [(f"yaw{y:+g}", float(y), 0.0) for y in cfg.yaws_deg]
    views += [(f"pitch{p:+g}", 0.0, float(p)) for p in cfg.pitches_deg]
    return views


def candidate_axes(up: str | None, forward: str | None) -> list[tuple[str, str]]:
    """Perpendicular (up, forward) pairs compatible with what is known."""
    pairs = [(a, b) for a in AXES for b in AXES if a[1] != b[1]]
    return [(a, b) for a, b in pairs if (up is None or a == up) and (forward is None or b == forward)]


def probe_orientation(scan: Scan, backend, cfg: Config) -> tuple[str, str, dict]:
    """Render the frontal view of every candidate axis pair and keep the best face.

    A face seen from behind through an open scan (the hollow-face illusion) also fires
    dlib, so a candidate counts as frontal only when the nose tip (iBUG 30) is nearer to
    the camera than the outer eye corners (36, 45). Frontal candidates rank first, then by
    detector score. Returns (up, forward, {"up,forward": {"score", "nose_gap"}}) with
    ``nose_gap`` = eye-corner depth - nose depth in scan units (> 0: nose towards the
    camera), None where no face was found.
    """
    from headprep.imaging import face2d

    found: dict[str, dict] = {}
    best, best_key = None, (False, -np.inf)
    use_lit = backend.sd.color_source == "none"
    for up, fwd in candidate_axes(scan.up, scan.forward):
        fr = frame_head(scan, up, fwd, cfg)
        K, c2w = view_cameras(fr, cfg, cfg.probe_size, [("probe", 0.0, 0.0)])
        buf = backend.render(K[0], c2w[0], cfg.probe_size, cfg.probe_size, cfg.ambient)
        img = buf.lit if use_lit else buf.albedo
        det = face2d.detect(img, cfg.probe_upsample, -0.5)
        entry = {"score": None, "nose_gap": None}
        key = (False, -np.inf)
        if det is not None:
            pts = face2d.landmarks68(img, det.box, subpixel=1)
            px = np.clip(np.rint(pts[[30, 36, 45]]).astype(np.int64), 0, cfg.probe_size - 1)
            z = buf.depth[px[:, 1], px[:, 0]]
            gap = float(0.5 * (z[1] + z[2]) - z[0]) if (z > 0).all() else None
            entry = {"score": det.score, "nose_gap": gap}
            key = (gap is not None and gap > 0, det.score)
        found[f"{up},{fwd}"] = entry
        if key > best_key:
            best, best_key = (up, fwd), key
    if best is None:
        return "+y", "+z", found
    return best[0], best[1], found


def run(
    cfg: Config, inputs: dict[str, object], scan: Scan, *, rng: np.random.Generator, flame=None
) -> Output:
    """Render the view ring of one scan (deterministic: ``rng`` is unused)."""
    sd = rb.SceneData(scan)
    try:
        backend = rb.make_backend(sd, cfg.backend)
    except RuntimeError as exc:
        raise StageError(
            "E610",
            f"scan {scan.scan_id!r}: render backend 'pyrender' unavailable: {exc}",
            "install libosmesa6 (or set PYOPENGL_PLATFORM=egl), or use render.backend=embree",
        ) from exc
    warnings = list(scan.warnings)
    try:
        if scan.up is not None and scan.forward is not None:
            up, forward, source, scores = scan.up, scan.forward, "manifest", {}
        else:
            up, forward, scores = probe_orientation(scan, backend, cfg)
            source = "probe"
            if all(e["score"] is None for e in scores.values()):
                warnings.append(
                    f"orientation probe found no face in {len(scores)} axis pairs; "
                    f"assumed up={up} forward={forward}"
                )
            LOG.info("render %s: probe chose up=%s forward=%s", scan.scan_id, up, forward)
        if sd.color_source == "none":
            warnings.append("scan has neither texture nor vertex colours: rendered with lit shading only")
        fr = frame_head(scan, up, forward, cfg)
        views = default_views(cfg)
        size = cfg.image_size
        K, c2w = view_cameras(fr, cfg, size, views)
        n = len(views)
        # The stage's arrays, filled in place view by view (no per-view copies).
        arrays = {
            "rgb_unlit": np.zeros((n, size, size, 3), dtype=np.uint8),
            "rgb_lit": np.zeros((n, size, size, 3), dtype=np.uint8),
            "depth": np.zeros((n, size, size), dtype=np.float32),
            "mask": np.zeros((n, size, size), dtype=bool),
            "face_id": np.full((n, size, size), -1, dtype=np.int32),
            "bary": np.zeros((n, size, size, 3), dtype=np.float32),
            "normal": np.zeros((n, size, size, 3), dtype=np.float16),
        }
        normal32 = np.zeros((size, size, 3), dtype=np.float32)  # one view's normals, stored as float16
        for i in range(n):
            normal32.fill(0.0)
            out = rb.ViewBuffers(
                arrays["rgb_unlit"][i],
                arrays["rgb_lit"][i],
                np.zeros((size, size)),
                arrays["mask"][i],
                arrays["face_id"][i],
                arrays["bary"][i],
                normal32,
            )
            backend.render(K[i], c2w[i], size, size, cfg.ambient, out=out)
            arrays["normal"][i] = normal32
            arrays["depth"][i] = out.depth  # scan units
    finally:
        backend.close()
    if not arrays["mask"].any():
        raise StageError(
            "E614",
            f"scan {scan.scan_id!r}{f' ({scan.source})' if scan.source else ''}: nothing visible in any of "
            f"the {len(views)} views",
            "check that the file holds the head (render.head_height_per_width frames its top part)",
        )
    name = backend.name if backend.name == "embree" else f"pyrender:{rb.gl_platform()}"
    return Output(
        scan_id=scan.scan_id,
        unit=scan.unit,
        **arrays,
        K=K,
        c2w=c2w,
        yaw_deg=np.array([v[1] for v in views]),
        pitch_deg=np.array([v[2] for v in views]),
        view_names=tuple(v[0] for v in views),
        up=up,
        forward=forward,
        axes_source=source,
        probe_scores=scores,
        backend=name,
        color_source=sd.color_source,
        n_vertices=len(scan.vertices),
        n_faces=len(scan.faces),
        warnings=tuple(warnings),
        compress=cfg.compress,
        keep=tuple(cfg.keep),
        ambient=float(cfg.ambient),
    )
