"""Synthetic test data for the sample / skin-targets / export tests (built at test time).

- ``make_toy_flame``: a small FLAME-format model (icosphere head, FLAME joints and parents,
  smooth random bases, softmax LBS weights, a ``face`` mask).
- ``make_case``: known FLAME parameters, the fitted mesh, a fake fit-flame Output
  (``SimpleNamespace`` with the documented fields and ``params()``) and a synthetic scan =
  the posed mesh (+ an optional closed "shoulders" box) in a millimetre scan frame, with
  UVs that are a linear function of the scan position and a ramp texture, so the colour at
  any surface point is known analytically (``analytic_color``).
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import torch
import trimesh
from scipy.spatial.transform import Rotation

from headprep.flame.model import FLAME_PARENTS, FlameModel, FlameParams
from headprep.geometry.frames import apply, similarity
from headprep.scan.load import Scan

TEX = 256  # ramp texture size: R = column, G = 255 - row, B = 128


def _smooth_basis(V: np.ndarray, n: int, scale: float, rng: np.random.Generator) -> np.ndarray:
    """(V, 3, n) smooth displacement fields: random quadratic polynomials of the position."""
    x, y, z = (V / 0.1).T
    phi = np.stack([np.ones_like(x), x, y, z, x * x, y * y, z * z, x * y, y * z, x * z], axis=1)  # (V, 10)
    A = rng.standard_normal((10, 3, n)) * scale
    return np.einsum("vp,pdn->vdn", phi, A)


def make_toy_flame(
    seed: int = 0, subdivisions: int = 3, uv_count: tuple[int, int] | None = None
) -> FlameModel:
    """A FLAME-format model on an icosphere 'head' (metres, +y up, face along +z); with
    ``uv_count`` a lat-long sphere instead (e.g. (36, 72): 9,792 faces, near FLAME's 9,976)."""
    rng = np.random.default_rng(seed)
    ico = (
        trimesh.creation.icosphere(subdivisions=subdivisions)
        if uv_count is None
        else trimesh.creation.uv_sphere(count=list(uv_count))
    )
    V = np.asarray(ico.vertices) * np.array([0.075, 0.1, 0.09]) + np.array([0.0, 0.01, 0.0])
    F = np.asarray(ico.faces, dtype=np.int64)
    targets = np.array(
        [[0, -0.06, -0.01], [0, -0.05, -0.01], [0, -0.03, 0.03], [0.03, 0.03, 0.07], [-0.03, 0.03, 0.07]]
    )
    d = np.linalg.norm(V[None] - targets[:, None], axis=2)  # (5, V)
    J_reg = np.exp(-((d / 0.03) ** 2))
    J_reg /= J_reg.sum(axis=1, keepdims=True)
    logits = -d.T / 0.025
    W = np.exp(logits - logits.max(axis=1, keepdims=True))
    W /= W.sum(axis=1, keepdims=True)
    front = np.clip(V[:, 2] / 0.09, 0.0, 1.0)[:, None, None]
    lmk_bary = rng.random((68, 3))
    lmk_bary /= lmk_bary.sum(axis=1, keepdims=True)
    masks = {
        "face": np.flatnonzero(V[:, 2] > 0.03),
        "scalp": np.flatnonzero(V[:, 1] > 0.07),
        "neck": np.flatnonzero(V[:, 1] < -0.07),
    }
    return FlameModel(
        v_template=V,
        faces=F,
        shapedirs=_smooth_basis(V, 100, 1e-3, rng),
        exprdirs=_smooth_basis(V, 50, 1e-3, rng) * front,
        posedirs=_smooth_basis(V, 36, 3e-4, rng),
        J_regressor=J_reg,
        weights=W,
        parents=FLAME_PARENTS.copy(),
        lmk_faces=rng.integers(0, len(F), 68),
        lmk_bary=lmk_bary,
        masks=masks,
        name=f"toy-seed{seed}",
    )


def toy_params(seed: int = 1) -> dict[str, np.ndarray]:
    """Known FLAME parameters (FLAME frame) with a non-zero global pose and translation."""
    rng = np.random.default_rng(seed)
    return {
        "betas": rng.standard_normal(100) * 0.5,
        "expression": rng.standard_normal(50) * 0.5,
        "global_orient": np.array([0.08, 0.25, -0.05]),
        "neck_pose": np.array([0.05, 0.0, 0.02]),
        "jaw_pose": np.array([0.12, 0.0, 0.0]),
        "leye_pose": np.array([0.0, 0.05, 0.0]),
        "reye_pose": np.array([0.0, 0.05, 0.0]),
        "transl": np.array([0.004, -0.006, 0.003]),
    }


def flame_params(p: dict[str, np.ndarray]) -> FlameParams:
    return FlameParams.from_numpy({k: np.asarray(v, dtype=np.float64)[None] for k, v in p.items()})


def posed_vertices(flame: FlameModel, p: dict[str, np.ndarray]) -> np.ndarray:
    with torch.no_grad():
        return flame.layer()(flame_params(p))["vertices"][0].numpy().astype(np.float64)


def make_fit(flame: FlameModel, p: dict[str, np.ndarray], T_scan_to_flame: np.ndarray) -> SimpleNamespace:
    """A fit-flame Output stand-in with the documented fields and ``params()``."""
    scale = float(np.cbrt(np.linalg.det(T_scan_to_flame[:3, :3])))
    return SimpleNamespace(
        **{k: np.asarray(v, dtype=np.float64) for k, v in p.items()},
        scale=scale,
        T_scan_to_flame=T_scan_to_flame,
        vertices=posed_vertices(flame, p),
        params=lambda: flame_params(p),
    )


def ramp_texture() -> np.ndarray:
    tex = np.zeros((TEX, TEX, 3), dtype=np.uint8)
    tex[..., 0] = np.arange(TEX)[None, :]
    tex[..., 1] = (TEX - 1 - np.arange(TEX))[:, None]
    tex[..., 2] = 128
    return tex


class UVMap:
    """UV as a linear function of the scan-frame position: u from x, v from y."""

    def __init__(self, points: np.ndarray) -> None:
        self.lo = points.min(axis=0)
        self.span = points.max(axis=0) - self.lo

    def __call__(self, p: np.ndarray) -> np.ndarray:
        t = (p - self.lo) / self.span
        return np.stack([0.05 + 0.9 * t[:, 0], 0.05 + 0.9 * t[:, 1]], axis=1)


def analytic_color(uv: np.ndarray) -> np.ndarray:
    """Exact bilinear lookup of :func:`ramp_texture` (texel centres at (i + 0.5) / size)."""
    x = np.clip(uv[:, 0] * TEX - 0.5, 0, TEX - 1)
    y = np.clip((1.0 - uv[:, 1]) * TEX - 0.5, 0, TEX - 1)
    return np.stack([x / 255.0, (TEX - 1 - y) / 255.0, np.full(len(uv), 128 / 255.0)], axis=1)


FACEVERSE_AXES = np.diag([1.0, -1.0, -1.0])  # FaceVerse scans: y down, face along -z


def make_case(
    flame: FlameModel,
    *,
    seed: int = 1,
    shoulders: bool = False,
    textured: bool = True,
    faceverse: bool = False,
):
    """Known parameters + fake fit + synthetic scan. Returns a SimpleNamespace with
    ``params, fit, scan, uvmap, T_flame_to_scan, T_scan_to_flame``. The scan frame is a
    tilted +y-up frame, or with ``faceverse`` a (slightly tilted) y-down / -z-forward one."""
    p = toy_params(seed)
    R = Rotation.from_rotvec([0.3, -0.2, 0.1] if not faceverse else [0.05, -0.04, 0.02]).as_matrix()
    if faceverse:
        R = FACEVERSE_AXES @ R
    T_f2s = similarity(1000.0, R, np.array([12.0, -30.0, 400.0]))  # FLAME metres -> scan mm
    T_s2f = np.linalg.inv(T_f2s)
    fit = make_fit(flame, p, T_s2f)
    V = apply(T_f2s, fit.vertices)
    F = np.asarray(flame.faces, dtype=np.int64)
    if shoulders:  # a closed box below the head, in FLAME metres, then into the scan frame
        box = trimesh.creation.box(extents=[0.3, 0.06, 0.15])
        bv = apply(T_f2s, np.asarray(box.vertices) + np.array([0.0, -0.2, 0.0]))
        F = np.concatenate([F, np.asarray(box.faces, dtype=np.int64) + len(V)])
        V = np.concatenate([V, bv])
    uvmap = UVMap(V)
    scan = Scan(
        "toy",
        V,
        F,
        unit="mm",
        uv=uvmap(V) if textured else None,
        texture=ramp_texture() if textured else None,
        vertex_colors=None if textured else np.tile([0.2, 0.4, 0.6], (len(V), 1)),
    )
    return SimpleNamespace(
        params=p, fit=fit, scan=scan, uvmap=uvmap, T_flame_to_scan=T_f2s, T_scan_to_flame=T_s2f
    )
