"""Raw scans: the :class:`Scan` container and its loader.

A scan lives in its **scan frame**: the raw file's coordinates, in the unit the manifest
states (``mm``, ``cm`` or ``m``; ``unit_to_m`` converts). Where the dataset adapter knows
them, ``up`` and ``forward`` name the scan's axes (``"+y"``, ``"-z"``, ...); ``None`` means
unknown (the landmarks stage then probes the candidates).

Loading uses trimesh (OBJ+MTL+texture, PLY, GLB). trimesh splits OBJ vertices at UV seams,
so ``uv`` is per vertex and ``vertices`` may hold duplicated positions: compare positions,
not vertex indices, with other tools.
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from headprep.errors import InputError

LOG = logging.getLogger("headprep")

UNIT_TO_M = {"m": 1.0, "cm": 0.01, "mm": 0.001}
MESH_SUFFIXES = (".obj", ".ply", ".glb", ".gltf", ".off", ".stl")


@dataclass
class Scan:
    """A textured triangle mesh in its scan frame.

    Attributes:
        scan_id: the manifest id.
        vertices: (N, 3) float64, scan frame, in ``unit``.
        faces: (F, 3) int64 vertex indices.
        unit: ``"mm"``, ``"cm"`` or ``"m"``.
        uv: (N, 2) float64 texture coordinates in [0, 1] (OpenGL convention, v up) or None.
        texture: (H, W, 3) uint8 RGB image, row 0 at the top, or None.
        vertex_colors: (N, 3) float64 in [0, 1] or None.
        up / forward: axis names such as ``"+y"`` / ``"+z"``, or None when unknown.
        source: path of the mesh file.
        warnings: non-fatal problems found while loading (for the summary).
    """

    scan_id: str
    vertices: np.ndarray
    faces: np.ndarray
    unit: str = "m"
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    vertex_colors: np.ndarray | None = None
    up: str | None = None
    forward: str | None = None
    source: str = ""
    warnings: list[str] = field(default_factory=list)

    @property
    def unit_to_m(self) -> float:
        return UNIT_TO_M[self.unit]

    @property
    def extent(self) -> float:
        """Bounding-box diagonal in scan units."""
        return float(np.linalg.norm(self.vertices.max(0) - self.vertices.min(0)))

    def to_trimesh(self):
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    def colors_at(self, face_ids: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """Unlit colour in [0, 1] at surface points given by face id + barycentrics.

        Texture colours are sampled bilinearly at the interpolated UV; without a texture the
        vertex colours are interpolated; without either a neutral grey is returned.
        """
        face_ids = np.asarray(face_ids, dtype=np.int64)
        bary = np.asarray(bary, dtype=np.float64)
        tri = self.faces[face_ids]
        if self.texture is not None and self.uv is not None:
            uv = np.einsum("nk,nkd->nd", bary, self.uv[tri])
            return sample_texture(self.texture, uv)
        if self.vertex_colors is not None:
            return np.clip(np.einsum("nk,nkd->nd", bary, self.vertex_colors[tri]), 0.0, 1.0)
        return np.full((len(face_ids), 3), 0.7)


def sample_texture(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear texture lookup. ``uv`` in [0, 1] with v up (OBJ convention); returns [0, 1]."""
    h, w = texture.shape[:2]
    img = texture.astype(np.float64) / 255.0
    u = np.mod(uv[:, 0], 1.0) if np.any((uv[:, 0] < 0) | (uv[:, 0] > 1)) else uv[:, 0]
    v = np.mod(uv[:, 1], 1.0) if np.any((uv[:, 1] < 0) | (uv[:, 1] > 1)) else uv[:, 1]
    # Texel centres sit at (i + 0.5) / size; row 0 of the image is v = 1.
    x = u * w - 0.5
    y = (1.0 - v) * h - 0.5
    x0 = np.clip(np.floor(x).astype(np.int64), 0, w - 1)
    y0 = np.clip(np.floor(y).astype(np.int64), 0, h - 1)
    x1 = np.clip(x0 + 1, 0, w - 1)
    y1 = np.clip(y0 + 1, 0, h - 1)
    fx = np.clip(x - x0, 0.0, 1.0)[:, None]
    fy = np.clip(y - y0, 0.0, 1.0)[:, None]
    top = img[y0, x0] * (1 - fx) + img[y0, x1] * fx
    bottom = img[y1, x0] * (1 - fx) + img[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def file_sha256(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def _err(code: str, scan_id: str, path: Path, what: str, hint: str) -> InputError:
    return InputError(code, f"scan {scan_id!r}: {what} ({path})", hint)


def load_scan(
    path: str | Path,
    *,
    scan_id: str | None = None,
    unit: str = "m",
    texture_path: str | Path | None = None,
    up: str | None = None,
    forward: str | None = None,
    allowed_root: str | Path | None = None,
) -> Scan:
    """Load and validate a scan.

    Args:
        path: mesh file (OBJ with MTL and texture, PLY, GLB, ...).
        scan_id: the manifest id used in messages (defaults to the file stem).
        unit: the scan's unit.
        texture_path: explicit texture image; overrides the MTL's ``map_Kd``.
        up, forward: known axes of the scan frame.
        allowed_root: when given, texture files outside this folder are never read (the scan
            is loaded untextured with a warning).

    Raises:
        InputError: E101 missing, E102 empty, E103 unreadable, E104 non-finite, E105 bad
            face indices, E106 no non-degenerate face, E108 unsupported format.
    """
    import trimesh

    path = Path(path)
    sid = scan_id or path.stem
    hint = "check the file, or drop the scan from the manifest"
    if unit not in UNIT_TO_M:
        raise InputError("E112", f"scan {sid!r}: unknown unit {unit!r}", "use mm, cm or m")
    if not path.is_file():
        raise _err("E101", sid, path, "mesh file not found", "fix the manifest's mesh path")
    if path.stat().st_size == 0:
        raise _err("E102", sid, path, "mesh file is empty", hint)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise _err("E108", sid, path, f"unsupported mesh format {suffix!r}", "convert to OBJ/PLY")
    skip_materials = False
    early_warnings: list[str] = []
    if suffix == ".obj":
        _precheck_obj(path, sid)
        outside = _material_files_outside(path, Path(allowed_root) if allowed_root else path.parent)
        if outside:
            skip_materials = True
            early_warnings.append(
                f"material file(s) outside the dataset root not read: {outside}; untextured"
            )
    try:
        # No maintain_order: with it trimesh keeps one UV per OBJ vertex (wrong at UV seams)
        # or drops the UVs entirely when some vertices are unreferenced.
        loaded = trimesh.load(path, process=False, skip_materials=skip_materials)
    except Exception as exc:  # trimesh raises many types on garbage
        raise _err("E103", sid, path, f"mesh file unreadable: {type(exc).__name__}: {exc}", hint) from exc
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.geometry.values() if isinstance(g, trimesh.Trimesh)]
        if not geoms:
            raise _err("E103", sid, path, "file holds no triangle mesh", hint)
        loaded = geoms[0] if len(geoms) == 1 else trimesh.util.concatenate(geoms)
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise _err("E103", sid, path, "file holds no triangles (truncated or not a mesh?)", hint)
    vertices = np.asarray(loaded.vertices, dtype=np.float64)
    faces = np.asarray(loaded.faces, dtype=np.int64)
    if not np.isfinite(vertices).all():
        bad = int((~np.isfinite(vertices)).any(1).sum())
        raise _err("E104", sid, path, f"{bad} vertices have NaN or infinite coordinates", hint)
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise _err("E105", sid, path, f"faces index past the {len(vertices)} vertices", hint)
    area = np.linalg.norm(
        np.cross(
            vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]]
        ),
        axis=1,
    )
    if not (area > 0).any():
        raise _err("E106", sid, path, "every face has zero area", hint)

    scan = Scan(
        sid, vertices, faces, unit=unit, up=up, forward=forward, source=str(path), warnings=early_warnings
    )
    _attach_visuals(scan, loaded, path, texture_path, allowed_root, use_materials=not skip_materials)
    return scan


