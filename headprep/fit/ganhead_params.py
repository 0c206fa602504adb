"""GANHead's per-scan FLAME parameter file (``<scan_id>_flame.pkl``) from a fit.

GANHead (reference/ganhead.md 2.2) reads ``scale`` (1,), ``transl`` (1, 3), ``pose`` (15,)
and ``betas`` (150,) = 100 identity + 50 expression, and relies on

    scan'' ~ scale * FLAME_m(pose, betas) + transl

where FLAME_m is metric FLAME with no template shift and zero FLAME translation, and
**scan''** is the GANHead frame used here: the scan frame converted to metres
(``scan.unit_to_m``), then y and z negated, then z-centred by subtracting the midpoint of
its z-range, ``(z_max + z_min) / 2`` over the scan's vertices after the negation. This is
what GANHead's ``preprocess.py`` does to FaceVerse OBJs (y/z flip, z-centring) with the
unit made explicit.

Derivation from the fit's ``FLAME(params) = T_scan_to_flame . p`` (``T = [s R | b]``): with
``D = diag(1, -1, -1)``, ``Q = D R^T`` (a rotation), ``u = unit_to_m`` and ``zc`` the
midpoint above, scan'' = (u / s) Q (FLAME_m(params) + transl - b) - zc e_z. A rotation Q
applied after LBS equals a change of global_orient to ``log(Q R0)`` about the root joint
J0: Q FLAME_m(R0) = FLAME_m(Q R0) - J0 + Q J0. Hence ``scale = u / s``, ``pose[0:3] =
log(Q R0)`` and ``transl = scale (Q J0 - J0 + Q (transl_fit - b)) - zc e_z``.

Units: the reference's ``preprocess.py`` converts no unit, it reads the OBJ's raw numbers,
so in the authors' own pkls scan'' is in the OBJ's units and ``scale`` absorbs them. The
metres used here equal that reading for scans in metres, which is what ``headprep export
ganhead`` writes (its ``<id>.obj`` copy). :mod:`headprep.export.import_fits` reads pkls the
reference's way (raw numbers).

Reading a pkl (:func:`load_ganhead_pkl`) goes through the project's restricted unpickler
(:mod:`headprep.flame.safe_pickle`); a refused or unreadable file is E632.

The other direction, a pkl -> a :class:`~headprep.fit.result.FitResult` (:func:`fit_from_ganhead`, for
``headprep import ganhead-fits``: :mod:`headprep.export.import_fits` says how the result is keyed
and found), reads the relation the reference's way, on the raw numbers of the mesh the pkl
describes: ``T_scan_to_flame = [D / scale | -(zc e_z + transl) / scale]`` with ``D = diag(1,
-1, -1)``, then composed with the similarity that ties that mesh to the manifest's scan
when it is a copy. Codes: E633 malformed values (:func:`check_params`), E634 the FLAME head
is not on the scan, E635 the described mesh is not the scan up to a similarity.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from headprep.errors import HeadprepError, StageError
from headprep.fit.result import FitErrors, FitResult
from headprep.flame.model import POSE_NAMES, FlameModel, FlameParams

FLIP_YZ = np.diag([1.0, -1.0, -1.0])


def ganhead_frame_offset(scan) -> float:
    """``zc``: midpoint of the z-range of the scan in metres after negating y and z."""
    z = -np.asarray(scan.vertices[:, 2], dtype=np.float64) * scan.unit_to_m
    return float((z.max() + z.min()) / 2.0)


def scan_to_ganhead(scan, points: np.ndarray) -> np.ndarray:
    """Scan-frame points (scan units) -> GANHead frame scan'' (metres)."""
    out = (np.asarray(points, dtype=np.float64) * scan.unit_to_m) @ FLIP_YZ.T
    out[:, 2] -= ganhead_frame_offset(scan)
    return out


def ganhead_to_scan(scan, points: np.ndarray) -> np.ndarray:
    """GANHead frame scan'' (metres) -> scan-frame points (scan units)."""
    p = np.array(points, dtype=np.float64)
    p[:, 2] += ganhead_frame_offset(scan)
    return (p @ FLIP_YZ.T) / scan.unit_to_m


def _root_joint(flame: FlameModel, betas: np.ndarray, expression: np.ndarray) -> np.ndarray:
    layer = flame.layer(n_shape=len(betas), n_expr=len(expression))
    t = lambda a: torch.as_tensor(np.array(a, dtype=np.float64))[None]  # noqa: E731
    return layer.rest_joints(t(betas), t(expression))[0, 0].numpy()


def to_ganhead(output, flame: FlameModel, scan) -> dict[str, np.ndarray]:
    """GANHead's parameter dict for a fit-flame Output of ``scan``.

    Returns:
        ``scale`` (1,), ``transl`` (1, 3), ``pose`` (15,), ``betas`` (150,), all float64,
        obeying ``scan'' ~ scale * FLAME_m(pose, betas) + transl`` (module docstring).
    """
    T = np.asarray(output.T_scan_to_flame, dtype=np.float64)
    s = float(np.cbrt(np.linalg.det(T[:3, :3])))
    R = T[:3, :3] / s
    b = T[:3, 3]
    Q = FLIP_YZ @ R.T
    scale = scan.unit_to_m / s
    # np.array copies: loaded artifacts are read-only, which scipy's Rotation refuses
    R0 = Rotation.from_rotvec(np.array(output.global_orient, dtype=np.float64)).as_matrix()
    pose0 = Rotation.from_matrix(Q @ R0).as_rotvec()
    J0 = _root_joint(flame, np.array(output.betas), np.array(output.expression))
    transl = scale * (Q @ J0 - J0 + Q @ (np.asarray(output.transl, dtype=np.float64) - b))
    transl[2] -= ganhead_frame_offset(scan)
    pose = np.concatenate([pose0, output.neck_pose, output.jaw_pose, output.leye_pose, output.reye_pose])
    return {
        "scale": np.array([scale], dtype=np.float64),
        "transl": transl[None].astype(np.float64),
        "pose": pose.astype(np.float64),
        "betas": np.concatenate([output.betas, output.expression]).astype(np.float64),
    }


def flame_params_of(d: dict, n_shape: int = 100) -> FlameParams:
    """The dict's ``pose`` / ``betas`` as named :class:`FlameParams` (batch 1, float64, zero
    FLAME translation): pose = global, neck, jaw, left eye, right eye (3 each); betas =
    ``n_shape`` identity, then expression."""
    betas = np.asarray(d["betas"], dtype=np.float64).reshape(-1)
    pose = np.asarray(d["pose"], dtype=np.float64).reshape(-1)
    t = lambda a: torch.as_tensor(np.array(a, dtype=np.float64))[None]  # noqa: E731
    return FlameParams(
        t(betas[:n_shape]),
        t(betas[n_shape:]),
        t(pose[0:3]),
        t(pose[3:6]),
        t(pose[6:9]),
        t(pose[9:12]),
        t(pose[12:15]),
        t(np.zeros(3)),
    )


def flame_vertices(d: dict, flame: FlameModel, n_shape: int = 100) -> np.ndarray:
    """``FLAME_m(pose, betas)``: metric FLAME of the dict, zero translation, (V, 3) metres."""
    params = flame_params_of(d, n_shape)
    layer = flame.layer(n_shape=n_shape, n_expr=params.expression.shape[1])
    with torch.no_grad():
        return layer(params)["vertices"][0].numpy()


def ganhead_vertices(d: dict, flame: FlameModel, n_shape: int = 100) -> np.ndarray:
    """Apply the relation: ``scale * FLAME_m(pose, betas) + transl`` (GANHead frame, metres)."""
    verts = flame_vertices(d, flame, n_shape)
    scale = float(np.asarray(d["scale"]).reshape(-1)[0])
    return scale * verts + np.asarray(d["transl"], dtype=np.float64).reshape(1, 3)


def from_ganhead(d: dict, flame: FlameModel, scan) -> np.ndarray:
    """The FLAME mesh a GANHead parameter dict describes, in ``scan``'s scan frame (scan units)."""
    return ganhead_to_scan(scan, ganhead_vertices(d, flame))


