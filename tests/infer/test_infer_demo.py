"""Issue 7, "must show" on the demo data: the README demo end to end (shortened), and what its
tiny model gives: generated heads, jaw animation, fit-scan against the FLAME baseline.

The module fixture runs :func:`headprep.demo.run.run_demo` once (3 scans, the last held
out, tiny GANHead trained ``TRAIN_STEPS`` + ``STAGE2_STEPS`` steps, marching cubes at
``RESOLUTION`` cells, fit-scan ``FIT_STEPS`` steps): the same commands ``headprep demo``
runs, shortened. Slow (minutes on one CPU): marked ``slow``, run in CI.

Units: meshes are in the training frame (FLAME6 = 6 x FLAME metres), so 1 unit =
1000 / 6 mm (``MM_PER_UNIT``).

Size reference (``SIZE_RTOL``): the training heads are the training scans' occupancy
surfaces, i.e. the ``sample`` stage's ``surf_points`` (the scan surface in the training
frame the occupancy labels come from), of the scans with split ``train``.
"""

import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from rich.console import Console
from scipy.spatial import cKDTree

from headprep.artifacts import load_npz
from headprep.demo.run import run_demo
from headprep.infer.animate import animate_meshes
from headprep.infer.avatars import load_model, training_avatar
from headprep.model.config import MeshConfig
from headprep.scan.manifest import read_manifest

pytestmark = pytest.mark.slow

TRAIN_STEPS = 400  # the skinning net localises the jaw after ~400 tiny-model steps (200: scalp 1.75 mm)
STAGE2_STEPS = 20
RESOLUTION = 96
FIT_STEPS = 60
MM_PER_UNIT = 1000.0 / 6.0
SIZE_RTOL = 0.20  # generated bounding-box diagonal vs the mean training head's
MAIN_COMPONENT = 0.99  # fraction of faces in the largest connected component
JAW = 0.25  # rad about x, opened from closed (0)
SCALP_MAX_MM = 1.0
CHIN_MIN_MM = 2.0
MATCH_UNITS = 0.05  # FLAME vertex -> nearest avatar vertex within this (8.3 mm), else unmatched


@dataclass
class Demo:
    out: Path
    code: int
    log: str
    run2: Path  # the stage-2 run folder (checkpoints, generated, animated)


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Demo:
    out = tmp_path_factory.mktemp("issue7") / "demo"
    console = Console(file=io.StringIO(), width=120)
    code = run_demo(
        out,
        n_scans=3,
        seed=0,
        workers=1,
        build_only=False,
        console=console,
        train_steps=TRAIN_STEPS,
        stage2_steps=STAGE2_STEPS,
        resolution=RESOLUTION,
        fit_steps=FIT_STEPS,
    )
    runs = [p for p in (out / "runs").glob("*") if (p / "generated").is_dir()]
    return Demo(out, code, console.file.getvalue(), runs[0] if runs else out / "runs" / "missing")


def _rows(demo: Demo, split: str):
    return [r for r in read_manifest(demo.out / "manifest.csv").sorted_rows() if r.split == split]


def _artifact(demo: Demo, stage: str, scan_id: str) -> dict:
    (path,) = (demo.out / "cache" / stage / scan_id).glob("*/artifact.npz")
    return load_npz(path)


def test_demo_runs_end_to_end_and_reports_every_scan(demo):
    assert demo.code == 0, demo.log[-3000:]
    html = (demo.out / "report.html").read_text()
    ids = [r.scan_id for r in read_manifest(demo.out / "manifest.csv").sorted_rows()]
    assert len(ids) == 3
    for sid in ids:
        assert sid in html, sid


def test_generated_meshes_are_watertight_single_heads_of_training_size(demo):
    train = [_artifact(demo, "sample", r.scan_id)["surf_points"] for r in _rows(demo, "train")]
    ref = np.mean([np.linalg.norm(p.max(0) - p.min(0)) for p in train])
    meshes = sorted((demo.run2 / "generated").glob("*/mesh.ply"))
    assert len(meshes) == 2
    for path in meshes:
        m = trimesh.load(path, process=False)
        parts = sorted((len(c.faces) for c in m.split(only_watertight=False)), reverse=True)
        diag = float(np.linalg.norm(m.bounds[1] - m.bounds[0]))
        print(
            f"{path.parent.name}: watertight {m.is_watertight}, components {parts[:3]}, "
            f"diagonal {diag:.3f} vs training {ref:.3f} units ({diag / ref - 1:+.1%})"
        )
        assert m.is_watertight
        assert parts[0] >= MAIN_COMPONENT * len(m.faces)
        assert abs(diag / ref - 1.0) <= SIZE_RTOL


def _nearest(avatar_vertices: np.ndarray, flame_vertices: np.ndarray) -> np.ndarray:
    """Avatar vertex ids nearest to the FLAME vertices that have one within ``MATCH_UNITS``."""
    d, idx = cKDTree(avatar_vertices).query(flame_vertices)
    return np.unique(idx[d < MATCH_UNITS])


def test_opening_the_jaw_moves_the_chin_and_not_the_scalp(demo):
    lm = load_model(demo.run2 / "checkpoints" / "last.pt", device="cpu")
    av = training_avatar(lm, _rows(demo, "train")[0].scan_id)
    mesh_cfg = MeshConfig(resolution=RESOLUTION)
    closed, opened = animate_meshes(lm, av, [{}, {"jaw_pose": np.array([JAW, 0.0, 0.0])}], mesh_cfg)
    f6 = lm.model.coarse.flame6
    with torch.no_grad():  # FLAME6 mesh of the avatar's identity, jaw closed as ``closed``
        p = f6.canonical_params(torch.as_tensor(av.betas, dtype=f6.dtype)[None])
        p.jaw_pose[:] = 0.0
        flame_closed = f6.posed(p)["vertices"][0].double().cpu().numpy()
    flame = lm.flame
    scalp = _nearest(closed.vertices, flame_closed[flame.region_vertices("scalp")])
    jaw_bone = np.flatnonzero(flame.weights[:, 2] > 0.9)
    chin_ids = np.intersect1d(jaw_bone, flame.region_vertices("face"))
    chin = _nearest(closed.vertices, flame_closed[chin_ids])
    move = np.linalg.norm(opened.vertices - closed.vertices, axis=1) * MM_PER_UNIT
    dy = (opened.vertices[chin, 1] - closed.vertices[chin, 1]) * MM_PER_UNIT
    print(
        f"jaw {JAW} rad: chin ({len(chin)} vertices) moves mean {move[chin].mean():.2f} mm "
        f"(max {move[chin].max():.2f}, mean dy {dy.mean():.2f}); scalp ({len(scalp)} vertices) max "
        f"{move[scalp].max():.3f} mm, mean {move[scalp].mean():.3f} mm"
    )
    assert len(scalp) > 20 and len(chin) > 20
    assert move[scalp].max() < SCALP_MAX_MM
    assert move[chin].mean() > CHIN_MIN_MM and dy.mean() < 0.0


def test_fit_scan_beats_flame_on_full_avatar_chamfer(demo):
    ev = json.loads((demo.out / "cache" / "evaluation" / "evaluation.json").read_text())
    (test_id,) = [r.scan_id for r in _rows(demo, "test")]
    cd = {r["method"]: r["full"]["chamfer"] for r in ev["per_scan"] if r["scan_id"] == test_id}
    print(f"{test_id}: full-avatar Chamfer (x1e-2 units) GANHead {cd.get('GANHead')} vs FLAME {cd['FLAME']}")
    assert "GANHead" in cd
    assert cd["GANHead"] < cd["FLAME"]