def _precheck_obj(path: Path, sid: str) -> None:
    """Catch binary garbage and truncated OBJs that trimesh would half-accept."""
    with open(path, "rb") as fh:
        head = fh.read(4096)
    if b"\x00" in head:
        raise _err("E103", sid, path, "not a text OBJ file (binary data)", "re-export the scan as OBJ")
    n_vertices = 0
    last_ok = True
    with open(path, "rb") as fh:
        for raw in fh:
            line = raw.strip()
            if line.startswith(b"v "):
                n_vertices += 1
                last_ok = len(line.split()) >= 4
            elif line.startswith(b"f "):
                parts = line.split()[1:]
                last_ok = len(parts) >= 3
                for p in parts:
                    idx = int(p.split(b"/")[0]) if p.split(b"/")[0].lstrip(b"-").isdigit() else 0
                    if idx == 0 or idx > n_vertices or -idx > n_vertices:
                        raise _err(
                            "E105" if idx else "E103",
                            sid,
                            path,
                            f"face refers to vertex {idx} of {n_vertices}",
                            "the OBJ is truncated or corrupt; re-export it",
                        )
    if not last_ok:
        raise _err("E103", sid, path, "OBJ ends in a partial line (truncated)", "re-export the scan")


def _material_files_outside(path: Path, root: Path) -> list[str]:
    """MTL files and textures an OBJ refers to that lie outside ``root`` (never read)."""
    bad = []
    with open(path, errors="replace") as fh:
        mtls = [line.split(None, 1)[1].strip() for line in fh if line.startswith("mtllib ")]
    for name in mtls:
        mtl = path.parent / name
        if not _inside(mtl, root):
            bad.append(name)
            continue
        if mtl.is_file():
            for line in mtl.read_text(errors="replace").splitlines():
                parts = line.strip().split()
                if parts and parts[0].lower().startswith("map_") and len(parts) > 1:
                    if not _inside(mtl.parent / parts[-1], root):
                        bad.append(parts[-1])
    return bad


