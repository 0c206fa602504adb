"""dlib finds exactly one face on a frontal, unlit render of each demo scan, at the truth."""

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import csv  # noqa: E402
import importlib.util  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import trimesh  # noqa: E402

from headprep.artifacts import load_npz  # noqa: E402

SIZE = 512  # render size (px)
FACE_PX = 200.0  # wanted face width (jaw landmarks 0-16) in the render
DIST_MM = 600.0  # camera distance in front of the face
TOP_SCORE_MIN = 0.5
SECOND_SCORE_MAX = 0.3
INNER_MEDIAN_IOD = 0.05  # median error of the inner 51 points / outer eye distance (~7 px)


def _camera(lmk: np.ndarray):
    """Camera centre, focal length: looking along -z at the landmarks' centre."""
    centre = lmk[17:].mean(axis=0)
    eye = centre + np.array([0.0, 0.0, DIST_MM])
    depth = eye[2] - 0.5 * (lmk[0, 2] + lmk[16, 2])
    return eye, FACE_PX * depth / np.linalg.norm(lmk[0, :2] - lmk[16, :2])


def _project(points: np.ndarray, eye: np.ndarray, f: float) -> np.ndarray:
    """Pixel coordinates (x right, y down; integer values at pixel centres, like dlib's)."""
    p = points - eye  # camera axes = scan axes; the camera looks along -z
    x = f * p[:, 0] / -p[:, 2] + SIZE / 2 - 0.5
    y = SIZE / 2 - f * p[:, 1] / -p[:, 2] - 0.5
    return np.stack([x, y], axis=1)


@pytest.fixture(scope="module")
def renders(demo_data):
    import pyrender

    out = []
    renderer = pyrender.OffscreenRenderer(SIZE, SIZE)
    try:
        with open(demo_data / "manifest.csv", newline="") as fh:
            rows = list(csv.DictReader(fh))
        for r in rows:
            gt = load_npz(demo_data / "ground_truth" / f"{r['scan_id']}.npz")
            mesh = trimesh.load(demo_data / r["mesh"], process=False)
            eye, f = _camera(gt["landmarks3d"])
            scene = pyrender.Scene(bg_color=[0.5, 0.5, 0.5, 1.0])
            scene.add(pyrender.Mesh.from_trimesh(mesh, smooth=False))
            pose = np.eye(4)
            pose[:3, 3] = eye
            scene.add(pyrender.IntrinsicsCamera(f, f, SIZE / 2, SIZE / 2, znear=10.0, zfar=5000.0), pose=pose)
            img, _ = renderer.render(scene, flags=pyrender.RenderFlags.FLAT)
            out.append(
                (r["scan_id"], np.ascontiguousarray(img[..., :3]), _project(gt["landmarks3d"], eye, f))
            )
    finally:
        renderer.delete()
    return out


@pytest.fixture(scope="module")
def dlib_models():
    import dlib

    path = (
        importlib.util.find_spec("face_recognition_models").submodule_search_locations[0]
        + "/models/shape_predictor_68_face_landmarks.dat"
    )
    return dlib.get_frontal_face_detector(), dlib.shape_predictor(path)


def test_face_is_about_200_px_wide(renders):
    for _, img, uv in renders:
        assert img.shape == (SIZE, SIZE, 3)
        np.testing.assert_allclose(np.linalg.norm(uv[0] - uv[16]), FACE_PX, rtol=0.05, atol=0)


def test_dlib_finds_exactly_one_face_at_the_truth(renders, dlib_models, record_property):
    detector, predictor = dlib_models
    medians = []  # inner-51 median errors (px), reported through record_property
    for sid, img, uv in renders:
        boxes, scores, _ = detector.run(img, 1, 0.0)
        order = np.argsort(scores)[::-1]
        assert len(boxes) >= 1, sid
        assert scores[order[0]] > TOP_SCORE_MIN, (sid, scores)
        assert all(scores[i] <= SECOND_SCORE_MAX for i in order[1:]), (sid, scores)
        shape = predictor(img, boxes[int(order[0])])
        pts = np.array([[shape.part(i).x, shape.part(i).y] for i in range(68)], dtype=np.float64)
        err = np.linalg.norm(pts - uv, axis=1)
        iod = np.linalg.norm(uv[36] - uv[45])
        medians.append(float(np.median(err[17:])))
        record_property(f"{sid}_top_score", round(float(scores[order[0]]), 3))
        record_property(f"{sid}_inner51_median_px", round(medians[-1], 2))
        record_property(f"{sid}_jaw_median_px", round(float(np.median(err[:17])), 2))
        record_property(f"{sid}_eye_distance_px", round(float(iod), 1))
        assert medians[-1] < INNER_MEDIAN_IOD * iod, (sid, medians[-1], iod)
