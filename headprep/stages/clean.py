"""Stage ``clean``: repair a raw scan with pymeshlab before anything looks at it.

Steps, in order, on the welded mesh (one vertex per position; UV seams live on as
per-wedge texture coordinates, so a seam is neither a hole nor a component border):

1. merge duplicate vertices (``meshing_remove_duplicate_vertices``); counted are true
   duplicates only (same position, uv and colour), not the two sides of a UV seam;
   drop unreferenced vertices (``meshing_remove_unreferenced_vertices``), zero-area faces
   (``meshing_remove_null_faces``) and duplicate faces (``meshing_remove_duplicate_faces``);
2. repair non-manifold edges by removing the fewest faces (``meshing_repair_non_manifold_edges``)
   and non-manifold vertices by splitting them (``meshing_repair_non_manifold_vertices``);
3. drop connected components whose area is below ``min_component_ratio`` of the largest
   one's (floating debris). The rest is grouped into separate parts (components whose
   bounding boxes touch, directly or through others: head, hair shell, eyeballs and
   shoulders are one part). A second part with at least ``second_head_ratio`` of the
   largest part's area is E641 (two heads in one file), naming both;
4. close holes whose rim is at most ``max_hole_m`` long (``meshing_close_holes`` on the
   rims selected); metres in the manifest's unit where that puts the scan's bounding-box
   diagonal between 0.17 and 1.74 m, else (``unit = auto``, or a wrong declared unit) in the
   unit that does (:func:`size_unit`); fills get the texture coordinates their rim
   vertices have;
5. above ``face_budget`` faces, a working copy decimated to it (quadric edge collapse,
   ``meshing_decimation_quadric_edge_collapse_with_texture`` where there are UVs).

Which stage sees which mesh (:func:`scan_for`, routed by the runner from each stage's
``StageSpec.scan``): render, landmarks and fit-flame (its closest points) the working copy;
sample (occupancy labels, surface points and colours) and skin-targets the full-resolution
cleaned scan. A scan that step 1-4 leave as it is (every count 0) is not stored again:
downstream stages get the raw scan, byte for byte what they got before this stage existed.
The texture image is never copied (the raw scan's is used).

Files: ``output.json`` (counts, components, the summary line), the cleaned mesh only when
it changed: ``mesh_from_raw.npz`` where it is an edit of the raw scan (every vertex a raw
vertex, faces mostly raw faces: :mod:`headprep.stages.clean_rawdiff`, 37 kB for a 1M-face
scan, decoded bit-identical), else ``mesh.npz`` (vertices float64, scan frame and
units, faces int32, uv float64, vertex colours float64 in [0, 1]); and ``working.npz``
(only above the budget, the same layout as ``mesh.npz``).

Error codes:
    E641 two separate parts of similar size: two heads in one file (both named).
    E642 nothing left after cleaning (every face removed).
    E643 a pymeshlab filter failed.
    E644 pymeshlab is not installed.
    E645 a cached mesh_from_raw made for other raw arrays (a stale entry).
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from pydantic import Field

from headprep.config_base import StageConfig
from headprep.errors import ContractError, StageError
from headprep.geometry import mesh_repair as mr
from headprep.scan.load import Scan
from headprep.scan.units import UNIT_TO_M
from headprep.stages import clean_meshlab as pm
from headprep.stages.clean_meshlab import Mesh
from headprep.stages.clean_rawdiff import RawDiff, encode
from headprep.stages.output_io import MeshFile, StageOutput

LOG = logging.getLogger("headprep")
STAGE_VERSION = 2  # 2: vertices in the order of their raw source; the mesh stored as an edit of the raw scan
COUNTS = (
    "duplicate_vertices",
    "unreferenced_vertices",
    "zero_area_faces",
    "duplicate_faces",
    "non_manifold_faces",
    "non_manifold_vertices",
    "components_removed",
    "component_faces_removed",
    "holes_closed",
    "hole_faces_added",
)
# Hole sizes need metres before the landmarks stage has found the unit. The bounding-box
# diagonal of a head scan lies in one decade, DIAGONAL_M * 10^(+-1/2) = 0.17-1.74 m (a bare
# head 0.25 m, head and shoulders 0.5-0.7 m, a whole body 1.7 m): the declared unit is used
# when it puts the scan in that decade, else the unit that does (so a mm scan declared m is
# cleaned as the same file declared mm; an arbitrary scale gets the nearest unit).
DIAGONAL_M = 0.55


class Config(StageConfig):
    """clean settings."""

    enabled: bool = Field(True, description="false: every stage gets the raw scan (nothing stored)")
    repair_non_manifold: bool = Field(True, description="repair non-manifold edges and vertices")
    min_component_ratio: float = Field(
        0.002,
        ge=0.0,
        lt=1.0,
        description="drop connected components with less than this fraction of the largest one's "
        "area (floating debris; the demo's eyeballs are 0.007)",
    )
    second_head_ratio: float = Field(
        0.5,
        gt=0.0,
        le=1.0,
        description="E641 when a separate second part has at least this fraction of the largest "
        "part's area (two heads in one file)",
    )
    max_hole_m: float = Field(
        0.1,
        ge=0.0,
        le=10.0,
        description="close holes whose rim is at most this long (m; 0.1 = a round hole 3.2 cm "
        "across; a mouth left open is longer)",
    )
    face_budget: int = Field(
        2_000_000,
        ge=1_000,
        le=100_000_000,
        description="above it, render / landmarks / the fit use a copy decimated to this many "
        "faces; sample uses the full-resolution cleaned scan. The collapse costs more CPU than "
        "it saves below ~2M faces (a 1M-face scan: 33.6 s a scan with a 300k copy, 21.3 s "
        "without; benchmarks/RESULTS.md), so the default only decimates the largest scans",
    )


# the counts the summary line names one by one (then components and holes)
QA_LABELS = (
    ("duplicate_vertices", "duplicate vertices merged"),
    ("unreferenced_vertices", "unreferenced vertices dropped"),
    ("zero_area_faces", "zero-area faces dropped"),
    ("duplicate_faces", "duplicate faces dropped"),
    ("non_manifold_faces", "non-manifold faces removed"),
    ("non_manifold_vertices", "non-manifold vertices split"),
)


@dataclass(frozen=True)
class Output(StageOutput):
    """What ``clean`` did to one scan, and the meshes it made."""

    STAGE: ClassVar[str] = "clean"
    VERSION: ClassVar[int] = 2
    READS: ClassVar[tuple[int, ...]] = (1,)  # 1: no mesh_from_raw (the same files otherwise)
    SIDECARS: ClassVar[dict] = {
        "mesh": MeshFile(Mesh),
        "mesh_from_raw": MeshFile(RawDiff),
        "working": MeshFile(Mesh),
    }

    scan_id: str
    changed: bool  # the full-resolution mesh differs from the raw scan (mesh or mesh_from_raw stored)
    counts: dict  # COUNTS -> int
    n_vertices_in: int  # of the raw scan
    n_faces_in: int
    n_faces: int  # of the cleaned full-resolution mesh
    n_faces_working: int  # of the working copy (= n_faces below the budget)
    components: tuple = ()  # kept components (largest first, at most 10): Component.describe()
    size_unit: str = ""  # unit max_hole_m was converted with, and where it came from
    size_unit_source: str = ""
    mesh: Mesh | None = None  # the cleaned mesh when changed and not an edit of the raw scan
    mesh_from_raw: RawDiff | None = None  # the cleaned mesh as an edit of the raw scan (full_mesh)
    working: Mesh | None = None  # the decimated working copy above the budget
    warnings: tuple[str, ...] = ()

    def check(self) -> None:
        if set(self.counts) != set(COUNTS) or any(int(v) < 0 for v in self.counts.values()):
            raise ContractError(f"clean.Output.counts of scan {self.scan_id!r}: expected {COUNTS}")
        stored = (self.mesh is not None) + (self.mesh_from_raw is not None)
        if stored > 1 or self.changed != (stored == 1):
            raise ContractError(
                f"clean.Output of scan {self.scan_id!r}: one of mesh / mesh_from_raw stored iff changed"
            )

    @property
    def qa_line(self) -> str:
        """One line of what changed, for the run summary and ``headprep status``."""
        c = self.counts
        parts = [f"{c[k]} {label}" for k, label in QA_LABELS if c[k]]
        if c["components_removed"]:
            parts.append(
                f"{c['components_removed']} components dropped ({c['component_faces_removed']} faces)"
            )
        if c["holes_closed"]:
            parts.append(f"{c['holes_closed']} holes closed (+{c['hole_faces_added']} faces)")
        text = "; ".join(parts) if parts else "unchanged"
        text += f"; {self.n_faces_in:,} -> {self.n_faces:,} faces"
        if self.working is not None:
            text += f", working copy {self.n_faces_working:,}"
        return text

    def encode(self, arrays: dict, meta: dict) -> None:
        """output.json also says which meshes are stored and the summary line."""
        meta.update(
            mesh=self.mesh is not None,
            mesh_from_raw=self.mesh_from_raw is not None,
            working=self.working is not None,
            qa_line=self.qa_line,
        )


_UNSET = object()


def full_mesh(out: Output, raw: Scan) -> Mesh | None:
    """The cleaned full-resolution mesh of ``raw`` (None: clean left the scan as it is)."""
    if out.mesh is not None:
        return out.mesh
    return out.mesh_from_raw.decode(raw) if out.mesh_from_raw is not None else None


def scan_for(raw: Scan, out: Output | None, kind: str, full=_UNSET) -> Scan:
    """The scan a stage sees: ``kind`` "working" (render, landmarks, fit-flame), "full"
    (sample, skin-targets) or "raw" (this stage); the raw scan where clean left it as it is.
    ``full``: :func:`full_mesh` of (out, raw), where the caller has it already."""
    if out is None or kind == "raw":
        return raw
    if kind == "working" and out.working is not None:
        mesh = out.working
    else:
        mesh = full_mesh(out, raw) if full is _UNSET else full
    if mesh is None:
        return raw
    return dataclasses.replace(
        raw,
        vertices=mesh.vertices,
        faces=mesh.faces,
        uv=mesh.uv if raw.uv is not None else None,
        vertex_colors=mesh.vertex_colors,
    )


def size_unit(scan: Scan) -> tuple[str, float, str]:
    """(unit, metres per unit, source) that ``max_hole_m`` is converted with (DIAGONAL_M)."""
    diag = max(scan.extent, 1e-300)
    off = lambda u: abs(np.log10(diag * UNIT_TO_M[u] / DIAGONAL_M))  # noqa: E731 (decades)
    if scan.unit in UNIT_TO_M and off(scan.unit) <= 0.5:
        return scan.unit, UNIT_TO_M[scan.unit], "declared"
    unit = min(UNIT_TO_M, key=off)
    why = (
        "auto"
        if scan.unit not in UNIT_TO_M
        else f"{scan.unit} declared, {diag * UNIT_TO_M[scan.unit]:.3g} m across"
    )
    return unit, UNIT_TO_M[unit], f"guessed from the bounding box ({why})"


def run(
    cfg: Config, inputs: dict[str, object], scan: Scan, *, rng: np.random.Generator, flame=None
) -> Output:
    """Clean one scan (deterministic: ``rng`` is unused). See the module docstring."""
    counts = dict.fromkeys(COUNTS, 0)
    base = dict(scan_id=scan.scan_id, n_vertices_in=len(scan.vertices), n_faces_in=len(scan.faces))
    if not cfg.enabled:
        n = len(scan.faces)
        return Output(changed=False, counts=counts, n_faces=n, n_faces_working=n, **base)
    counts["unreferenced_vertices"], counts["duplicate_vertices"] = _vertex_counts(scan)
    m, step_counts = pm.repair(scan, cfg.repair_non_manifold)
    counts.update(step_counts)
    m, comps = _drop_debris(m, cfg, scan, counts)
    unit, m_per_unit, unit_source = size_unit(scan)
    m = pm.close_holes(m, cfg.max_hole_m / m_per_unit, scan.scan_id, counts)
    changed = any(counts.values())
    full = m.to_scan_mesh(scan) if changed else None
    # stored as an edit of the raw scan where it is one (bit-identical when decoded)
    diff = encode(full, scan, np.rint(m.fid).astype(np.int64) - 1) if changed else None
    n_faces = len(m.faces)
    working = pm.decimate(m, cfg.face_budget, scan) if n_faces > cfg.face_budget else None
    LOG.debug("clean %s: %s", scan.scan_id, counts)
    return Output(
        changed=changed,
        counts=counts,
        n_faces=n_faces,
        n_faces_working=len(working.faces) if working is not None else n_faces,
        components=tuple(c.describe() for c in sorted(comps, key=lambda c: -c.area)[:10]),
        size_unit=unit,
        size_unit_source=unit_source,
        mesh=full if diff is None else None,
        mesh_from_raw=diff,
        working=working,
        warnings=tuple(scan.warnings),
        **base,
    )


def _vertex_counts(scan: Scan) -> tuple[int, int]:
    """(unreferenced vertices, true duplicates among the referenced ones: same position,
    uv and colour; the copies of a UV seam differ in uv and do not count)."""
    used = np.zeros(len(scan.vertices), dtype=bool)
    used[np.asarray(scan.faces).reshape(-1)] = True
    cols = [scan.vertices] + [a for a in (scan.uv, scan.vertex_colors) if a is not None]
    rows = np.concatenate([np.asarray(a, dtype=np.float64) for a in cols], axis=1)[used]
    return int((~used).sum()), int(len(rows) - len(mr.unique_rows(rows)[0]))


def _drop_debris(m, cfg: Config, scan: Scan, counts: dict):
    """Step 3 (module docstring): the mesh without debris, and its kept components."""
    comps, label = mr.components(m.vertices, m.faces)
    if not comps:
        raise StageError(
            "E642",
            f"scan {scan.scan_id!r} ({scan.source}): no face left after cleaning "
            f"(zero-area, duplicate or non-manifold faces only)",
            "check the file in a mesh viewer; set clean.enabled=false to use it as it is",
        )
    big = max(c.area for c in comps)
    drop = np.array([c.area < cfg.min_component_ratio * big for c in comps])
    kept = [c for c, d in zip(comps, drop, strict=True) if not d]
    _one_head(kept, m.vertices, cfg, scan)
    if drop.any():
        keep_face = ~drop[label]
        counts["components_removed"] = int(drop.sum())
        counts["component_faces_removed"] = int((~keep_face).sum())
        m = m.subset(keep_face)
    return m, kept


def _one_head(kept: list, vertices: np.ndarray, cfg: Config, scan: Scan) -> None:
    """E641 when two separate parts are both large (two heads in one file)."""
    if len(kept) < 2:
        return
    largest = sorted(kept, key=lambda c: -c.area)[:2000]  # the overlap test is quadratic
    diag = float(np.linalg.norm(vertices.max(0) - vertices.min(0)))
    parts = mr.separate_parts(largest, pad=0.01 * diag)
    if len(parts) < 2:
        return
    areas = np.array([sum(largest[i].area for i in p) for p in parts])
    first, second = np.argsort(-areas, kind="stable")[:2]
    if areas[second] < cfg.second_head_ratio * areas[first]:
        return

    def text(part: list[int]) -> str:
        c = max((largest[i] for i in part), key=lambda c: c.area)
        d = c.describe()
        more = f" with {len(part) - 1} more touching" if len(part) > 1 else ""
        return (
            f"component {d['component']} ({d['faces']:,} faces, centre {tuple(d['centre'])}, "
            f"size {tuple(d['size'])}){more}"
        )

    raise StageError(
        "E641",
        f"scan {scan.scan_id!r} ({scan.source}): two heads in one file? two separate parts of "
        f"similar size: {text(parts[first])} and {text(parts[second])} (area ratio "
        f"{areas[second] / areas[first]:.2f} >= clean.second_head_ratio {cfg.second_head_ratio:g})",
        "split the file into one head per file (one manifest row each); if both parts belong to "
        f"this scan, raise clean.second_head_ratio above {areas[second] / areas[first]:.2f}",
    )
