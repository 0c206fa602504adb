"""Synthetic stage-1 data: a small random FLAME-shaped model and posed scans of it.

``random_flame_model(seed)`` builds a FLAME-format model (FLAME frame, metres; 5 joints
with FLAME parents; 100 identity / 50 expression / 36 pose components as smooth random
fields; smooth skinning weights) from an icosphere head with a neck. It stands in for the
real model in tests until :func:`headprep.flame.standin.make_standin` exists
(:func:`default_flame_model` prefers that one). ``synthetic_scans`` poses it with random
parameters, adds a hair cap, and samples occupancy (generalised winding number,
``igl.fast_winding_number``), surface samples and nearest-surface FLAME targets, all in the
training frame.
"""

import dataclasses
import hashlib

import igl
import numpy as np
import trimesh

from headprep.flame.model import FLAME_PARENTS, FlameModel, FlameParams
from headprep.geometry.frames import apply, flame_to_train
from headprep.train.dataset import FLAME_SIZES, ScanTrainData

# designed joint positions (FLAME frame, metres): root, neck, jaw, left eye, right eye
_JOINTS = np.array(
    [[0, -0.12, -0.01], [0, -0.07, -0.015], [0, -0.03, 0.0], [0.032, 0.03, 0.055], [-0.032, 0.03, 0.055]]
)


def _bumps(
    u: np.ndarray,
    rng: np.random.Generator,
    n_fields: int,
    centres_from: np.ndarray | None,
    width: float,
    scales: np.ndarray,
) -> np.ndarray:
    """n_fields smooth scalar fields on the unit sphere: sum of 3 signed Gaussian bumps each."""
    if centres_from is None:
        c = rng.normal(size=(n_fields, 3, 3))
        c /= np.linalg.norm(c, axis=-1, keepdims=True)
    else:
        c = centres_from[rng.integers(0, len(centres_from), size=(n_fields, 3))]
    a = rng.normal(size=(n_fields, 3))
    d2 = ((u[:, None, None, :] - c[None]) ** 2).sum(-1)  # (V, K, 3)
    return (np.exp(-d2 / (2 * width**2)) * a[None]).sum(-1) * scales[None]  # (V, K)


def random_flame_model(seed: int = 0, subdivisions: int = 3) -> FlameModel:
    """A small random FLAME-format model (642 vertices at ``subdivisions=3``)."""
    rng = np.random.default_rng(seed)
    ico = trimesh.creation.icosphere(subdivisions=subdivisions)
    u = np.asarray(ico.vertices, dtype=np.float64)
    # 1. template: ellipsoid head, a narrowing neck below u_y = -0.5, a nose bump
    s = np.clip((-0.5 - u[:, 1]) / 0.5, 0.0, 1.0)
    taper = 1.0 - 0.45 * (3 * s**2 - 2 * s**3)
    v = np.stack([0.078 * u[:, 0] * taper, 0.105 * u[:, 1] - 0.07 * s, 0.095 * u[:, 2] * taper - 0.01 * s], 1)
    v[:, 1] += 0.01
    nose = np.exp(-((u - np.array([0.0, -0.05, 1.0])) ** 2).sum(1) / (2 * 0.12**2))
    v[:, 2] += 0.02 * nose
    mesh = trimesh.Trimesh(v, ico.faces, process=False)
    normals = np.asarray(mesh.vertex_normals)
    V = len(v)
    # 2. joint regressor: ring slabs for the spine joints, nearest vertices for the eyes
    J = np.zeros((5, V))
    for j in range(3):
        ring = np.flatnonzero(np.abs(v[:, 1] - _JOINTS[j, 1]) < 0.012)
        J[j, ring] = 1.0 / ring.size
    for j in (3, 4):  # 0.6 x the nearest surface patch + 0.4 x the ring at that height: inside
        near = np.argsort(((v - _JOINTS[j]) ** 2).sum(1))[:8]
        ring = np.flatnonzero(np.abs(v[:, 1] - _JOINTS[j, 1]) < 0.012)
        J[j, near] += 0.6 / near.size
        J[j, ring] += 0.4 / ring.size
    # 3. skinning weights: smooth regions (root below the neck, jaw front-bottom, eyes)
    sig = lambda x: 1.0 / (1.0 + np.exp(-x))  # noqa: E731
    root = sig((-0.115 - v[:, 1]) / 0.01)
    jaw = sig((-0.005 - v[:, 1]) / 0.01) * sig((v[:, 2] - 0.02) / 0.01) * (1 - root)
    eyes = [np.exp(-((v - _JOINTS[j]) ** 2).sum(1) / (2 * 0.015**2)) for j in (3, 4)]
    neck = np.clip(1.0 - root - jaw - eyes[0] - eyes[1], 1e-3, None)
    W = np.stack([root, neck, jaw, *eyes], 1) + 1e-6
    W /= W.sum(1, keepdims=True)
    # 4. bases: identity / expression along the normal, pose correctives in random directions
    shape = _bumps(u, rng, 100, None, 0.5, 0.006 / (1 + 0.3 * np.arange(100)))
    front = u[(u[:, 2] > 0.5) & (np.abs(u[:, 1]) < 0.6)]
    expr = _bumps(u, rng, 50, front, 0.25, 0.004 / (1 + 0.2 * np.arange(50)))
    pose = _bumps(u, rng, 36, None, 0.5, np.full(36, 1e-3))
    pdirs = rng.normal(size=(36, 3))
    pdirs /= np.linalg.norm(pdirs, axis=1, keepdims=True)
    masks = {
        "face": np.flatnonzero((u[:, 2] > 0.3) & (np.abs(u[:, 1]) < 0.6)),
        "scalp": np.flatnonzero(u[:, 1] > 0.45),
        "neck": np.flatnonzero(u[:, 1] < -0.5),
        "boundary": np.flatnonzero(u[:, 1] < -0.95),
        "left_eyeball": np.flatnonzero(eyes[0] > 0.5),
        "right_eyeball": np.flatnonzero(eyes[1] > 0.5),
    }
    faces = np.asarray(ico.faces, dtype=np.int64)
    bary = rng.dirichlet(np.ones(3), size=68)
    return FlameModel(
        v_template=v,
        faces=faces,
        shapedirs=normals[:, :, None] * shape[:, None, :],
        exprdirs=normals[:, :, None] * expr[:, None, :],
        posedirs=pose[:, None, :] * pdirs.T[None],
        J_regressor=J,
        weights=W,
        parents=FLAME_PARENTS.copy(),
        lmk_faces=rng.choice(len(faces), size=68, replace=False).astype(np.int64),
        lmk_bary=bary,
        masks=masks,
        name=f"random-flame-seed{seed}",
    )


def default_flame_model(seed: int = 0) -> FlameModel:
    """The project's stand-in when it exists, else :func:`random_flame_model`."""
    try:
        from headprep.flame.standin import make_standin
    except ImportError:
        return random_flame_model(seed)
    return make_standin(seed)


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
