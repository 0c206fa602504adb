"""Synthetic training data in memory: posed scans of a FLAME-format model.

``synthetic_scans`` poses a model (the stand-in, :func:`headprep.flame.standin.make_standin`,
or the small toy model :func:`headprep.flame.toy.random_flame_model`) with random
parameters, adds a hair cap, and samples occupancy (generalised winding number,
``igl.fast_winding_number``), surface samples, nearest-surface FLAME targets and, for stage 2,
training views, all in the training frame (``data.source = "synthetic"``).
"""

import dataclasses
import hashlib

import igl
import numpy as np
import trimesh

from headprep.flame.model import FlameModel, FlameParams
from headprep.geometry.frames import apply, flame_to_train
from headprep.train.dataset import FLAME_SIZES, ScanTrainData


def random_flame_params(rng: np.random.Generator, pose_scale: float = 1.0) -> dict[str, np.ndarray]:
    """Plausible named FLAME parameters (FLAME frame): mild head pose, open-ish jaw."""
    n = lambda k, s: rng.normal(0.0, s, size=k)  # noqa: E731
    jaw = np.array([abs(rng.normal(0.1, 0.08)), 0.0, 0.0]) * pose_scale
    return {
        "betas": n(100, 0.7),
        "expression": n(50, 0.7),
        "global_orient": n(3, 0.08) * pose_scale,
        "neck_pose": n(3, 0.08) * pose_scale,
        "jaw_pose": jaw,
        "leye_pose": n(3, 0.05) * pose_scale,
        "reye_pose": n(3, 0.05) * pose_scale,
        "transl": n(3, 0.004),
    }


def posed_mesh(model: FlameModel, params: dict[str, np.ndarray], hair: float = 0.0) -> np.ndarray:
    """Posed vertices (V, 3) in the FLAME frame; ``hair`` metres of cap pushed out on the scalp."""
    m = model
    if hair:
        up = np.clip((m.v_template[:, 1] - m.v_template[:, 1].mean()) / np.ptp(m.v_template[:, 1]) * 2, 0, 1)
        n = trimesh.Trimesh(m.v_template, m.faces, process=False).vertex_normals
        m = dataclasses.replace(m, v_template=m.v_template + hair * up[:, None] ** 2 * n)
    p = FlameParams.from_numpy({k: np.asarray(v)[None] for k, v in params.items()})
    return m.layer()(p)["vertices"][0].numpy()


