"""Raw scans: the :class:`Scan` container and its loader.

A scan lives in its **scan frame**: the raw file's coordinates, in its unit: the one the
manifest declares (``mm``, ``cm``, ``dm``, ``m``, ``in``) or ``auto``, found from the face by
the landmarks stage (:mod:`headprep.scan.units`; :meth:`Scan.with_unit`); ``unit_to_m``
converts. Where the dataset adapter knows them, ``up`` and ``forward`` name the scan's
axes (``"+y"``, ``"-z"``, ...); ``None`` means unknown (the render stage then probes them).

Loading uses trimesh (OBJ+MTL+texture, PLY, GLB). A glTF / GLB scene is baked into one
mesh in its world frame: each node's transform (rotation, scale, translation) is applied,
so the scan frame is the frame viewers show. Side files (MTL, textures, buffers) are
opened only through a resolver confined to the dataset root that records what it serves;
the scan's content hash (:func:`scan_content_hash`) covers exactly those files.

trimesh splits OBJ vertices at UV seams, so ``uv`` is per vertex and ``vertices`` may hold
duplicated positions: compare positions, not vertex indices, with other tools.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from headprep.errors import ContractError, InputError
from headprep.scan.obj_fast import load_simple_obj
from headprep.scan.units import DECLARABLE
from headprep.scan.units import UNIT_TO_M as _UNIT_TO_M

LOG = logging.getLogger("headprep")

UNIT_TO_M = _UNIT_TO_M  # re-exported: m, dm, cm, mm, in
MESH_SUFFIXES = (".obj", ".ply", ".glb", ".gltf", ".off", ".stl")


@dataclass
class Scan:
    """A textured triangle mesh in its scan frame.

    Attributes:
        scan_id: the manifest id.
        vertices: (N, 3) float64, scan frame, in ``unit``.
        faces: (F, 3) int64 vertex indices.
        unit: ``"mm"``, ``"cm"``, ``"dm"``, ``"m"``, ``"in"``, ``"auto"`` (not declared: the
            landmarks stage finds it, :mod:`headprep.scan.units`) or ``"est"`` (an estimated scale).
        m_per_unit: metres per scan unit once the unit was found (set by :meth:`with_unit`
            with the landmarks stage's choice, kept in ``unit_choice``); None = from ``unit``.
        uv: (N, 2) float64 texture coordinates in [0, 1] (OpenGL convention, v up) or None.
        texture: (H, W, 3) uint8 RGB image, row 0 at the top, or None.
        vertex_colors: (N, 3) float64 in [0, 1] or None.
        up / forward: axis names such as ``"+y"`` / ``"+z"``, or None when unknown.
        source: path of the mesh file.
        warnings: non-fatal problems found while loading (for the summary).
        files: resolved path of every file the load read (the mesh first, then MTL,
            textures, buffers): exactly files the scan's content hash covers.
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
    files: list[str] = field(default_factory=list)
    m_per_unit: float | None = None
    unit_choice: object = None  # headprep.scan.units.UnitChoice once the unit was found

    @property
    def unit_to_m(self) -> float:
        """Metres per scan unit (the found unit where it was found, else the declared one)."""
        if self.m_per_unit is not None:
            return float(self.m_per_unit)
        if self.unit not in UNIT_TO_M:
            raise ContractError(
                f"[E303] scan {self.scan_id!r}: unit {self.unit!r} is not resolved yet "
                "(it is found by the landmarks stage)",
                "report it: a stage used the scan's metric size before the landmarks stage ran",
                code="E303",
            )
        return UNIT_TO_M[self.unit]

    def with_unit(self, choice) -> Scan:
        """A copy in the found unit (a :class:`headprep.scan.units.UnitChoice`; same vertices:
        only what a unit means changes)."""
        import dataclasses

        return dataclasses.replace(
            self, unit=choice.unit, m_per_unit=float(choice.m_per_unit), unit_choice=choice
        )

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


def read_scan(
    path: str | Path,
    *,
    scan_id: str | None = None,
    unit: str = "auto",
    texture_path: str | Path | None = None,
    up: str | None = None,
    forward: str | None = None,
    allowed_root: str | Path | None = None,
) -> Scan:
    """Load and validate a scan.

    Every file besides the mesh (MTL, textures, glTF buffers, a PLY's ``TextureFile``) is
    opened through one resolver that serves only the files :func:`scan_inputs` found, i.e.
    exactly the files the scan's content hash covers, and records what it served:
    ``Scan.files`` lists every file the load read. A file outside ``allowed_root`` is never
    opened (the scan loads without it, with a warning).

    Args:
        path: mesh file (OBJ with MTL and texture, PLY, GLB, ...).
        scan_id: the manifest id used in messages (defaults to the file stem).
        unit: the scan's declared unit, or ``"auto"``.
        texture_path: explicit texture image; overrides the MTL's ``map_Kd``.
        up, forward: known axes of the scan frame.
        allowed_root: the dataset root: no file outside it is read (default: the mesh's
            folder).

    Raises:
        InputError: E101 missing, E102 empty, E103 unreadable, E104 non-finite (or beyond
            1e6 m in the stated unit), E105 bad face indices, E106 no non-degenerate face,
            E108 unsupported format.
    """
    import trimesh

    path = Path(path)
    sid = scan_id or path.stem
    hint = "check the file, or drop the scan from the manifest"
    if unit not in DECLARABLE:
        raise InputError(
            "E112", f"scan {sid!r}: unknown unit {unit!r}", f"use one of {', '.join(DECLARABLE)}"
        )
    if not path.is_file():
        raise _err("E101", sid, path, "mesh file not found", "fix the manifest's mesh path")
    if path.stat().st_size == 0:
        raise _err("E102", sid, path, "mesh file is empty", hint)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise _err("E108", sid, path, f"unsupported mesh format {suffix!r}", "convert to OBJ/PLY")
    inputs = scan_inputs(path, texture_path, allowed_root, scan_id=sid)
    resolver = _Resolver(path, inputs.root, allow=inputs.paths)
    # The usual scanner layout goes through the vectorised reader, which gives trimesh's
    # exact result (headprep.scan.obj_fast); anything else through trimesh.
    loaded = _read_obj(path, sid, resolver) if suffix == ".obj" else None
    try:
        # No maintain_order: with it trimesh keeps one UV per OBJ vertex (wrong at UV seams)
        # or drops the UVs entirely when some vertices are unreferenced.
        if loaded is None:
            loaded = trimesh.load(path, process=False, resolver=resolver)
    except Exception as exc:  # trimesh raises many types on garbage
        raise _err("E103", sid, path, f"mesh file unreadable: {type(exc).__name__}: {exc}", hint) from exc
    if isinstance(loaded, trimesh.Scene):
        geoms = _scene_meshes(loaded)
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
    far = float(np.abs(vertices).max()) if vertices.size else 0.0
    if far * UNIT_TO_M.get(unit, 1.0) > 1e6:  # 1000 km: no head scan; squares would overflow float32
        what = f"coordinates up to {far:.3g} {unit}, beyond 1e6 m (float32 overflow)"
        raise _err("E104", sid, path, what, "check the manifest's unit, or re-export the scan")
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

    scan = Scan(sid, vertices, faces, unit=unit, up=up, forward=forward, source=str(path))
    scan.files = [str(path.resolve())] + [str(p) for p in resolver.opened if p != path.resolve()]
    refused = sorted(set(resolver.refused) | set(inputs.refused))
    if refused:
        scan.warnings.append(f"file(s) outside the dataset root not read: {refused}")
    if resolver.unkeyed:
        scan.warnings.append(
            f"file(s) {sorted(set(resolver.unkeyed))} not read: the loader asked for them but the "
            "scan key does not cover them (a headprep bug: please report it)"
        )
    _attach_visuals(scan, loaded, path, texture_path, inputs)
    return scan


def _scene_meshes(scene) -> list:
    """The triangle meshes of a loaded scene, each moved by its node's world transform (the
    frame a viewer shows: a glTF node's rotation, scale and translation are baked in; a
    geometry instanced by two nodes gives two meshes), in the order of ``scene.geometry``.
    An identity transform (every OBJ / PLY scene) keeps the geometry as loaded; a
    geometry no node references is kept as loaded. Like ``Scene.dump``, but in a fixed
    order and without copying untransformed meshes; UVs, textures and vertex colours
    travel with each copy (a mirroring transform flips the faces' winding, not the vertex
    order)."""
    import trimesh

    graph = scene.graph
    placed = set(graph.nodes_geometry)
    nodes_of = graph.geometry_nodes
    out = []
    for name, geom in scene.geometry.items():
        if not isinstance(geom, trimesh.Trimesh):
            continue
        nodes = [n for n in nodes_of.get(name, ()) if n in placed]
        if not nodes:
            out.append(geom)
            continue
        for node in nodes:
            transform = np.asarray(graph[node][0], dtype=np.float64)
            if np.array_equal(transform, np.eye(4)):
                out.append(geom)
            else:
                moved = geom.copy()
                moved.apply_transform(transform)
                out.append(moved)
    return out


_OBJ_F_BODY = re.compile(rb"^[ \t\r\x0b\x0c]*f ([^\n]*)", re.M)  # a face line's indices
_WHITESPACE = np.zeros(256, dtype=bool)
_WHITESPACE[list(b" \t\n\r\x0b\x0c")] = True  # bytes.split()'s separators
_INDEX_BYTE = np.zeros(256, dtype=bool)
_INDEX_BYTE[list(b" 0123456789-")] = True
_INDENTED = re.compile(rb"\n[ \t\r\x0b\x0c]")
_CHUNK = 1 << 23  # bytes of face indices parsed at a time (bounds the temporaries)
_INDEX = re.compile(rb"-?[0-9]+")  # a face token's vertex index


def _read_obj(path: Path, sid: str, resolver):
    """The mesh from the vectorised reader, or None where the file needs trimesh, after
    :func:`_precheck_obj`. Where the reader read the file, its parse has checked the face
    references (the precheck's own pass over the bytes is then skipped)."""
    data = path.read_bytes()
    if b"\x00" in data[:4096]:
        raise _err("E103", sid, path, "not a text OBJ file (binary data)", "re-export the scan as OBJ")
    try:
        fast = load_simple_obj(data, resolver)
    except Exception as exc:  # numpy / trimesh on garbage the checks let through
        LOG.debug("scan %s: vectorised OBJ reader failed (%s); reading with trimesh", sid, exc)
        fast = None
    _precheck_obj(data, path, sid, refs_known=fast is not None)
    return fast


def _precheck_obj(data: bytes, path: Path, sid: str, *, refs_known: bool = False) -> None:
    """Catch truncated OBJs that trimesh would half-accept.

    Every face must refer to vertices defined before it (1-based, or negative from the
    last), and the last vertex or face line must be whole. A vectorised pass over the
    file's bytes vouches for the usual layout (all vertices first, integer indices); it
    takes 0.05 s on a 100k-face scan where the loop over the lines took 0.34 s. Anything it
    cannot vouch for goes through the line-by-line check, which finds and names the fault.
    ``refs_known``: the references were already checked (the vectorised reader's parse).
    """
    if not refs_known and not _obj_refs_ok(data):
        _precheck_obj_lines(data, path, sid)
    if not _obj_last_line_ok(data):
        raise _err("E103", sid, path, "OBJ ends in a partial line (truncated)", "re-export the scan")


def _obj_refs_ok(data: bytes) -> bool:
    """True when all vertices precede the first face and every face index is an integer
    naming one of them; False when that does not hold or this pass cannot tell."""
    if data[:1] in (b" ", b"\t", b"\r", b"\x0b", b"\x0c") or _INDENTED.search(data):
        return False  # indented lines: only the line-by-line check reads them as bytes.strip() does
    first_f = 0 if data.startswith(b"f ") else data.find(b"\nf ") + 1
    if first_f == 0 and not data.startswith(b"f "):
        return True  # no faces
    if data.find(b"\nv ", first_f) >= 0:
        return False  # a vertex after a face: the count differs from face to face
    n_vertices = data.count(b"\nv ", 0, first_f) + data.startswith(b"v ")
    region = data[first_f:].rstrip()
    if region.count(b"\n") == region.count(b"\nf "):
        body = region[2:].replace(b"\nf ", b"\n")  # only face lines from here on
    else:
        body = b"\n".join(_OBJ_F_BODY.findall(region))
    arr = np.frombuffer(body, dtype=np.uint8)
    lo = 0
    while lo < len(arr):
        hi = min(lo + _CHUNK, len(arr))
        while hi < len(arr) and not _WHITESPACE[arr[hi]]:
            hi += 1  # cut at a separator
        idx = _first_indices(arr[lo:hi])
        if idx is None or not np.all((idx != 0) & (idx <= n_vertices) & (-idx <= n_vertices)):
            return False
        lo = hi
    return True


def _first_indices(chunk: np.ndarray) -> np.ndarray | None:
    """The vertex index (before the first '/') of every whitespace-separated token of
    ``chunk`` (uint8), or None where a token's index is not a plain integer."""
    ws = _WHITESPACE[chunk]
    starts = ~ws & np.concatenate([[True], ws[:-1]])
    n_tokens = int(np.count_nonzero(starts))
    if n_tokens == 0:
        return np.zeros(0, dtype=np.int64)
    slash = chunk == ord("/")
    seen = np.cumsum(slash, dtype=np.int32)  # slashes so far
    since_ws = np.maximum.accumulate(np.where(ws, seen, 0))  # ... up to the last separator
    keep = seen == since_ws  # no slash yet in this token
    kept = np.where(ws, ord(" "), chunk)[keep]
    if not len(kept) or not _INDEX_BYTE[kept].all():
        return None  # e.g. "+3", "x", "#": not a plain integer
    # Every token must read as -?[0-9]+: a '-' only first, and followed by a digit.
    gap = kept == ord(" ")
    minus = kept == ord("-")
    first = np.concatenate([[True], gap[:-1]])
    digit_next = np.concatenate([~gap[1:] & ~minus[1:], [False]])
    if not np.all(~minus | (first & digit_next)):
        return None
    if int(np.count_nonzero(~gap & first)) != n_tokens:
        return None  # a token with no index ("/2")
    idx = np.fromstring(kept.tobytes(), dtype=np.int64, sep=" ")
    return idx if len(idx) == n_tokens else None


def _obj_last_line_ok(data: bytes) -> bool:
    """The last vertex or face line is whole: 3 coordinates, or 3 indices (or more)."""
    end = len(data)
    while end > 0:
        start = data.rfind(b"\n", 0, end) + 1
        line = data[start:end].strip()
        if line.startswith((b"v ", b"f ")):
            return len(line.split()) >= 4
        end = start - 1
    return True


def _precheck_obj_lines(data: bytes, path: Path, sid: str) -> None:
    """The line-by-line check of :func:`_precheck_obj`: raises E103 / E105 at the first bad face."""
    n_vertices = 0
    for raw in data.split(b"\n"):
        line = raw.strip()
        if line.startswith(b"v "):
            n_vertices += 1
        elif line.startswith(b"f "):
            for p in line.split()[1:]:
                head = p.split(b"/")[0]
                idx = int(head) if _INDEX.fullmatch(head) else 0  # "--1", "3-", "+2", "x": 0
                if idx == 0 or idx > n_vertices or -idx > n_vertices:
                    raise _err(
                        "E105" if idx else "E103",
                        sid,
                        path,
                        f"face refers to vertex {idx} of {n_vertices}",
                        "the OBJ is truncated or corrupt; re-export it",
                    )


def _attach_visuals(scan: Scan, mesh, path: Path, texture_path, inputs: ScanInputs) -> None:
    import trimesh
    from PIL import Image

    visual = mesh.visual
    uv = getattr(visual, "uv", None)
    if uv is not None and len(uv) == len(scan.vertices):
        scan.uv = np.asarray(uv, dtype=np.float64)
    image = None
    if texture_path is not None:
        tpath = Path(texture_path)
        if not path_inside(tpath, inputs.root):
            scan.warnings.append(f"texture {tpath} is outside the dataset root: not read")
        elif not tpath.is_file():
            scan.warnings.append(f"texture {tpath} not found: rendering untextured")
        elif tpath.resolve() not in inputs.paths:  # appeared after the key was computed
            scan.warnings.append(f"texture {tpath} is not in the scan key: not read; rerun")
        else:
            try:
                image = Image.open(tpath)
                image.load()
            except Exception as exc:
                scan.warnings.append(f"texture {tpath} is not an image ({exc}): untextured")
                image = None
            if str(tpath.resolve()) not in scan.files:
                scan.files.append(str(tpath.resolve()))
    elif isinstance(visual, trimesh.visual.TextureVisuals):
        mat = visual.material
        image = getattr(mat, "image", None) or getattr(mat, "baseColorTexture", None)
        if path.suffix.lower() == ".obj" and image is not None and "file_path" not in image.info:
            image = None  # trimesh's 2x2 grey stand-in for a missing / unread MTL texture
        if image is None and scan.uv is not None:
            scan.warnings.append(f"{path.name}: UVs but no readable texture: untextured")
    if image is not None and scan.uv is not None:
        scan.texture = np.ascontiguousarray(np.asarray(image.convert("RGB"), dtype=np.uint8))
    elif isinstance(visual, trimesh.visual.ColorVisuals) and visual.kind == "vertex":
        vc = np.asarray(visual.vertex_colors, dtype=np.float64)[:, :3] / 255.0
        if len(vc) == len(scan.vertices):
            scan.vertex_colors = vc


def path_inside(path: Path, root: Path) -> bool:
    """Whether ``path`` (symlinks resolved) lies inside ``root``."""
    try:
        path.resolve().relative_to(root.resolve())
    except (ValueError, OSError):
        return False
    return True


# ---------------------------------------------------------------------------- inputs and hash
#
# The scan's content hash covers exactly the files the loader reads: the mesh, and every
# file trimesh asks the resolver for (MTL, textures, glTF buffers and images, a PLY's
# TextureFile), plus the manifest's texture. ``scan_inputs`` finds that set without parsing
# the geometry: it runs trimesh's own reference-finding code (the OBJ's first ``mtllib``,
# ``parse_mtl``, the PLY header parser; the glTF URIs) against a recording resolver, and
# ``read_scan`` then serves trimesh only the files of that set (so the key can never miss a
# file the load read). The set, each file's sha256 and its stat are memoised per process;
# a memo entry is reused while every file's (inode, size, mtime, ctime) is unchanged and
# every name probed but absent is still absent.

HASH_FORMAT = 2  # 1: mesh + MTL + map_Kd by base name (first 2,000 OBJ lines); 2: every file read
Stat = tuple[int, int, int, int]


def _stat(path: Path) -> Stat:
    st = os.stat(path)
    return (st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)


@dataclass(frozen=True)
class ScanFile:
    """One file a scan's load reads.

    Attributes:
        name: path relative to the mesh's folder as the scan refers to it (posix), e.g.
            ``s.mtl``, ``my texture.png``, ``../textures/s.png``; the mesh: its file name.
        path: the resolved absolute path.
        probe: the path as opened (symlinks not followed: its stat sees a retargeted link).
        sha256: hex digest of the bytes read.
        stat: (inode, size, mtime_ns, ctime_ns) taken before reading.
    """

    name: str
    path: Path
    probe: Path
    sha256: str
    stat: Stat


@dataclass(frozen=True)
class ScanInputs:
    """Every file loading a scan reads, as found by :func:`scan_inputs`.

    Attributes:
        mesh: the mesh file.
        files: the other files read (MTL, textures, buffers), sorted by name.
        texture: name of the manifest's texture (it overrides the MTL's), '' if none.
        root: the folder no file may leave (the dataset root).
        refused: names the scan refers to that resolve outside ``root`` (never opened).
        absent: paths probed that are not files (one appearing changes the inputs).
    """

    mesh: ScanFile
    files: tuple[ScanFile, ...]
    texture: str
    root: Path
    refused: tuple[str, ...] = ()
    absent: tuple[Path, ...] = ()

    @property
    def paths(self) -> frozenset[Path]:
        return frozenset([self.mesh.path, *(f.path for f in self.files)])

    def digest(self) -> str:
        """sha256 of the canonical JSON of (mesh name + sha, every other file's name + sha,
        the manifest texture's name)."""
        payload = {
            "format": HASH_FORMAT,
            "mesh": [self.mesh.name, self.mesh.sha256],
            "files": [[f.name, f.sha256] for f in self.files],
            "texture": self.texture,
        }
        return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()

    def unchanged(self) -> bool:
        """True while no file of the set changed and no absent candidate appeared."""
        try:
            if any(_stat(f.probe) != f.stat for f in (self.mesh, *self.files)):
                return False
        except OSError:
            return False
        return not any(p.is_file() for p in self.absent)


class _Resolver:
    """What trimesh opens a scan's side files with: the candidate names of trimesh's
    ``FilePathResolver.get`` (the name, without a leading '/', its base name), relative to
    the mesh's folder, but refused outside ``root``, limited to ``allow`` (when given) and
    recording every file served (``opened``: resolved path -> :class:`ScanFile`), every name
    refused and every candidate path that did not exist."""

    def __init__(self, mesh_path: Path, root: Path, allow: frozenset[Path] | None = None) -> None:
        self.parent = Path(os.path.abspath(mesh_path)).parent
        self.file_path = str(mesh_path)
        self.file_name = Path(mesh_path).name
        self.root = root.resolve()
        self.allow = allow
        self.opened: dict[Path, ScanFile] = {}
        self.refused: list[str] = []
        self.absent: list[Path] = []
        self.unkeyed: list[str] = []

    def get(self, name) -> bytes:
        name = str(name)
        refused = False
        for cand in dict.fromkeys((name.strip(), name.strip().lstrip("/"), os.path.split(name)[-1])):
            if not cand:
                continue
            probe = self.parent / cand
            try:
                path = probe.resolve()
                inside = path.is_relative_to(self.root)
                is_file = inside and path.is_file()
            except (OSError, ValueError):
                refused = True
                continue
            if not inside:
                refused = True
                continue
            if not is_file:
                self.absent.append(probe)
                continue
            if self.allow is not None and path not in self.allow:
                self.unkeyed.append(cand)
                continue
            st = _stat(probe)
            data = path.read_bytes()
            rel = os.path.relpath(os.path.normpath(probe), self.parent)
            self.opened[path] = ScanFile(
                Path(rel).as_posix(), path, probe, hashlib.sha256(data).hexdigest(), st
            )
            return data
        if refused:
            self.refused.append(name)
        raise FileNotFoundError(name)

    __getitem__ = get

    def keys(self):  # trimesh never lists a file resolver while loading; nothing to offer
        return iter(())

    def __contains__(self, key) -> bool:
        return False

    def write(self, name, data):
        raise OSError("scan resolvers are read-only")

    def namespaced(self, namespace):
        raise OSError("scan resolvers do not nest")


def _obj_refs(data: bytes, res: _Resolver) -> None:
    """The files trimesh's ``load_obj`` reads besides the OBJ: the first ``mtllib``
    anywhere in the text (the whole rest of its line), then whatever ``parse_mtl`` asks for
    (each ``map_Kd``'s whole rest of line). Same text clean-up as ``load_obj``."""
    from trimesh import util
    from trimesh.exchange.obj import parse_mtl

    text = util.decode_text(data)
    text = "\n{}\n".format(text.strip().replace("\r\n", "\n")).replace("\\\n", "")
    pos = text.find("mtllib")
    if pos < 0:
        return
    name = text[pos + 6 : text.find("\n", pos)].strip()
    try:
        parse_mtl(res[name], resolver=res)
    except Exception:  # trimesh loads the mesh without materials then
        pass


def _ply_refs(path: Path, res: _Resolver) -> None:
    """A PLY's ``comment TextureFile``, read by trimesh's own header parser."""
    from trimesh.exchange.ply import _parse_header

    try:
        with open(path, "rb") as fh:
            _, _, image_name = _parse_header(fh)
        if image_name is not None:
            res.get(image_name)
    except Exception:
        pass


def _gltf_refs(data: bytes, suffix: str, res: _Resolver) -> None:
    """External buffers and images of a glTF / GLB (URIs that are not base64 data)."""
    from trimesh import util

    try:
        if suffix == ".glb":
            length = int.from_bytes(data[12:16], "little")
            tree = json.loads(util.decode_text(data[20 : 20 + length]))
        else:
            try:
                tree = json.loads(util.decode_text(data))
            except ValueError:
                tree = json.loads(util.decode_text(res["model.gltf"]))
    except Exception:
        return
    uris = [b["uri"] for b in tree.get("buffers", []) if isinstance(b, dict) and "uri" in b]
    uris += [
        img["uri"]
        for img in tree.get("images", [])
        if isinstance(img, dict)
        and "uri" in img
        and "bufferView" not in img
        and img.get("mimeType", "") != "image/ktx2"
    ]
    for uri in uris:
        if isinstance(uri, str) and uri.find("base64,") < 0:
            try:
                res[uri]
            except Exception:
                pass


_INPUTS: dict[tuple[str, str, str], ScanInputs] = {}
_INPUTS_MAX = 8192


def scan_inputs(
    mesh_path: str | Path,
    texture_path: str | Path | None = None,
    allowed_root: str | Path | None = None,
    *,
    scan_id: str | None = None,
) -> ScanInputs:
    """Every file :func:`read_scan` reads for this mesh (module comment above), with their
    sha256; memoised while none of them changes. Never opens a file outside
    ``allowed_root`` (default: the mesh's folder). E101 when the mesh is missing."""
    mesh = Path(mesh_path)
    root = Path(allowed_root) if allowed_root is not None else mesh.parent
    tex = Path(texture_path) if texture_path is not None else None
    key = (os.path.abspath(mesh), os.path.abspath(tex) if tex else "", os.path.abspath(root))
    hit = _INPUTS.get(key)
    if hit is not None and hit.unchanged():
        return hit
    if not mesh.is_file():
        sid = scan_id or mesh.stem
        raise _err("E101", sid, mesh, "mesh file not found", "fix the manifest's mesh path")
    res = _Resolver(mesh, root)
    st = _stat(mesh)
    suffix = mesh.suffix.lower()
    if suffix in (".obj", ".gltf", ".glb"):
        data = mesh.read_bytes()
        mesh_sha = hashlib.sha256(data).hexdigest()
        if suffix == ".obj":
            _obj_refs(data, res)
        else:
            _gltf_refs(data, suffix, res)
        del data
    else:
        mesh_sha = file_sha256(mesh)
        if suffix == ".ply":
            _ply_refs(mesh, res)
    texture = ""
    refused = list(res.refused)
    if tex is not None:
        texture = Path(os.path.relpath(os.path.abspath(tex), res.parent)).as_posix()
        if not path_inside(tex, root):
            refused.append(str(tex))
        elif not tex.is_file():
            res.absent.append(tex)
        elif tex.resolve() not in res.opened:
            tst = _stat(tex)
            res.opened[tex.resolve()] = ScanFile(texture, tex.resolve(), tex, file_sha256(tex), tst)
    mesh_file = ScanFile(mesh.name, mesh.resolve(), mesh, mesh_sha, st)
    others = tuple(sorted((f for p, f in res.opened.items() if p != mesh_file.path), key=lambda f: f.name))
    inputs = ScanInputs(
        mesh_file, others, texture, root, tuple(dict.fromkeys(refused)), tuple(dict.fromkeys(res.absent))
    )
    if len(_INPUTS) >= _INPUTS_MAX:
        _INPUTS.clear()
    _INPUTS[key] = inputs
    return inputs


def scan_content_hash(
    mesh_path: Path,
    texture_path: Path | None = None,
    *,
    allowed_root: Path | None = None,
    expected_sha256: str = "",
    scan_id: str | None = None,
) -> str:
    """The raw scan's key: sha256 over the mesh and every file its load reads, each by name
    (relative to the mesh's folder) and content, plus the manifest texture's name
    (:meth:`ScanInputs.digest`).

    ``expected_sha256`` (the manifest's ``sha256`` column) is checked against the mesh's
    digest from the same pass: E113 when they differ.
    """
    inputs = scan_inputs(mesh_path, texture_path, allowed_root, scan_id=scan_id)
    want = (expected_sha256 or "").strip().lower()
    if want and want != inputs.mesh.sha256:
        sid = scan_id or Path(mesh_path).stem
        raise InputError(
            "E113",
            f"scan {sid!r}: mesh {mesh_path} has sha256 {inputs.mesh.sha256}, the manifest pins {want}",
            "the file changed since the manifest was made: restore it, or, if the change is "
            "intended, rebuild the manifest (headprep manifest ...) or clear the row's sha256",
        )
    return inputs.digest()
