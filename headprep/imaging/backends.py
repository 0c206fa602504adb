"""Rasterisers behind the ``render`` stage: pyrender (OpenGL) and an embree ray caster.

Both backends produce the same :class:`ViewBuffers` for one pinhole view (OpenCV camera,
see :mod:`headprep.geometry.cameras`):

- ``pyrender``: one flat (unlit) OpenGL pass gives the albedo image and the coverage mask;
  face id + barycentrics come from casting the pixel-centre rays of the covered pixels with
  embree (pyrender's colour buffer is multisampled, so a face-index colour pass would blend
  ids at every triangle edge), and the depth is that of the hit's exact surface point. The
  raster depth is kept only on covered pixels whose centre ray misses (and returned as
  ``raster_depth``): llvmpipe's depth buffer is good to ~1e-7 of the scene under OSMesa but
  only ~1e-4 under EGL (measured). Headless platform: OSMesa when
  ``libOSMesa`` is present, else EGL; ``PYOPENGL_PLATFORM`` wins when set (it must be set
  before OpenGL is first imported, which this module does lazily).
- ``embree``: every pixel-centre ray inside the projected bounding box is cast; albedo is
  sampled from the texture (bilinear, on a mip level matched to the pixel footprint).

Shared by both: per-pixel normals (smooth vertex normals over welded positions, scan frame,
turned towards the camera) and the lit image ``albedo * (ambient + (1 - ambient) *
max(0, n . l))`` with a head-light ``l`` from the camera's upper left, computed in numpy so
the two backends light identically. GL silhouette pixels may differ from the ray-cast ones
(multisampling; coverage is taken at sample 0): where GL covers a pixel whose centre ray
misses, ``face_id`` is -1 and the normal is zero.
"""

from __future__ import annotations

import atexit
import ctypes.util
import logging
import os
from dataclasses import dataclass

import numpy as np

from headprep.geometry.cameras import CV_TO_GL, pixel_rays, projected_box
from headprep.geometry.raycast import MeshRaycaster
from headprep.scan.load import Scan

LOG = logging.getLogger("headprep")

# Direction towards the light in OpenCV camera coordinates: left, up and back at the camera.
LIGHT_DIR_CAM = np.array([-0.3, -0.4, -1.0]) / np.linalg.norm([-0.3, -0.4, -1.0])
UNTEXTURED_ALBEDO = 0.7  # grey of a scan with neither texture nor vertex colours


@dataclass
class ViewBuffers:
    """Per-pixel buffers of one view (H, W)."""

    albedo: np.ndarray  # (H, W, 3) uint8, unlit colour (texture / vertex colours / grey)
    lit: np.ndarray  # (H, W, 3) uint8, albedo under the head-light
    depth: np.ndarray  # (H, W) float64, camera-frame z in scan units, 0 = background
    mask: np.ndarray  # (H, W) bool, pixel covered by the scan
    face_id: np.ndarray  # (H, W) int32, -1 = no face under the pixel centre
    bary: np.ndarray  # (H, W, 3) float32 barycentrics of the pixel-centre hit
    normal: np.ndarray  # (H, W, 3) float32 unit normals (scan frame) towards the camera
    raster_depth: np.ndarray | None = None  # (H, W) GL depth buffer (pyrender only), scan units


