"""The embedded demo data set: layout, manifest, textured OBJ, ground truth, determinism."""

import csv

import numpy as np
import pytest
import torch
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from trimesh.grouping import group_rows

from headprep.artifacts import load_npz
from headprep.demo.build import N_HOLES, build_demo
from headprep.flame.model import FlameParams
from headprep.flame.standin import make_standin
from headprep.scan.load import file_sha256, read_scan
from headprep.scan.manifest import COLUMNS, read_manifest

N_SCANS = 3  # the shared ``demo_data`` fixture (tests/conftest.py)
POSE_KEYS = ("global_orient", "neck_pose", "jaw_pose", "leye_pose", "reye_pose", "transl")
GT_TOL_MM = 1e-9  # ground truth recomputed in float64
NOISE_RADIUS_MM = 1.0  # a noisy scan vertex lies this close to its true position


def _rows(root):
    with open(root / "manifest.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def test_manifest_and_layout(demo_data):
    with open(demo_data / "manifest.csv", newline="") as fh:
        assert fh.readline().strip() == ",".join(COLUMNS)
    rows = _rows(demo_data)
    assert [r["scan_id"] for r in rows] == [f"demo{i:03d}" for i in range(N_SCANS)]
    for r in rows:
        sid = r["scan_id"]
        assert r["mesh"] == f"scans/{sid}/{sid}.obj" and r["texture"] == f"scans/{sid}/{sid}.png"
        assert (r["unit"], r["split"], r["tags"], r["up"], r["forward"]) == (
            "mm",
            "train",
            "demo",
            "+y",
            "+z",
        )
        assert r["sha256"] == file_sha256(demo_data / r["mesh"])
        for ext in ("obj", "mtl", "png"):
            assert (demo_data / "scans" / sid / f"{sid}.{ext}").is_file()
        assert (demo_data / "ground_truth" / f"{sid}.npz").is_file()
    assert len(read_manifest(demo_data / "manifest.csv").rows) == N_SCANS


def test_scans_load_textured(demo_data):
    for r in _rows(demo_data):
        mesh = trimesh.load(demo_data / r["mesh"], process=False)
        assert isinstance(mesh, trimesh.Trimesh)
        assert isinstance(mesh.visual, trimesh.visual.TextureVisuals)
        assert mesh.visual.material.image is not None
        assert mesh.visual.uv.min() >= 0.0 and mesh.visual.uv.max() <= 1.0
        scan = read_scan(demo_data / r["mesh"], unit="mm", up="+y", forward="+z")
        assert scan.texture is not None and scan.texture.ndim == 3 and not scan.warnings


def test_ground_truth_is_consistent(demo_data):
    for r in _rows(demo_data):
        gt = load_npz(demo_data / "ground_truth" / f"{r['scan_id']}.npz")
        assert gt["betas"].shape == (100,) and gt["expression"].shape == (50,)
        for k in POSE_KEYS:
            assert gt[k].shape == (3,)
        assert 0.0 <= gt["jaw_pose"][0] <= 0.15
        model = make_standin(int(gt["standin_seed"]))
        T = gt["T_flame_to_scan"]
        np.testing.assert_allclose(T[:3, :3], 1000.0 * np.eye(3), rtol=0, atol=0)
        np.testing.assert_allclose(T[3], [0, 0, 0, 1], rtol=0, atol=0)
        assert np.abs(T[:3, 3]).max() < 150.0  # a small per-scan offset (mm)
        # flame_vertices is the FLAME forward pass of the stored parameters, in the scan frame.
        params = FlameParams.from_numpy(
            {k: np.array(gt[k])[None] for k in ("betas", "expression", *POSE_KEYS)}
        )
        with torch.no_grad():
            v = model.layer()(params)["vertices"][0].numpy()
        np.testing.assert_allclose(gt["flame_vertices"], v @ T[:3, :3].T + T[:3, 3], rtol=0, atol=GT_TOL_MM)
        # landmarks3d is the embedding applied to flame_vertices.
        tri = gt["flame_vertices"][model.faces[model.lmk_faces]]
        np.testing.assert_allclose(
            gt["landmarks3d"], np.einsum("lk,lkd->ld", model.lmk_bary, tri), rtol=0, atol=GT_TOL_MM
        )


def test_scan_holds_the_flame_surface_plus_extra_geometry(demo_data):
    for r in _rows(demo_data):
        gt = load_npz(demo_data / "ground_truth" / f"{r['scan_id']}.npz")
        model = make_standin(int(gt["standin_seed"]))
        mesh = trimesh.load(demo_data / r["mesh"], process=False)
        scan_v = np.asarray(mesh.vertices)
        d, _ = cKDTree(scan_v).query(gt["flame_vertices"])
        assert np.mean(d < NOISE_RADIUS_MM) > 0.99  # noisy (0.2 mm) but in place
        assert 0.05 < np.median(d) < 0.6
        true_v = gt["flame_vertices"]
        # Hair above the scalp, shoulders below the neck cut, far more than FLAME alone.
        assert scan_v[:, 1].max() > true_v[:, 1].max() + 5.0
        assert scan_v[:, 1].min() < true_v[:, 1].min() - 50.0
        assert len(scan_v) > model.n_vertices + 1000
        # A mouth interior behind the lips: scan points inside the head near the mouth.
        lm = gt["landmarks3d"]
        mouth_c = 0.5 * (lm[62] + lm[66])
        rel = scan_v - mouth_c
        inside = (
            (np.abs(rel[:, 0]) < 20.0) & (np.abs(rel[:, 1]) < 10.0) & (rel[:, 2] > -35.0) & (rel[:, 2] < -5.0)
        )
        assert inside.sum() >= 10


def test_scan_has_holes(demo_data):
    for r in _rows(demo_data):
        mesh = trimesh.load(demo_data / r["mesh"], process=False)
        mesh.merge_vertices(merge_tex=True, merge_norm=True)  # undo the OBJ's UV-seam splits
        edges = mesh.edges_sorted[group_rows(mesh.edges_sorted, require_count=1)]
        # Intact parts have the mouth slit, the neck cut and the hair shell's rim; holes add more.
        n = len(mesh.vertices)
        graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
        _, label = connected_components(graph, directed=False)
        loops = len(np.unique(label[np.unique(edges)]))
        assert loops >= 3 + N_HOLES - 1


def test_same_seed_gives_identical_bytes(demo_data, tmp_path):
    build_demo(tmp_path / "a", n_scans=2, seed=0)
    build_demo(tmp_path / "b", n_scans=1, seed=1)
    for sid in ("demo000", "demo001"):
        for ext in ("obj", "mtl", "png"):
            rel = f"scans/{sid}/{sid}.{ext}"
            assert (tmp_path / "a" / rel).read_bytes() == (demo_data / rel).read_bytes(), rel
        rel = f"ground_truth/{sid}.npz"
        assert (tmp_path / "a" / rel).read_bytes() == (demo_data / rel).read_bytes(), rel
    assert _rows(tmp_path / "a") == _rows(demo_data)[:2]
    other = tmp_path / "b" / "scans/demo000/demo000.obj"
    assert other.read_bytes() != (demo_data / "scans/demo000/demo000.obj").read_bytes()


@pytest.mark.slow
def test_six_scans_build_fast(tmp_path):
    import time

    t0 = time.perf_counter()
    build_demo(tmp_path, n_scans=6, seed=0)
    assert time.perf_counter() - t0 < 30.0  # ~5 s on an idle machine (brief: < 15 s)
    assert len(_rows(tmp_path)) == 6
