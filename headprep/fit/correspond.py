"""Scan samples and scan <-> FLAME correspondences with the gates that keep out what FLAME
does not model (hair, shoulders, mouth interior, eyes, the neck cut).

Everything here works in the FLAME frame (metres) after the similarity alignment moved the
scan there. Closest points on the FLAME triangles come from libigl's AABB query
(``igl.point_mesh_squared_distance``): exact point-to-triangle distances, so inside a
triangle, on an edge or at a vertex, with the face id and the barycentric coordinates of
the closest point. The solver keeps (face, barycentrics, normal) fixed between updates and
differentiates through the barycentric point of the current face.
"""

from __future__ import annotations

from dataclasses import dataclass

import igl
import numpy as np
from scipy.spatial import cKDTree

from headprep.geometry.closest import Closest, in_morton_order
from headprep.geometry.mesh_sampling import vertex_normals


@dataclass(frozen=True)
class FlameRegions:
    """Per-face and per-vertex region tables of a FLAME model, built once per model.

    Attributes:
        faces: (F, 3) int64 triangles.
        excluded: (F,) bool, faces whose scan correspondences are dropped (eyeballs, the neck
            boundary, the scalp under hair, the inner-lip ring around the mouth hole).
        lips: (F,) bool, faces of the ``lips`` region (a stricter normal test).
        face: (F,) bool, faces of the ``face`` region (reported errors, up-weighting).
        neck_ring: vertex ids that define the neck boundary plane (empty when unknown).
        m2s_vertices: vertex ids used by the model-to-scan term (``face`` region minus the
            excluded faces' vertices).
    """

    faces: np.ndarray
    excluded: np.ndarray
    lips: np.ndarray
    face: np.ndarray
    neck_ring: np.ndarray
    m2s_vertices: np.ndarray


def _faces_touching(faces: np.ndarray, vertex_ids: np.ndarray, n_vertices: int) -> np.ndarray:
    flag = np.zeros(n_vertices, dtype=bool)
    flag[np.asarray(vertex_ids, dtype=np.int64)] = True
    return flag[faces].any(axis=1)


def open_boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Vertex loops of the mesh's open boundaries (FLAME: the mouth hole and the neck cut)."""
    return [np.asarray(loop, dtype=np.int64) for loop in igl.boundary_loop_all(np.ascontiguousarray(faces))]


def build_regions(flame, exclude_regions: tuple[str, ...], exclude_open_boundary: bool) -> FlameRegions:
    """Region tables for gating.

    Args:
        flame: the FlameModel (its ``masks``; missing names are skipped).
        exclude_regions: mask names whose faces take no scan correspondence.
        exclude_open_boundary: also drop faces touching an open boundary loop other than the
            neck cut (the mouth hole's inner-lip ring: scan teeth and mouth interior snap there).
    """
    faces = np.asarray(flame.faces, dtype=np.int64)
    V = flame.n_vertices
    excluded = _faces_touching(faces, flame.region_vertices(*exclude_regions), V)
    loops = open_boundary_loops(faces)
    neck = np.asarray(flame.masks.get("boundary", np.zeros(0, dtype=np.int64)), dtype=np.int64)
    if len(neck) == 0 and loops:
        # Without a 'boundary' mask the neck cut is the lowest loop (FLAME frame, +y up).
        neck = min(loops, key=lambda lp: float(flame.v_template[lp, 1].mean()))
    if exclude_open_boundary:
        neck_set = set(neck.tolist())
        for loop in loops:
            if len(neck_set.intersection(loop.tolist())) < len(loop) // 2:
                excluded |= _faces_touching(faces, loop, V)
    lips = _faces_touching(faces, flame.region_vertices("lips"), V)
    face_ids = flame.region_vertices("face")
    face = _faces_touching(faces, face_ids, V) if len(face_ids) else np.ones(len(faces), dtype=bool)
    bad_vertices = np.unique(faces[excluded])
    m2s = np.setdiff1d(face_ids if len(face_ids) else np.arange(V), bad_vertices)
    return FlameRegions(faces, excluded, lips, face, neck, m2s)