def _attach_visuals(
    scan: Scan, mesh, path: Path, texture_path, allowed_root, use_materials: bool = True
) -> None:
    import trimesh
    from PIL import Image

    visual = mesh.visual
    uv = getattr(visual, "uv", None)
    if uv is not None and len(uv) == len(scan.vertices):
        scan.uv = np.asarray(uv, dtype=np.float64)
    image = None
    if texture_path is not None:
        tpath = Path(texture_path)
        if allowed_root is not None and not _inside(tpath, Path(allowed_root)):
            scan.warnings.append(f"texture {tpath} is outside the dataset root: not read")
        elif not tpath.is_file():
            scan.warnings.append(f"texture {tpath} not found: rendering untextured")
        else:
            try:
                image = Image.open(tpath)
                image.load()
            except Exception as exc:
                scan.warnings.append(f"texture {tpath} is not an image ({exc}): untextured")
                image = None
    elif use_materials and isinstance(visual, trimesh.visual.TextureVisuals):
        mat = visual.material
        image = getattr(mat, "image", None) or getattr(mat, "baseColorTexture", None)
        if image is None and scan.uv is not None:
            scan.warnings.append(f"{path.name}: UVs but no readable texture: untextured")
    if image is not None and scan.uv is not None:
        scan.texture = np.ascontiguousarray(np.asarray(image.convert("RGB"), dtype=np.uint8))
    elif isinstance(visual, trimesh.visual.ColorVisuals) and visual.kind == "vertex":
        vc = np.asarray(visual.vertex_colors, dtype=np.float64)[:, :3] / 255.0
        if len(vc) == len(scan.vertices):
            scan.vertex_colors = vc


def _inside(path: Path, root: Path) -> bool:
    try:
        path.resolve().relative_to(root.resolve())
    except ValueError:
        return False
    return True


def scan_content_hash(mesh_path: Path, texture_path: Path | None = None) -> str:
    """sha256 over the mesh, its MTL files and its textures, as sorted (name, sha) pairs."""
    import json

    parts = [(mesh_path.name, file_sha256(mesh_path))]
    extra: list[Path] = []
    if mesh_path.suffix.lower() == ".obj":
        for line in mesh_path.read_text(errors="replace").splitlines()[:2000]:
            if line.startswith("mtllib "):
                mtl = mesh_path.parent / line.split(None, 1)[1].strip()
                if mtl.is_file() and _inside(mtl, mesh_path.parent):
                    extra.append(mtl)
                    for ml in mtl.read_text(errors="replace").splitlines():
                        if ml.strip().startswith("map_Kd"):
                            tex = mtl.parent / ml.strip().split()[-1]
                            if tex.is_file() and _inside(tex, mesh_path.parent):
                                extra.append(tex)
    if texture_path is not None and Path(texture_path).is_file():
        extra.append(Path(texture_path))
    for p in sorted(set(extra)):
        parts.append((p.name, file_sha256(p)))
    return hashlib.sha256(json.dumps(sorted(parts)).encode()).hexdigest()