def synthetic_scans(
    model: FlameModel,
    n_scans: int,
    seed: int = 0,
    n_near: int = 4000,
    n_uniform: int = 2000,
    n_surface: int = 2000,
    sigma: float = 0.01,
    hair: float = 0.006,
    pose_scale: float = 1.0,
    with_nn: bool = True,
    n_views: int = 0,
    view_size: int = 256,
    view_extent: float = 1.0,
) -> list[ScanTrainData]:
    """Posed synthetic scans of ``model`` with stage-1 samples in the training frame.

    Args:
        model: FLAME-format model (FLAME frame).
        n_scans: how many scans.
        seed: each scan i uses ``np.random.default_rng([seed, i])``.
        n_near: near-surface occupancy points (area-uniform surface points + N(0, sigma^2)).
        n_uniform: uniform points in [-1, 1]^3.
        n_surface: surface samples (points, normals, colours).
        sigma: near-surface noise (training-frame units; 0.01 ~ 1.7 mm).
        hair: hair-cap thickness (metres) that the FLAME fit does not explain.
        pose_scale: multiplies the random pose.
        with_nn: compute nearest-surface FLAME targets (face id + barycentrics) for every
            occupancy point against the posed FLAME mesh (no hair).
        n_views: stage-2 training views per scan (0: none), rendered like the sample stage's
            (:func:`headprep.imaging.ortho.render_yaw_views`: yaw ``2 pi k / n_views``
            about the posed root joint, orthographic, the colour of :func:`synthetic_color`).
        view_size: view size in pixels.
        view_extent: half-width of the orthographic window (training units).
    """
    T = flame_to_train(model.v_template)
    key = hashlib.sha256(
        f"{model.content_hash()}:{seed}:{n_near}:{n_uniform}:{sigma}:{hair}:{pose_scale}".encode()
    ).hexdigest()
    if n_views > 0:  # views are extra data: stage-1 keys stay what they were
        key = hashlib.sha256(f"{key}:views:{n_views}:{view_size}:{view_extent}".encode()).hexdigest()
    scans = []
    for i in range(n_scans):
        rng = np.random.default_rng([seed, i])
        params = random_flame_params(rng, pose_scale)
        verts = apply(T, posed_mesh(model, params, hair))
        mesh = trimesh.Trimesh(verts, model.faces, process=False)
        near, _ = trimesh.sample.sample_surface(mesh, n_near, seed=int(rng.integers(2**31)))
        near = near + rng.normal(0.0, sigma, size=near.shape)
        uni = rng.uniform(-1.0, 1.0, size=(n_uniform, 3))
        pts = np.concatenate([near, uni])
        labels = (igl.fast_winding_number(verts, model.faces, pts) > 0.5).astype(np.float32)
        surf, fid = trimesh.sample.sample_surface(mesh, n_surface, seed=int(rng.integers(2**31)))
        colors = synthetic_color(surf)
        nn = {}
        if with_nn:
            fit = apply(T, posed_mesh(model, params, 0.0))
            d2, face, closest = igl.point_mesh_squared_distance(pts, fit, model.faces)
            tri = fit[model.faces[face]]
            bary = igl.barycentric_coordinates(closest, tri[:, 0].copy(), tri[:, 1].copy(), tri[:, 2].copy())
            nn = {
                "nn_face": face.astype(np.int64),
                "nn_bary": bary.astype(np.float32),
                "nn_dist": np.sqrt(d2).astype(np.float32),
            }
        scans.append(
            ScanTrainData(
                scan_id=f"synth{i:03d}",
                occ_points=pts.astype(np.float32),
                occ_labels=labels,
                occ_uniform=np.arange(len(pts)) >= n_near,
                surface_points=surf.astype(np.float32),
                surface_normals=np.asarray(mesh.face_normals[fid], np.float32),
                surface_colors=colors.astype(np.float32),
                flame={k: np.asarray(params[k], np.float64) for k in FLAME_SIZES},
                source_key=f"{key}:{i}",
                **nn,
                **(_views(model, params, verts, n_views, view_size, view_extent) if n_views else {}),
            )
        )
    return scans


def synthetic_color(points: np.ndarray) -> np.ndarray:
    """The synthetic scans' colour field: ``0.5 + 0.5 sin(3 p + (0, 1, 2))`` in [0, 1] (posed points)."""
    return 0.5 + 0.5 * np.sin(3.0 * np.asarray(points) + np.array([0.0, 1.0, 2.0]))


def _views(
    model: FlameModel, params: dict, verts: np.ndarray, n_views: int, size: int, extent: float
) -> dict:
    """Training views of one synthetic scan (mesh ``verts``, training frame): ScanTrainData's view fields."""
    import torch
    from scipy.spatial.transform import Rotation

    from headprep.geometry.mesh_sampling import bary_points, vertex_normals
    from headprep.imaging.ortho import render_yaw_views, yaw_rotation

    T = flame_to_train(model.v_template)
    p = FlameParams.from_numpy({k: np.asarray(v)[None] for k, v in params.items()})
    with torch.no_grad():
        joints = model.layer()(p)["joints"][0].numpy()
    J0 = apply(T, joints[:1])[0]
    yaws = 2.0 * np.pi * np.arange(n_views) / n_views
    R_fit = Rotation.from_rotvec(np.asarray(params["global_orient"], np.float64)).as_matrix()
    orient = np.stack([Rotation.from_matrix(yaw_rotation(y) @ R_fit).as_rotvec() for y in yaws])
    F = np.asarray(model.faces, np.int64)
    views = render_yaw_views(
        verts,
        F,
        lambda fid, bary: synthetic_color(bary_points(verts, F, fid, bary)),
        yaws,
        J0,
        size=size,
        extent=extent,
        normals=vertex_normals(verts, F),
    )
    return {
        "view_rgb": views.rgb,
        "view_normal": views.normal,
        "view_mask": views.mask,
        "view_global_orient": orient,
        "view_extent": float(extent),
    }