@dataclass(frozen=True)
class ScanCloud:
    """Area-uniform samples of the (cropped) scan surface, in the FLAME frame.

    Attributes:
        points: (n, 3) metres, FLAME frame.
        normals: (n, 3) unit normals interpolated from the scan's vertex normals.
        tree: KD-tree over ``points`` (model-to-scan look-ups).
    """

    points: np.ndarray
    normals: np.ndarray
    tree: cKDTree


def sample_scan(
    vertices: np.ndarray,
    faces: np.ndarray,
    T: np.ndarray,
    center: np.ndarray,
    radius: float,
    plane: tuple[np.ndarray, np.ndarray] | None,
    plane_margin: float,
    n: int,
    rng: np.random.Generator,
) -> ScanCloud:
    """Sample ``n`` points on the scan, uniformly by area, inside the crop.

    Args:
        vertices: (N, 3) scan vertices, scan frame.
        faces: (F, 3) scan triangles.
        T: 4x4 similarity scan frame -> FLAME frame.
        center: (3,) crop-sphere centre, FLAME frame.
        radius: crop-sphere radius, metres.
        plane: (origin, unit normal toward the head) of the neck boundary plane or None;
            faces with a vertex further than ``plane_margin`` below it are not sampled
            (shoulders), nor faces with a vertex outside the crop sphere.
        plane_margin: metres.
        n: number of samples.
        rng: sampler.
    """
    v = vertices @ T[:3, :3].T + T[:3, 3]
    inside = np.linalg.norm(v - center, axis=1) <= radius
    if plane is not None:
        inside &= (v - plane[0]) @ plane[1] >= -plane_margin
    faces = np.asarray(faces, dtype=np.int64)
    faces = faces[inside[faces].all(axis=1)]  # crop first: big scans are mostly hair and shoulders
    if len(faces) == 0:
        return ScanCloud(np.zeros((0, 3)), np.zeros((0, 3)), cKDTree(np.zeros((1, 3))))
    vn = vertex_normals(v, faces)
    tri = v[faces]  # (F, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    area = np.where(np.isfinite(area), area, 0.0)
    total = area.sum()
    if not total > 0:
        return ScanCloud(np.zeros((0, 3)), np.zeros((0, 3)), cKDTree(np.zeros((1, 3))))
    fid = rng.choice(len(faces), size=n, p=area / total)
    r1, r2 = rng.random(n), rng.random(n)
    sq = np.sqrt(r1)
    bary = np.stack([1 - sq, sq * (1 - r2), sq * r2], axis=1)
    pts = np.einsum("nk,nkd->nd", bary, tri[fid])
    nrm = np.einsum("nk,nkd->nd", bary, vn[faces[fid]])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    return ScanCloud(pts, nrm, cKDTree(pts))