class SceneData:
    """Per-scan data the backends share: ray caster, welded vertex normals, colours."""

    def __init__(self, scan: Scan, caster: MeshRaycaster | None = None) -> None:
        self.scan = scan
        self.caster = caster or MeshRaycaster.shared(scan.vertices, scan.faces)
        self.lo = scan.vertices.min(0)
        self.hi = scan.vertices.max(0)
        self._vertex_normals: np.ndarray | None = None
        self.textured = scan.texture is not None and scan.uv is not None
        self.color_source = (
            "texture" if self.textured else ("vertex_colors" if scan.vertex_colors is not None else "none")
        )
        self._mips: list[np.ndarray] = [scan.texture] if self.textured else []

    @property
    def vertex_normals(self) -> np.ndarray:
        """Welded vertex normals (V, 3), built on first use (only shading reads them)."""
        if self._vertex_normals is None:
            self._vertex_normals = welded_vertex_normals(self.scan.vertices, self.scan.faces)
        return self._vertex_normals

    def mip(self, level: int) -> np.ndarray:
        """Texture pyramid level (0 = full size), built lazily by 2x area averaging."""
        import cv2

        while len(self._mips) <= level and min(self._mips[-1].shape[:2]) > 8:
            prev = self._mips[-1]
            self._mips.append(
                cv2.resize(prev, (prev.shape[1] // 2, prev.shape[0] // 2), interpolation=cv2.INTER_AREA)
            )
        return self._mips[min(level, len(self._mips) - 1)]

    def colors(self, face_id: np.ndarray, bary: np.ndarray, footprint: float = 1.0) -> np.ndarray:
        """Unlit colours (N, 3) float64 in [0, 1] at surface points.

        ``footprint``: texels per pixel at full resolution; picks the mip level.
        """
        scan = self.scan
        tri = scan.faces[face_id]
        if self.textured:
            uv = np.einsum("nk,nkd->nd", bary, scan.uv[tri])
            level = int(np.floor(np.log2(footprint))) if footprint > 1.5 else 0
            return bilinear_uint8(self.mip(level), uv)
        if scan.vertex_colors is not None:
            return np.clip(np.einsum("nk,nkd->nd", bary, scan.vertex_colors[tri]), 0.0, 1.0)
        return np.full((len(face_id), 3), UNTEXTURED_ALBEDO)

    def normals(self, face_id: np.ndarray, bary: np.ndarray, ray_dirs: np.ndarray) -> np.ndarray:
        """Interpolated unit normals (N, 3), flipped to face against ``ray_dirs``."""
        n = np.einsum("nk,nkd->nd", bary, self.vertex_normals[self.scan.faces[face_id]])
        length = np.linalg.norm(n, axis=1, keepdims=True)
        n = np.where(length > 1e-12, n / np.maximum(length, 1e-12), -ray_dirs)
        flip = np.einsum("nd,nd->n", n, ray_dirs) > 0
        n[flip] *= -1.0
        return n


def _texel_density(scan: Scan, face_id: np.ndarray) -> np.ndarray:
    """Texels per scan unit of faces: sqrt(uv area in texels / world area); 0 if degenerate."""
    tri = scan.faces[face_id]
    p = scan.vertices[tri]
    t = scan.uv[tri] * np.array(scan.texture.shape[1::-1], dtype=np.float64)
    area_w = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    area_t = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    return np.sqrt(area_t / np.maximum(area_w, 1e-300)) * (area_w > 0)


def weld(vertices: np.ndarray) -> np.ndarray:
    """Index (N,) of each vertex's position among the distinct positions (exact equality)."""
    order = np.lexsort(vertices.T[::-1])
    s = vertices[order]
    new = np.ones(len(vertices), dtype=bool)
    new[1:] = (s[1:] != s[:-1]).any(axis=1)
    inverse = np.zeros(len(vertices), dtype=np.int64)
    inverse[order] = np.cumsum(new) - 1
    return inverse


def welded_vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals accumulated over equal positions (UV seams split
    vertices in OBJ loaders), so seams do not show in the shading."""
    inverse = weld(vertices)
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = 2 x area
    n_pos = int(inverse.max()) + 1
    ids = inverse[faces].ravel()  # (3F,) corner -> position
    acc = np.stack([np.bincount(ids, weights=np.repeat(fn[:, d], 3), minlength=n_pos) for d in range(3)], 1)
    vn = acc[inverse]
    length = np.linalg.norm(vn, axis=1, keepdims=True)
    return np.where(length > 0, vn / np.maximum(length, 1e-300), 0.0)


def bilinear_uint8(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of a uint8 (H, W, 3) texture at uv (v up, wrapped); returns [0, 1].

    Texel centres sit at ``(i + 0.5) / size``; row 0 of the image is v = 1.
    """
    import cv2

    h, w = texture.shape[:2]
    n = len(uv)
    rows = max(1, -(-n // 1024))  # cv2.remap wants maps narrower than 32767 px
    x = np.zeros(rows * 1024, dtype=np.float32)
    y = np.zeros(rows * 1024, dtype=np.float32)
    x[:n] = np.mod(uv[:, 0], 1.0) * w - 0.5
    y[:n] = (1.0 - np.mod(uv[:, 1], 1.0)) * h - 0.5
    out = cv2.remap(
        texture,
        x.reshape(rows, 1024),
        y.reshape(rows, 1024),
        interpolation=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return out.reshape(-1, texture.shape[2])[:n].astype(np.float64) / 255.0


def to_uint8(img: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)


def shade(albedo: np.ndarray, normals: np.ndarray, c2w: np.ndarray, ambient: float) -> np.ndarray:
    """Lambert head-light shading: albedo (N, 3) [0, 1] times ambient + diffuse."""
    to_light = c2w[:3, :3] @ LIGHT_DIR_CAM
    diffuse = np.clip(normals @ to_light, 0.0, 1.0)
    return albedo * (ambient + (1.0 - ambient) * diffuse)[:, None]


def _footprint(sd: SceneData, face_id: np.ndarray, K: np.ndarray, depth: np.ndarray) -> float:
    """Median texels per pixel of the visible surface (drives the texture mip level)."""
    if not sd.textured or len(face_id) == 0:
        return 1.0
    # A pixel covers depth / f world units; a face holds `density` texels per world unit.
    # A fixed-stride subset of the hits is plenty for a median.
    step = max(1, len(face_id) // 4096)
    return float(np.median(_texel_density(sd.scan, face_id[::step]) * depth[::step] / K[0, 0]))


def new_buffers(width: int, height: int) -> ViewBuffers:
    """Empty buffers of one view (background everywhere)."""
    hw = (height, width)
    return ViewBuffers(
        np.zeros((*hw, 3), dtype=np.uint8),
        np.zeros((*hw, 3), dtype=np.uint8),
        np.zeros(hw),
        np.zeros(hw, dtype=bool),
        np.full(hw, -1, dtype=np.int32),
        np.zeros((*hw, 3), dtype=np.float32),
        np.zeros((*hw, 3), dtype=np.float32),
    )


def _fill(
    sd: SceneData, K, c2w, width, height, rows, cols, ambient, gl=None, out=None, shaded: bool = True
) -> ViewBuffers:
    """Cast the pixel-centre rays of pixels (rows, cols) and fill every buffer (shared by
    both backends). ``gl``: (albedo uint8 image, depth image) of a raster pass; ``out``:
    background-initialised buffers to write into (e.g. views of the stage's arrays);
    ``shaded=False``: leave the normal and lit buffers at zero (no vertex normals needed)."""
    _, dirs = pixel_rays(K, c2w, np.stack([cols, rows], axis=1))
    fid, b1, b2, _ = sd.caster.cast_raw(c2w[:3, 3], dirs)
    hit = fid >= 0
    pix = (rows * width + cols)[hit]
    fid, dirs = fid[hit], dirs[hit]
    b1, b2 = b1[hit], b2[hit]
    bary = np.stack([1.0 - b1 - b2, b1, b2], axis=1)
    n = sd.normals(fid, bary, dirs) if shaded else None
    buf = out if out is not None else new_buffers(width, height)
    npx = width * height
    flat = {k: getattr(buf, k).reshape(npx, -1) for k in ("albedo", "lit", "bary", "normal")}
    face_id, depth, mask = buf.face_id.reshape(npx), buf.depth.reshape(npx), buf.mask.reshape(npx)
    face_id[pix] = fid
    flat["bary"][pix] = bary
    if shaded:
        flat["normal"][pix] = n
    # Depth of the exact surface point of each hit (float64; embree's float32 tfar is ~1e-6
    # relative, an EGL depth buffer only ~1e-4): depth, face id and barycentrics agree.
    pts = np.einsum("nk,nkd->nd", bary, sd.scan.vertices[sd.scan.faces[fid]])
    z = (pts - c2w[:3, 3]) @ c2w[:3, 2]
    if gl is None:
        depth[pix] = z
        mask[pix] = True
        alb = sd.colors(fid, bary, _footprint(sd, fid, K, z))
        flat["albedo"][pix] = to_uint8(alb)
        if not shaded:
            return buf
        lit_px, lit_val = pix, shade(alb, n, c2w, ambient)
    else:
        flat["albedo"][:] = np.asarray(gl[0]).reshape(npx, 3)
        buf.raster_depth = np.ascontiguousarray(gl[1], dtype=np.float64)
        raster = buf.raster_depth.reshape(npx)
        mask[:] = raster > 0
        depth[:] = raster  # the raster depth stays only where the centre ray missed
        depth[pix] = z
        if not shaded:
            return buf
        lit_px = np.flatnonzero(mask)
        # Covered pixels whose centre ray missed have a zero normal: ambient only.
        lit_val = shade(
            flat["albedo"][lit_px] / 255.0, flat["normal"][lit_px].astype(np.float64), c2w, ambient
        )
    flat["lit"][lit_px] = to_uint8(lit_val)
    return buf


class EmbreeBackend:
    """Ray-cast every pixel centre inside the scan's projected bounding box."""

    name = "embree"

    def __init__(self, sd: SceneData) -> None:
        self.sd = sd

    def render(
        self,
        K,
        c2w,
        width: int,
        height: int,
        ambient: float,
        out: ViewBuffers | None = None,
        shaded: bool = True,
    ) -> ViewBuffers:
        u0, v0, u1, v1 = projected_box(K, c2w, self.sd.lo, self.sd.hi, width, height)
        rows, cols = np.mgrid[v0:v1, u0:u1]
        return _fill(
            self.sd, K, c2w, width, height, rows.ravel(), cols.ravel(), ambient, out=out, shaded=shaded
        )

    def close(self) -> None:
        pass


# --------------------------------------------------------------------------- OpenGL
_GL: dict = {}


def _select_platform() -> str:
    """Choose the headless PyOpenGL platform before OpenGL is imported."""
    if "PYOPENGL_PLATFORM" not in os.environ:
        if ctypes.util.find_library("OSMesa"):
            os.environ["PYOPENGL_PLATFORM"] = "osmesa"
        elif ctypes.util.find_library("EGL"):
            os.environ["PYOPENGL_PLATFORM"] = "egl"
        else:
            os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    return os.environ["PYOPENGL_PLATFORM"]


def gl_renderer(width: int, height: int):
    """The process-wide pyrender OffscreenRenderer (created once), or raise RuntimeError
    with the reason when no GL context can be made."""
    if "error" in _GL:
        raise RuntimeError(_GL["error"])
    if "renderer" not in _GL:
        platform = _select_platform()
        try:
            import pyrender

            _GL["renderer"] = pyrender.OffscreenRenderer(width, height)
            _GL["platform"] = platform
            atexit.register(_delete_renderer)
        except Exception as exc:  # import errors, missing libraries, context failures
            _GL["error"] = f"no OpenGL context ({platform}): {type(exc).__name__}: {exc}"
            LOG.info(_GL["error"])
            raise RuntimeError(_GL["error"]) from exc
    r = _GL["renderer"]
    r.viewport_width, r.viewport_height = width, height
    return r


_select_platform()  # before anything imports OpenGL (pyrender, PyOpenGL)


def gl_available() -> bool:
    try:
        gl_renderer(8, 8)
    except RuntimeError:
        return False
    return True


def gl_platform() -> str | None:
    return _GL.get("platform")


def _delete_renderer() -> None:
    r = _GL.pop("renderer", None)
    if r is not None:
        r.delete()


class PyrenderBackend:
    """Flat OpenGL raster pass for albedo, depth and coverage; embree for face ids."""

    name = "pyrender"

    def __init__(self, sd: SceneData) -> None:
        gl_renderer(8, 8)  # chooses the platform, then imports OpenGL; raises without a context
        import pyrender

        self.sd = sd
        scan = sd.scan
        # GL works in float32: centre the scan and scale it to a unit diagonal, so that GL
        # sees the same numbers whatever the unit (mm / cm / m renders match).
        self.shift = 0.5 * (sd.lo + sd.hi)
        self.scale = 1.0 / max(float(np.linalg.norm(sd.hi - sd.lo)), 1e-300)
        kwargs = {}
        if sd.textured:
            tex = pyrender.Texture(
                source=np.ascontiguousarray(scan.texture),
                source_channels="RGB",
                # bilinear within the nearest mip level (GL_LINEAR_MIPMAP_NEAREST), as the embree path
                sampler=pyrender.Sampler(magFilter=0x2601, minFilter=0x2701),
            )
            kwargs["texcoord_0"] = scan.uv.astype(np.float32)
            material = pyrender.MetallicRoughnessMaterial(
                baseColorFactor=[1.0, 1.0, 1.0, 1.0], baseColorTexture=tex
            )
        elif scan.vertex_colors is not None:
            kwargs["color_0"] = np.concatenate([scan.vertex_colors, np.ones((len(scan.vertices), 1))], 1)
            material = pyrender.MetallicRoughnessMaterial(baseColorFactor=[1.0, 1.0, 1.0, 1.0])
        else:
            g = UNTEXTURED_ALBEDO
            material = pyrender.MetallicRoughnessMaterial(baseColorFactor=[g, g, g, 1.0])
        prim = pyrender.Primitive(
            positions=((scan.vertices - self.shift) * self.scale).astype(np.float32),
            indices=scan.faces.astype(np.uint32),
            material=material,
            **kwargs,
        )
        self.scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[1.0, 1.0, 1.0])
        self.scene.add(pyrender.Mesh([prim]))
        self.camera = pyrender.IntrinsicsCamera(1.0, 1.0, 0.0, 0.0, znear=0.01, zfar=1.0)
        self.cam_node = self.scene.add(self.camera, pose=np.eye(4))
        self.radius = 0.5  # of the normalised scan
        self._flags = pyrender.RenderFlags.FLAT | pyrender.RenderFlags.SKIP_CULL_FACES

    def render(
        self,
        K,
        c2w,
        width: int,
        height: int,
        ambient: float,
        out: ViewBuffers | None = None,
        shaded: bool = True,
    ) -> ViewBuffers:
        r = gl_renderer(width, height)
        cam = self.camera
        cam.fx, cam.fy = float(K[0, 0]), float(K[1, 1])
        cam.cx, cam.cy = float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5  # GL pixel centres at +0.5
        dist = float(np.linalg.norm(c2w[:3, 3] - self.shift)) * self.scale
        cam.znear = max(dist - 1.05 * self.radius, 1e-3 * dist)
        cam.zfar = dist + 1.05 * self.radius
        pose = c2w @ CV_TO_GL
        pose[:3, 3] = (pose[:3, 3] - self.shift) * self.scale
        self.scene.set_pose(self.cam_node, pose)
        color, depth = r.render(self.scene, flags=self._flags)
        # pyrender keys its shader-program cache on the GL context object, which OSMesa hands
        # out anew on every call: without this every view compiles and keeps another program
        # (~12 MiB per scan). Clearing costs nothing since the cache never hits here.
        programs = getattr(getattr(r, "_renderer", None), "_program_cache", None)
        if programs is not None:
            programs.clear()
        # pyrender hands back negative-stride, read-only arrays: copy them contiguous.
        color = np.ascontiguousarray(color[..., :3])
        depth = np.ascontiguousarray(depth, dtype=np.float64) / self.scale
        rows, cols = np.nonzero(depth > 0)
        return _fill(
            self.sd, K, c2w, width, height, rows, cols, ambient, gl=(color, depth), out=out, shaded=shaded
        )

    def close(self) -> None:
        self.scene.clear()


def make_backend(sd: SceneData, backend: str) -> EmbreeBackend | PyrenderBackend:
    """``"auto"``: pyrender when a GL context can be made, else embree."""
    if backend == "embree":
        return EmbreeBackend(sd)
    if backend == "pyrender":
        return PyrenderBackend(sd)
    if gl_available():
        return PyrenderBackend(sd)
    LOG.info("render: no OpenGL context (%s); using the embree ray caster", _GL.get("error"))
    return EmbreeBackend(sd)
