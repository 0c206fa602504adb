"""Export one scan in the exact on-disk format of the GANHead reference code.

Layout written by :func:`export_scan` and :func:`write_csv` (reference/ganhead.md 2.2, 2.4):

    <out_dir>/<scan_id>/occupancy.npz          scan_name, flame_params (169,), scan_colors,
                                               scan_verts, scan_faces, pts_d, occ_gt
    <out_dir>/<scan_id>/surface.npz            surface_points, surface_normals, surface_colors
    <out_dir>/<scan_id>/multi_view_256/%04d_{normal,rgb}.png   RGBA uint8, 9 yaw views
    <out_dir>/<scan_id>/<scan_id>_flame.pkl    dict(scale, transl, pose, betas) of numpy arrays
                                               (+ ``flame``: {source, name} of the FLAME model)
    <out_dir>/faceverse.csv                    id,dataset[,flame_source,flame_model]
                                               (row order = latent-code index)

The reference reads the pkl with ``pandas.read_pickle`` and uses only its four arrays, and
the csv with ``pandas.read_csv(data_list, dtype=str)`` and only its ``id`` column
(``lib/dataset/datamodule.py``, ``precompute.py``): an extra key and extra columns are
ignored there, while a ``#`` comment line would be read as a scan (no ``comment=``), so the
FLAME model is stamped as a key and as columns, never as a comment.

(``headprep export ganhead`` builds each ``<scan_id>/`` in a temporary sibling and renames it
into place, then writes the csv: :mod:`headprep.export.run`.)

**Frame of every exported array: the "GANHead frame of the pkl"**, i.e. where the
reference ``preprocess.py`` puts the scan given this pkl: ``x = 6 / scale (scan'' - transl)
+ (0, 0, t)`` = FLAME6 of the pkl's ``pose`` / ``betas`` with unit scale and zero
translation, which is exactly what the 169-vector ``[1, 0,0,0, pose, betas]`` in
``occupancy.npz`` describes. ``scan''`` is defined by :mod:`headprep.fit.ganhead_params`
(metres, y and z negated, z-centred; FaceVerse's convention). It differs from headprep's
training frame by the rigid map ``M(x) = R_rel (x - J0_train) + J0_6`` with ``R_rel =
R(pose_pkl[0:3]) R(fit.global_orient)^T`` (the global rotations differ by the y/z flip) and
the FLAME translation removed; ``M`` is applied to points, vertices and normals, labels
carry over (a rigid map keeps inside/outside), and the views are re-rendered in this
frame about its root joint ``J0_6`` when ``M`` is not the identity. Consequence: a scan
whose scan frame is +y up / face +z comes out upside down and facing -z, as the reference
would make it; FaceVerse-oriented scans (y down, face -z) come out upright. The uniform
points are the sample stage's cube carried along by ``M``.

Value conventions of the reference, reproduced here only: ``surface_colors`` are min-max
normalised per scan over all channels together, then mapped to [-1, 1] (GANHead's quirk;
a constant-colour scan, where the reference divides by zero, gives 0); ``scan_colors`` are
per-vertex colours in [0, 1]; ``occ_gt`` is float32 (N, 1). PNG alpha is 255 on the scan
and 0 on the white background (pytorch3d's hard blend); the reference loader drops it
with ``convert('RGB')``.

Error codes: E681 no GANHead parameters; E682 malformed parameters; E683 the parameters
do not describe the fitted scan (frame check failed); E684 (:mod:`headprep.export.run`)
stand-in FLAME fits exported without ``--allow-standin``.
"""

from __future__ import annotations

import csv
import io
import logging
import pickle
import zipfile
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from headprep.errors import StageError
from headprep.flame.model import FlameParams
from headprep.geometry.frames import apply, flame_to_train
from headprep.geometry.mesh_sampling import vertex_normals
from headprep.imaging.ortho import render_yaw_views
from headprep.scan.load import sample_texture

LOG = logging.getLogger("headprep")
FRAME_TOL = 1e-5  # training units (~1.7 um): pkl frame vs fitted mesh / scan agreement
IDENTITY_TOL = 1e-12  # M this close to the identity reuses the sample stage's views