def save_ganhead_pkl(path: str | Path, d: dict[str, np.ndarray]) -> None:
    """Write the dict as GANHead's ``<scan_id>_flame.pkl`` (a plain pickle of numpy arrays,
    readable by ``pandas.read_pickle``)."""
    with open(path, "wb") as fh:
        pickle.dump({k: np.asarray(v) for k, v in d.items()}, fh, protocol=4)


class GanheadPklError(HeadprepError, pickle.UnpicklingError):
    """E632: a ``<scan_id>_flame.pkl`` that the restricted unpickler refuses or cannot parse.
    Also a :class:`pickle.UnpicklingError`, so callers that caught that before still do."""


def load_ganhead_pkl(path: str | Path) -> dict:
    """Read a ``<scan_id>_flame.pkl`` with the project's restricted unpickler
    (:mod:`headprep.flame.safe_pickle`: numpy arrays, plain containers and torch tensors
    rebuilt as numpy; any other global is refused before it can run: a pickle can run code).

    Returns:
        The file's dict, values as plain data (arrays stay arrays; shapes are not checked
        here: :func:`headprep.export.import_fits.check_params`).

    Raises:
        GanheadPklError: E632 naming the file (refused global, not a pickle, not a dict).
    """
    from headprep.errors import FlameFileError
    from headprep.flame.safe_pickle import restricted_loads, to_plain

    path = Path(path)
    hint = (
        "use the authors' released <id>_flame.pkl or 'headprep export ganhead' output; re-download "
        "or re-export the file, or drop the scan from the manifest"
    )
    try:
        obj = to_plain(restricted_loads(path.read_bytes(), str(path)), path.name)
    except FlameFileError as exc:
        raise GanheadPklError("E632", f"GANHead parameter file {exc.message}", hint) from exc
    except OSError as exc:
        raise GanheadPklError("E632", f"GANHead parameter file {path}: cannot read it ({exc})", hint) from exc
    if not isinstance(obj, dict):
        raise GanheadPklError(
            "E632", f"GANHead parameter file {path}: holds a {type(obj).__name__}, not a dict", hint
        )
    return obj