def triangle_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(F, 3) unit face normals (right-hand rule)."""
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)


def closest_on_mesh(points: np.ndarray, V: np.ndarray, F: np.ndarray) -> Closest:
    """Exact closest points of ``points`` on the mesh (V, F) (libigl AABB tree).

    The queries go to the tree in Morton order (:func:`~headprep.geometry.closest.in_morton_order`:
    a fit's 12,000 scan samples against FLAME, 51 -> 38 ms a call on one core) and come back
    in input order; each query is answered on its own, so the result is the same bit for bit.
    """
    V, F = np.ascontiguousarray(V), np.ascontiguousarray(F)
    sq, fid, C = in_morton_order(
        lambda q: igl.point_mesh_squared_distance(q, V, F), np.ascontiguousarray(points, dtype=np.float64)
    )
    tri = V[F[fid]]
    bary = igl.barycentric_coordinates(
        np.ascontiguousarray(C),
        np.ascontiguousarray(tri[:, 0]),
        np.ascontiguousarray(tri[:, 1]),
        np.ascontiguousarray(tri[:, 2]),
    )
    # The closest point lies on the triangle: clean rounding so the weights are convex.
    bary = np.clip(np.nan_to_num(bary, nan=1.0 / 3.0), 0.0, 1.0)
    bary /= np.maximum(bary.sum(axis=1, keepdims=True), 1e-20)
    return Closest(face_id=fid, bary=bary, dist=np.sqrt(np.maximum(sq, 0.0)), points=C)


def neck_plane(
    V: np.ndarray, ring: np.ndarray, head_point: np.ndarray
) -> tuple[np.ndarray, np.ndarray] | None:
    """Least-squares plane through the neck boundary ring, normal pointing toward the head."""
    if len(ring) < 3:
        return None
    pts = V[ring]
    origin = pts.mean(axis=0)
    normal = np.linalg.svd(pts - origin)[2][2]
    if (head_point - origin) @ normal < 0:
        normal = -normal
    return origin, normal


@dataclass(frozen=True)
class S2MGate:
    """Gate parameters for scan-to-model pairs (metres, degrees)."""

    distance: float
    max_normal_deg: float
    lips_normal_deg: float
    center: np.ndarray
    radius: float
    plane_margin: float


def gate_s2m(
    cloud: ScanCloud,
    closest: Closest,
    face_normals: np.ndarray,
    regions: FlameRegions,
    plane: tuple[np.ndarray, np.ndarray] | None,
    gate: S2MGate,
) -> np.ndarray:
    """(n,) bool: which scan samples keep their closest-point pair.

    A pair is dropped when the distance exceeds the gate, the scan and FLAME normals differ
    by more than the normal gate (stricter on the lips: the mouth interior), the closest
    FLAME face is excluded (eyeballs, neck boundary, scalp, inner lips), the sample lies
    outside the crop sphere, or below the neck boundary plane (shoulders).
    """
    fn = face_normals[closest.face_id]
    cos = np.einsum("nd,nd->n", fn, cloud.normals)
    cos_lim = np.where(
        regions.lips[closest.face_id],
        np.cos(np.radians(gate.lips_normal_deg)),
        np.cos(np.radians(gate.max_normal_deg)),
    )
    keep = closest.dist <= gate.distance
    keep &= cos >= cos_lim
    keep &= ~regions.excluded[closest.face_id]
    keep &= np.linalg.norm(cloud.points - gate.center, axis=1) <= gate.radius
    if plane is not None:
        keep &= (cloud.points - plane[0]) @ plane[1] >= gate.plane_margin
    return keep


@dataclass(frozen=True)
class M2SPairs:
    """Model-to-scan pairs: FLAME vertex ids, their scan targets and the target normals."""

    vertex: np.ndarray
    target: np.ndarray
    normal: np.ndarray


def pairs_m2s(
    cloud: ScanCloud, V: np.ndarray, Vn: np.ndarray, ids: np.ndarray, distance: float, max_normal_deg: float
) -> M2SPairs:
    """Nearest scan sample of each FLAME face-region vertex, kept only where the scan covers
    it: within ``distance`` and with compatible normals (holes and missing parts fail)."""
    if len(cloud.points) == 0 or len(ids) == 0:
        z = np.zeros((0, 3))
        return M2SPairs(np.zeros(0, dtype=np.int64), z, z)
    d, j = cloud.tree.query(V[ids], k=1, distance_upper_bound=distance)
    ok = np.isfinite(d)
    jj = np.where(ok, j, 0)
    cos = np.einsum("nd,nd->n", Vn[ids], cloud.normals[jj])
    ok &= cos >= np.cos(np.radians(max_normal_deg))
    return M2SPairs(ids[ok], cloud.points[jj[ok]], cloud.normals[jj[ok]])