def save_npz_exact(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Uncompressed ``.npz`` like ``np.savez`` (keys in the given order, 0-d arrays stay 0-d,
    as the reference's ``str(f['scan_name'])`` needs) with fixed zip timestamps, so equal
    arrays give equal bytes. (``headprep.artifacts.save_npz`` turns 0-d arrays into (1,).)"""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED) as zf:
        for key, value in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asarray(value, order="C"), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue())


def _check_params(d: dict, scan_id: str) -> dict[str, np.ndarray]:
    try:
        out = {
            "scale": np.asarray(d["scale"], dtype=np.float64).reshape(1),
            "transl": np.asarray(d["transl"], dtype=np.float64).reshape(1, 3),
            "pose": np.asarray(d["pose"], dtype=np.float64).reshape(15),
            "betas": np.asarray(d["betas"], dtype=np.float64).reshape(150),
        }
    except (KeyError, ValueError) as exc:
        raise StageError(
            "E682",
            f"scan {scan_id!r}: GANHead parameters malformed ({exc}); need scale (1,), "
            "transl (1, 3), pose (15,), betas (150,)",
            "use headprep.fit.ganhead_params.to_ganhead",
        ) from exc
    if not all(np.isfinite(v).all() for v in out.values()) or out["scale"][0] <= 0:
        raise StageError("E682", f"scan {scan_id!r}: GANHead parameters non-finite or scale <= 0", "")
    return out


def flame_params_169(params: dict[str, np.ndarray]) -> np.ndarray:
    """GANHead's vector ``[scale=1, transl=0 (3), pose (15), shape (100), expression (50)]``."""
    return np.concatenate([[1.0], np.zeros(3), params["pose"].reshape(15), params["betas"].reshape(150)])


def _flame6_vertices(flame, pose: np.ndarray, betas: np.ndarray, transl: np.ndarray, T_f2t: np.ndarray):
    t = lambda a: torch.as_tensor(np.array(a, dtype=np.float64).reshape(1, -1))  # noqa: E731
    p = FlameParams(
        t(betas[:100]),
        t(betas[100:150]),
        t(pose[0:3]),
        t(pose[3:6]),
        t(pose[6:9]),
        t(pose[9:12]),
        t(pose[12:15]),
        t(transl),
    )
    with torch.no_grad():
        out = flame.layer()(p)
    return apply(T_f2t, out["vertices"][0].numpy()), apply(T_f2t, out["joints"][0, :1].numpy())[0]


def train_to_export(fit_out, flame, params: dict[str, np.ndarray]) -> np.ndarray:
    """4x4 rigid map ``M`` from headprep's training frame to the pkl's GANHead frame."""
    T_f2t = flame_to_train(flame.v_template)
    R_fit = Rotation.from_rotvec(np.array(fit_out.global_orient, dtype=np.float64).reshape(3)).as_matrix()
    R_pkl = Rotation.from_rotvec(np.array(params["pose"][:3], dtype=np.float64)).as_matrix()
    R_rel = R_pkl @ R_fit.T
    fit_pose = np.concatenate(
        [
            np.asarray(getattr(fit_out, k), dtype=np.float64).reshape(3)
            for k in ("global_orient", "neck_pose", "jaw_pose", "leye_pose", "reye_pose")
        ]
    )
    fit_betas = np.concatenate(
        [np.asarray(fit_out.betas).reshape(-1)[:100], np.asarray(fit_out.expression).reshape(-1)[:50]]
    )
    _, j0_train = _flame6_vertices(flame, fit_pose, fit_betas, np.asarray(fit_out.transl), T_f2t)
    _, j0_6 = _flame6_vertices(flame, fit_pose, fit_betas, np.zeros(3), T_f2t)
    M = np.eye(4)
    M[:3, :3] = R_rel
    M[:3, 3] = j0_6 - R_rel @ j0_train
    return M


def _check_frames(M, params, fit_out, flame, scan, T_s2t, scan_id: str, check_scan_frame: bool) -> None:
    """E683 unless FLAME6(169) matches the fitted mesh, and the pkl relation maps the scan there."""
    T_f2t = flame_to_train(flame.v_template)
    v169, _ = _flame6_vertices(flame, params["pose"], params["betas"], np.zeros(3), T_f2t)
    err = np.abs(v169 - apply(M, apply(T_f2t, np.asarray(fit_out.vertices, dtype=np.float64)))).max()
    if err > FRAME_TOL:
        raise StageError(
            "E683",
            f"scan {scan_id!r}: the GANHead pose/betas do not reproduce the fitted FLAME "
            f"mesh (max error {err:.2e} training units)",
            "the pkl must come from this fit: headprep.fit.ganhead_params.to_ganhead",
        )
    if not check_scan_frame:
        return
    try:
        from headprep.fit.ganhead_params import scan_to_ganhead
    except ImportError:
        LOG.warning("export %s: headprep.fit.ganhead_params missing; pkl scale/transl not checked", scan_id)
        return
    ref = 6.0 / params["scale"][0] * (scan_to_ganhead(scan, scan.vertices) - params["transl"])
    ref[:, 2] += T_f2t[2, 3]
    err = np.abs(ref - apply(M @ T_s2t, scan.vertices)).max()
    if err > FRAME_TOL:
        raise StageError(
            "E683",
            f"scan {scan_id!r}: the pkl's scale/transl map the scan {err:.2e} training units "
            "away from the exported frame",
            "the pkl must come from this fit and scan",
        )


def _vertex_colors(scan) -> np.ndarray:
    if scan.texture is not None and scan.uv is not None:
        return sample_texture(scan.texture, scan.uv)
    if scan.vertex_colors is not None:
        return np.clip(scan.vertex_colors, 0.0, 1.0)
    return np.full((len(scan.vertices), 3), 0.7)


def reference_color_quirk(colors: np.ndarray) -> np.ndarray:
    """GANHead's surface colour range: per-scan min-max over all channels, then [-1, 1]."""
    lo, hi = float(colors.min()), float(colors.max())
    if hi - lo <= 0:
        return np.zeros_like(colors, dtype=np.float32)
    return (((colors - lo) / (hi - lo) - 0.5) / 0.5).astype(np.float32)


def _write_rgba(path: Path, rgb: np.ndarray, mask: np.ndarray) -> None:
    from PIL import Image

    rgba = np.concatenate([rgb, np.where(mask, 255, 0).astype(np.uint8)[..., None]], axis=2)
    Image.fromarray(np.ascontiguousarray(rgba, dtype=np.uint8), mode="RGBA").save(path, format="PNG")


def export_scan(
    out_dir,
    scan_id: str,
    sample_out,
    fit_out,
    flame,
    scan,
    ganhead_params: dict | None = None,
    *,
    check_scan_frame: bool = True,
    flame_info: dict | None = None,
) -> Path:
    """Write one scan's GANHead files (module docstring) and return its folder.

    Args:
        out_dir: dataset root (GANHead's ``dataset_path``).
        scan_id: the scan's id (folder name, ``scan_name``, csv id).
        sample_out: the scan's ``sample`` Output.
        fit_out: its ``fit-flame`` Output.
        flame: the FLAME model of the fit.
        scan: the loaded :class:`~headprep.scan.load.Scan`.
        ganhead_params: ``dict(scale, transl, pose, betas)``; default
            ``headprep.fit.ganhead_params.to_ganhead(fit_out, flame, scan)``.
        check_scan_frame: also check that the pkl's scale/transl map the scan into the frame.
        flame_info: ``{"source", "name"}`` of the FLAME model, stored as the pkl's extra
            ``flame`` key (plain strings; the reference reads only the four arrays).

    Raises:
        StageError: E681 / E682 / E683 (module docstring).
    """
    if ganhead_params is None:
        try:
            from headprep.fit.ganhead_params import to_ganhead
        except ImportError as exc:
            raise StageError(
                "E681",
                f"scan {scan_id!r}: no GANHead parameters given and "
                "headprep.fit.ganhead_params is not available",
                "pass ganhead_params=",
            ) from exc
        ganhead_params = to_ganhead(fit_out, flame, scan)
    params = _check_params(ganhead_params, scan_id)
    T_s2t = np.asarray(sample_out.T_scan_to_train, dtype=np.float64)
    M = train_to_export(fit_out, flame, params)
    _check_frames(M, params, fit_out, flame, scan, T_s2t, scan_id, check_scan_frame)
    R = M[:3, :3]

    folder = Path(out_dir) / scan_id
    (folder / "multi_view_256").mkdir(parents=True, exist_ok=True)
    verts = apply(M @ T_s2t, scan.vertices)
    occ = {
        "scan_name": np.array(scan_id),
        "flame_params": flame_params_169(params),
        "scan_colors": _vertex_colors(scan).astype(np.float32),
        "scan_verts": verts.astype(np.float32),
        "scan_faces": np.asarray(scan.faces, dtype=np.int64),
        "pts_d": apply(M, np.asarray(sample_out.occ_points, dtype=np.float64)).astype(np.float32),
        "occ_gt": np.asarray(sample_out.occ_labels, dtype=np.float32).reshape(-1, 1),
    }
    save_npz_exact(folder / "occupancy.npz", occ)
    surf = {
        "surface_points": apply(M, np.asarray(sample_out.surf_points, dtype=np.float64)).astype(np.float32),
        "surface_normals": (np.asarray(sample_out.surf_normals, dtype=np.float64) @ R.T).astype(np.float32),
        "surface_colors": reference_color_quirk(np.asarray(sample_out.surf_colors, dtype=np.float64)),
    }
    save_npz_exact(folder / "surface.npz", surf)

    if np.abs(M - np.eye(4)).max() <= IDENTITY_TOL:
        rgb, normal, mask = sample_out.view_rgb, sample_out.view_normal, sample_out.view_mask
    else:  # re-render in the export frame about its root joint
        views = render_yaw_views(
            verts,
            scan.faces,
            scan.colors_at,
            np.asarray(sample_out.view_yaw),
            apply(M, np.asarray(sample_out.root_joint)[None])[0],
            size=sample_out.view_rgb.shape[1],
            extent=sample_out.view_extent,
            normals=sample_out.orientation_sign * vertex_normals(verts, scan.faces),
        )
        rgb, normal, mask = views.rgb, views.normal, views.mask
    for k in range(len(rgb)):
        _write_rgba(folder / "multi_view_256" / f"{k:04d}_normal.png", normal[k], mask[k])
        _write_rgba(folder / "multi_view_256" / f"{k:04d}_rgb.png", rgb[k], mask[k])

    record = dict(params)
    if flame_info is not None:
        record["flame"] = {"source": str(flame_info["source"]), "name": str(flame_info["name"])}
    with open(folder / f"{scan_id}_flame.pkl", "wb") as fh:  # plain numpy pickle (pandas.read_pickle)
        pickle.dump(record, fh, protocol=4)
    return folder


def write_csv(
    out_dir, scan_ids, dataset: str = "faceverse", name: str = "faceverse.csv", flame_info: dict | None = None
) -> Path:
    """GANHead's data list: header ``id,dataset``, one row per scan in the given order (the
    row index is the scan's latent-code index); with ``flame_info`` two more columns,
    ``flame_source`` and ``flame_model``, on every row (ignored by the reference). Written
    to a temporary sibling and renamed over ``name`` (``os.replace``): a reader sees the old
    list or the new one, never half."""
    from headprep.out_folder import write_text_atomic

    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    extra = [] if flame_info is None else [str(flame_info["source"]), str(flame_info["name"])]
    writer.writerow(["id", "dataset"] + (["flame_source", "flame_model"] if extra else []))
    for sid in scan_ids:
        writer.writerow([sid, dataset, *extra])
    path = Path(out_dir) / name
    write_text_atomic(path, buf.getvalue())
    return path