REFERENCE_REL_TOL = 1e-6  # beside mesh vs similarity of the manifest scan, relative to its size
MIN_FACE_COVERAGE = 0.1  # below this share of the FLAME face near the scan: E634
SHAPES = {"scale": (1,), "transl": (3,), "pose": (15,), "betas": (150,)}  # after flattening
_HINT_FILE = "re-export or re-download the file, or drop the scan from the manifest"


# ---------------------------------------------------------------------------- pkl -> fit (import)


def check_params(d: dict, pkl: Path) -> dict[str, np.ndarray]:
    """The pkl's four arrays, float64, shapes ``scale (1,)``, ``transl (3,)``, ``pose (15,)``,
    ``betas (150,)`` (any shape with that many values is accepted: (1, 1), (1, 3), ...); E633."""
    out = {}
    for k, shape in SHAPES.items():
        if k not in d:
            raise StageError(
                "E633",
                f"{pkl}: no {k!r} (keys: {', '.join(map(str, d)) or 'none'}); a GANHead pkl holds scale, "
                "transl, pose (15) and betas (100 identity + 50 expression)",
                _HINT_FILE,
            )
        try:
            a = np.asarray(d[k], dtype=np.float64).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise StageError("E633", f"{pkl}: {k!r} is not numeric ({exc})", _HINT_FILE) from exc
        if a.shape != shape:
            raise StageError("E633", f"{pkl}: {k!r} has {a.size} values, expected {shape[0]}", _HINT_FILE)
        if not np.isfinite(a).all():
            raise StageError("E633", f"{pkl}: {k!r} holds NaN or infinite values", _HINT_FILE)
        out[k] = a
    if out["scale"][0] <= 0:
        raise StageError("E633", f"{pkl}: scale {out['scale'][0]:g} is not positive", _HINT_FILE)
    return out


