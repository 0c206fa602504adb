"""Close the loop between the demo texture and the detector.

The demo texture warps the astronaut photo so that *the photo's* dlib points land on the
stand-in's landmark UVs. Re-detected on a render of the textured head, dlib's points come
out a few pixels off the true landmarks (the head's geometry is not the astronaut's, and
the cylindrical UVs distort the warp between landmarks). Since every landmark figure of the
project is measured on these scans, :func:`calibrate_landmark_uv` shifts the warp targets
until dlib's points on a frontal render of the neutral demo head coincide with the
projections of the true landmarks: a damped fixed-point iteration in UV space, with the
pixel-to-UV Jacobian of each landmark's triangle. The ground truth (the embedding) is not
touched; only where the photo's features are painted.
"""

from __future__ import annotations

import logging
from functools import lru_cache

import numpy as np

from headprep.demo.posing import N_BETAS, N_EXPR, pose_standin
from headprep.demo.texture import build_atlas, head_uv_to_atlas
from headprep.flame.standin import cylindrical_uv, make_standin

LOG = logging.getLogger("headprep")
INNER = np.arange(17, 68)  # the contour (0-16) follows the silhouette: not calibrated


def _frontal_detection(model, atlas: np.ndarray, head_verts_m: np.ndarray, faces, atlas_uv, lmk3d_m):
    from headprep.geometry.cameras import project
    from headprep.scan.load import Scan
    from headprep.stages import landmarks as lmk_stage
    from headprep.stages import render as render_stage

    scan = Scan(
        "calibration", head_verts_m, faces, unit="m", uv=atlas_uv, texture=atlas, up="+y", forward="+z"
    )
    rcfg = render_stage.Config(backend="embree", yaws_deg=(0.0,), pitches_deg=())
    rend = render_stage.run(rcfg, {}, scan, rng=np.random.default_rng(0), flame=None)
    score, _, pts = lmk_stage.detect_views(rend.rgb_unlit, rend.mask, lmk_stage.Config())
    true_px, _ = project(rend.K[0], rend.c2w[0], lmk3d_m)
    return (pts[0] if np.isfinite(score[0]) else None), true_px, rend


def _uv_jacobians(model, head_uv, rend, scale_m: float = 1.0) -> np.ndarray:
    """(68, 2, 2) d(pixel)/d(uv) of each landmark's triangle (affine within the triangle)."""
    from headprep.geometry.cameras import project

    tri = model.faces[model.lmk_faces]  # (68, 3)
    J = np.zeros((68, 2, 2))
    for i, (a, b, c) in enumerate(tri):
        p, _ = project(rend.K[0], rend.c2w[0], model.v_template[[a, b, c]] * scale_m)
        dp = np.stack([p[1] - p[0], p[2] - p[0]], axis=1)  # (2, 2) columns
        du = np.stack([head_uv[b] - head_uv[a], head_uv[c] - head_uv[a]], axis=1)
        J[i] = dp @ np.linalg.pinv(du)
    return J


@lru_cache(maxsize=4)
def _calibrated(standin_seed: int, iterations: int, damping: float) -> bytes:
    model = make_standin(standin_seed)
    head_uv = cylindrical_uv(model.v_template)
    lmk_uv = np.einsum("lk,lkd->ld", model.lmk_bary, head_uv[model.faces[model.lmk_faces]])
    zero = {k: np.zeros(n) for k, n in (("betas", N_BETAS), ("expression", N_EXPR))}
    zero.update(
        {
            k: np.zeros(3)
            for k in ("global_orient", "neck_pose", "jaw_pose", "leye_pose", "reye_pose", "transl")
        }
    )
    posed = pose_standin(model, zero)
    atlas_uv = head_uv_to_atlas(head_uv)
    dst = lmk_uv.copy()
    best, best_err = dst.copy(), np.inf
    J = None
    for it in range(iterations + 1):
        det, true_px, rend = _frontal_detection(
            model, build_atlas(dst), posed["vertices"], model.faces, atlas_uv, posed["landmarks"]
        )
        if det is None:
            LOG.warning("demo texture calibration: no face at iteration %d; keeping the last targets", it)
            break
        if J is None:
            J = _uv_jacobians(model, head_uv, rend)
        err = det - true_px  # (68, 2) px
        med = float(np.median(np.linalg.norm(err[INNER], axis=1)))
        LOG.debug("calibration iteration %d: inner median %.2f px", it, med)
        if med < best_err:
            best, best_err = dst.copy(), med
        if it == iterations:
            break
        for i in INNER:
            dst[i] -= damping * np.linalg.lstsq(J[i], err[i], rcond=None)[0]
    return best.tobytes()


def calibrate_landmark_uv(standin_seed: int = 0, iterations: int = 2, damping: float = 0.8) -> np.ndarray:
    """(68, 2) head-UV warp targets for the photo's landmarks (memoised per stand-in seed)."""
    return (
        np.frombuffer(_calibrated(standin_seed, iterations, damping), dtype=np.float64).reshape(68, 2).copy()
    )
