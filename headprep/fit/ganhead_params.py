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
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from headprep.flame.model import FlameModel, FlameParams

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


def ganhead_vertices(d: dict, flame: FlameModel, n_shape: int = 100) -> np.ndarray:
    """Apply the relation: ``scale * FLAME_m(pose, betas) + transl`` (GANHead frame, metres)."""
    betas = np.asarray(d["betas"], dtype=np.float64).reshape(-1)
    pose = np.asarray(d["pose"], dtype=np.float64).reshape(-1)
    n_expr = len(betas) - n_shape
    t = lambda a: torch.as_tensor(np.array(a, dtype=np.float64))[None]  # noqa: E731
    params = FlameParams(
        t(betas[:n_shape]),
        t(betas[n_shape:]),
        t(pose[0:3]),
        t(pose[3:6]),
        t(pose[6:9]),
        t(pose[9:12]),
        t(pose[12:15]),
        t(np.zeros(3)),
    )
    layer = flame.layer(n_shape=n_shape, n_expr=n_expr)
    with torch.no_grad():
        verts = layer(params)["vertices"][0].numpy()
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


class _NumpyOnly(pickle.Unpickler):
    """Resolves only numpy's array reconstruction globals (a pickle can run code)."""

    ALLOWED = {
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"),
    }

    def find_class(self, module, name):
        if (module, name) in self.ALLOWED:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refused global {module}.{name} in a GANHead parameter file")


def load_ganhead_pkl(path: str | Path) -> dict[str, np.ndarray]:
    """Read a ``<scan_id>_flame.pkl`` written by :func:`save_ganhead_pkl` (numpy globals only)."""
    with open(path, "rb") as fh:
        return dict(_NumpyOnly(fh).load())