def pkl_to_flame(params: dict[str, np.ndarray], ref_vertices: np.ndarray) -> np.ndarray:
    """4x4 similarity from the described mesh's raw coordinates to the FLAME frame (metres):
    ``[D / scale | -(zc e_z + transl) / scale]`` (module docstring)."""
    z = -np.asarray(ref_vertices, dtype=np.float64)[:, 2]  # z after the y/z negation
    zc = 0.5 * (z.max() + z.min())
    T = np.eye(4)
    T[:3, :3] = FLIP_YZ / params["scale"][0]
    T[:3, 3] = -(np.array([0.0, 0.0, zc]) + params["transl"]) / params["scale"][0]
    return T


def reference_similarity(scan, ref, scan_id: str, ref_path: Path) -> tuple[np.ndarray, float]:
    """(4x4 ``S`` with ``ref ~ S scan`` vertex for vertex, max residual relative to the
    reference's size); E635 when the vertex lists do not correspond."""
    from headprep.fit.align import umeyama
    from headprep.geometry.frames import apply, similarity

    P = np.asarray(scan.vertices, dtype=np.float64)
    C = np.asarray(ref.vertices, dtype=np.float64)
    hint = "the pkl must sit next to this scan's exported <id>.obj; or set fit_import.scan_frame = 'manifest'"
    if P.shape != C.shape:
        raise StageError(
            "E635",
            f"scan {scan_id!r}: {ref_path} has {len(C)} vertices, the manifest's scan {len(P)}",
            hint,
        )
    s, R, t = umeyama(P, C)
    S = similarity(s, R, t)
    size = float(np.ptp(C, axis=0).max()) or 1.0
    rel = float(np.abs(apply(S, P) - C).max()) / size
    if not rel <= REFERENCE_REL_TOL:
        raise StageError(
            "E635",
            f"scan {scan_id!r}: {ref_path} is not the manifest's scan up to a similarity (max residual "
            f"{rel:.2e} of its size, tolerance {REFERENCE_REL_TOL:g})",
            hint,
        )
    return S, rel


def face_qa(cfg_fit, scan, T: np.ndarray, verts: np.ndarray, faces: np.ndarray, flame, rng):
    """(s2m median mm, s2m p90 mm, face coverage) of a fit, measured like fit-flame reports
    them: area-uniform scan samples in the FLAME frame, those whose nearest FLAME vertex is in
    the ``face`` region (all vertices without masks) within ``report_gate_mm``; coverage =
    share of face vertices with scan surface (exact closest point, not a sample) within the
    last ``gate_mm``."""
    from scipy.spatial import cKDTree

    from headprep.geometry.closest import closest_points
    from headprep.geometry.frames import apply
    from headprep.geometry.mesh_sampling import bary_points, sample_area

    V = apply(T, np.asarray(scan.vertices, dtype=np.float64))
    F = np.asarray(scan.faces, dtype=np.int64)
    fid, bary = sample_area(V, F, cfg_fit.n_samples, rng)
    pts = bary_points(V, F, fid, bary)
    face_v = flame.region_vertices("face")
    if len(face_v) == 0:
        face_v = np.arange(len(verts))
    in_face = np.zeros(len(verts), dtype=bool)
    in_face[face_v] = True
    _, nearest_v = cKDTree(verts).query(pts)
    d_mm = closest_points(pts, verts, faces).dist * 1000.0
    kept = in_face[nearest_v] & (d_mm < cfg_fit.report_gate_mm)
    med = float(np.median(d_mm[kept])) if kept.any() else float("nan")
    p90 = float(np.percentile(d_mm[kept], 90)) if kept.any() else float("nan")
    d_face = closest_points(verts[face_v], V, F).dist * 1000.0
    coverage = float(np.mean(d_face < cfg_fit.gate_mm[-1]))
    return med, p90, coverage


def quality_flags(cfg_fit, params: dict[str, np.ndarray], med: float, p90: float, coverage: float):
    """fit-flame's quality flags (same names and bounds) for an imported fit."""
    pose = params["pose"].reshape(5, 3)
    checks = [
        (not med <= cfg_fit.max_s2m_median_mm, "s2m_median_high"),
        (not p90 <= cfg_fit.max_s2m_p90_mm, "s2m_p90_high"),
        (np.abs(params["betas"][:100]).max() > cfg_fit.max_abs_beta, "betas_extreme"),
        (np.abs(params["betas"][100:]).max() > cfg_fit.max_abs_expr, "expression_extreme"),
        (np.linalg.norm(pose[1:], axis=1).max() > cfg_fit.max_pose_rad, "pose_extreme"),
        (coverage < cfg_fit.min_face_coverage, "low_face_coverage"),
    ]
    return tuple(name for bad, name in checks if bad)


def fit_from_ganhead(cfg, params: dict, scan, flame, rng, ref=None, ref_path: Path | None = None):
    """The fit of ``scan`` that checked pkl ``params`` describe (``ref``: the mesh the pkl
    describes when it is not ``scan``); returns (FitResult, info for meta.json). E634 / E635.
    ``cfg``: the pipeline config (its ``fit_flame`` bounds and QA settings)."""
    from headprep.scan.units import nearest_unit

    info: dict = {}
    if ref is None:
        T = pkl_to_flame(params, scan.vertices)
    else:
        S, rel = reference_similarity(scan, ref, scan.scan_id, ref_path)
        T = pkl_to_flame(params, ref.vertices) @ S
        info["reference_residual"] = rel
    verts = flame_vertices(params, flame)
    faces = np.asarray(flame.faces, dtype=np.int64)
    med, p90, coverage = face_qa(cfg.fit_flame, scan, T, verts, faces, flame, rng)
    if not coverage >= MIN_FACE_COVERAGE:
        raise StageError(
            "E634",
            f"scan {scan.scan_id!r}: the imported FLAME head is not on the scan (only {100 * coverage:.1f} % "
            f"of its face within {cfg.fit_flame.gate_mm[-1]:g} mm; scan-to-model median {med:.1f} mm)",
            "check that the pkl belongs to this scan and fit_import.scan_frame ('manifest': the "
            "manifest's file, 'beside': the exported <id>.obj next to the pkl)",
        )
    flags = quality_flags(cfg.fit_flame, params, med, p90, coverage)
    scale = float(np.cbrt(np.linalg.det(T[:3, :3])))
    fit = FitResult(
        params={
            "betas": params["betas"][:100].copy(),
            "expression": params["betas"][100:].copy(),
            **{name: p.copy() for name, p in zip(POSE_NAMES, params["pose"].reshape(5, 3))},  # pkl order
            "transl": np.zeros(3),
        },
        scale=scale,
        T_scan_to_flame=T,
        vertices=verts,
        faces=faces,
        errors=FitErrors(
            lmk_residual_mm=np.full(68, np.nan),
            lmk_rms_mm=float("nan"),
            s2m_median_mm=med,
            s2m_p90_mm=p90,
            face_coverage=coverage,
        ),
        iterations=(),
        unit_source="imported",
        flags=flags,
        scan_unit=nearest_unit(scale) or "",
        m_per_unit=scale,
    )
    return fit, info
