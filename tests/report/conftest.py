"""Fake stage caches for the evaluate / report tests, written through the stage Outputs' ``save``.

A fake cache looks exactly like one the runner writes: manifest rows with real (tiny) OBJ
files, the config's exact stage keys, ``Cache.write`` for outputs and
``Cache.record_failure`` for failures.
"""

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from headprep.cache import Cache
from headprep.geometry.frames import apply, flame_to_train, similarity
from headprep.geometry.mesh_sampling import bary_points, sample_area
from headprep.pipeline.config import load_config
from headprep.pipeline.runner import stage_keys
from headprep.scan.manifest import read_manifest

N_GT = 3000  # scan surface samples per fake scan (evaluate with n_points >= this: no subsampling)


@pytest.fixture(scope="session")
def flame():
    from headprep.flame.standin import make_standin

    return make_standin(0)


@dataclass
class FakeScan:
    """What a fake scan's cached outputs look like."""

    scan_id: str
    blob: int = 0  # extra ground-truth points 0.5 units behind the head (hair / shoulders stand-in)
    fit_rms_mm: float = 2.0
    plausible: bool = True
    flags: tuple[str, ...] = ()
    fail_stage: str | None = None  # record a failure here instead of outputs from here on
    fail_code: str = "E611"
    stages: tuple[str, ...] = ("landmarks", "fit-flame", "sample")
    extra: dict = field(default_factory=dict)
    landmarks_json: dict = field(default_factory=dict)  # merged into the landmarks output.json


def head_points(flame, n: int = N_GT, seed: int = 7) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) area-uniform points on the stand-in template, training frame, and their colours."""
    T = flame_to_train(flame.v_template)
    V = apply(T, flame.v_template)
    fid, bary = sample_area(V, flame.faces, n, np.random.default_rng(seed))
    pts = bary_points(V, flame.faces, fid, bary)
    return pts, np.random.default_rng(seed + 1).random((n, 3))


def gt_points(flame, spec: FakeScan) -> tuple[np.ndarray, np.ndarray]:
    pts, cols = head_points(flame)
    if spec.blob:
        rng = np.random.default_rng(11)
        centre = np.array([0.0, pts[:, 1].mean(), pts[:, 2].min() - 0.5])
        blob = centre + 0.05 * rng.standard_normal((spec.blob, 3))
        pts = np.concatenate([pts, blob])
        cols = np.concatenate([cols, rng.random((spec.blob, 3))])
    return pts, cols


def _picture(h: int, w: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.random((h, w, 3)) * 255).astype(np.uint8)


def _landmarks(sid: str):
    from headprep.stages.landmarks import Output

    return Output(
        scan_id=sid,
        unit="mm",
        view_names=("front",),
        score=np.array([1.5]),
        detected=np.array([True]),
        box_source=np.array([1], np.int8),
        box=np.array([[1, 1, 30, 30]], dtype=np.int64),
        pts2d=np.full((1, 68, 2), 10.0),
        K=np.eye(3)[None],
        c2w=np.eye(4)[None],
        lift_ok=np.ones((1, 68), bool),
        lift_kind=np.ones((1, 68), np.int8),
        lift_points=np.zeros((1, 68, 3)),
        lmk3d=np.zeros((68, 3)),
        valid=np.ones(68, bool),
        spread=np.zeros(68),
        face_ids=np.zeros(68, dtype=np.int64),
        bary=np.tile([1.0, 0.0, 0.0], (68, 1)),
        used=np.ones((68, 1), bool),
        weight=np.ones((68, 1)),
        residual2d=np.zeros((1, 68)),
        view_angle_deg=np.zeros(1),
        reason=("",) * 68,
        qa_sheet=_picture(40, 80, 1),
    )


def _fit(flame, spec: FakeScan):
    from headprep.stages.fit_flame import Output

    z3 = np.zeros(3)
    return Output(
        betas=np.zeros(100),
        expression=np.zeros(50),
        global_orient=z3,
        neck_pose=z3,
        jaw_pose=z3,
        leye_pose=z3,
        reye_pose=z3,
        transl=z3,
        scale=0.001,
        T_scan_to_flame=similarity(0.001, np.eye(3), np.zeros(3)),
        vertices=np.asarray(flame.v_template, dtype=np.float64),
        faces=np.asarray(flame.faces, dtype=np.int64),
        lmk_residual_mm=np.full(68, spec.fit_rms_mm),
        lmk_rms_mm=spec.fit_rms_mm,
        s2m_median_mm=0.4,
        s2m_p90_mm=1.1,
        face_coverage=0.97,
        iterations=(3, 3, 3),
        unit_source="declared",
        flags=spec.flags,
        plausible=spec.plausible,
        qa_image=_picture(48, 96, 2),
    )


def _sample(flame, spec: FakeScan):
    from headprep.stages.sample import Output

    pts, cols = gt_points(flame, spec)
    n_occ, s = 12, 8
    normals = np.tile([0.0, 0.0, 1.0], (len(pts), 1)).astype(np.float32)
    T_f2t = flame_to_train(flame.v_template)
    return Output(
        occ_points=np.zeros((n_occ, 3), np.float32),
        occ_labels=np.zeros(n_occ, np.uint8),
        occ_winding=np.zeros(n_occ, np.float32),
        surf_points=pts.astype(np.float32),
        surf_normals=normals,
        surf_colors=cols.astype(np.float32),
        surf_face_ids=np.zeros(len(pts), np.int64),
        view_rgb=_picture(s, s, 3)[None],
        view_normal=_picture(s, s, 4)[None],
        view_mask=np.ones((1, s, s), bool),
        view_yaw=np.zeros(1),
        view_global_orient=np.zeros((1, 3)),
        T_scan_to_train=T_f2t @ similarity(0.001, np.eye(3), np.zeros(3)),
        T_flame_to_train=T_f2t,
        root_joint=np.zeros(3),
        qa_slice=np.zeros((s, s), np.float32),
        n_near_face=4,
        n_near_rest=4,
        face_region="z_half",
        surface_sampling="vertex",
        color_source="texture",
        orientation_sign=1.0,
        inside_threshold=0.5,
        view_extent=1.0,
    )


def _render_files(sid: str):
    """A render entry's files, as far as the report reads them: output.json, qa_render.png."""
    from headprep.artifacts import write_json
    from headprep.imaging.qa import write_png

    def fill(d: Path) -> None:
        names = ["yaw-30", "yaw+0", "yaw+30"]
        meta = {"scan_id": sid, "unit": "mm", "up": "+y", "forward": "+z", "axes_source": "manifest",
                "backend": "embree", "view_names": names, "color_source": "texture", "n_vertices": 8,
                "n_faces": 12}  # fmt: skip
        write_json(d / "output.json", meta)
        write_png(d / "qa_render.png", _picture(32, 48, 5))

    return fill


def _with_json(save, extra: dict):
    """``save(dir)`` and then ``extra`` merged into the ``output.json`` it wrote."""
    from headprep.artifacts import read_json, write_json

    def fill(d: Path) -> None:
        save(d)
        if extra:
            write_json(d / "output.json", read_json(d / "output.json") | extra)

    return fill


def make_fake_cache(root: Path, flame, specs: list[FakeScan]):
    """Write a manifest, tiny scan files and the cached outputs / failures; returns
    (cfg, manifest, cache_root)."""
    import trimesh

    root.mkdir(parents=True, exist_ok=True)
    lines = ["scan_id,mesh,unit,split,up,forward"]
    for k, spec in enumerate(specs):
        d = root / "scans" / spec.scan_id
        d.mkdir(parents=True, exist_ok=True)
        trimesh.creation.box(extents=(1.0 + k, 1.0, 1.0)).export(d / f"{spec.scan_id}.obj")
        lines.append(f"{spec.scan_id},scans/{spec.scan_id}/{spec.scan_id}.obj,mm,test,+y,+z")
    (root / "manifest.csv").write_text("\n".join(lines) + "\n")
    cfg = load_config(None)
    manifest = read_manifest(root / "manifest.csv")
    cache_root = root / "cache"
    cache = Cache(cache_root)
    builders = {
        "render": lambda s: _render_files(s.scan_id),
        "landmarks": lambda s: _with_json(_landmarks(s.scan_id).save, s.landmarks_json),
        "fit-flame": lambda s: _fit(flame, s).save,
        "sample": lambda s: _sample(flame, s).save,
    }
    rows = {r.scan_id: r for r in manifest.rows}
    for spec in specs:
        row = rows[spec.scan_id]
        keys = stage_keys("sample", row, cfg, manifest.root)
        for stage in spec.stages:
            if stage == spec.fail_stage:
                err = {"code": spec.fail_code, "message": f"scan {spec.scan_id!r}: no view has a face",
                       "hint": "check qa_render.png; is the scan a head?"}  # fmt: skip
                cache.record_failure(stage, spec.scan_id, keys[stage], err)
                break
            cache.write(stage, spec.scan_id, keys[stage], builders[stage](spec), {"warnings": []})
    return cfg, manifest, cache_root


@pytest.fixture
def fake_run(tmp_path, flame):
    """Three scans (s0 clean, s1 flagged and implausible, s2 failed at landmarks after a
    render), an evaluation with a fit-scan result for s0, and a training run folder; returns
    (cfg, manifest, cache_root, runs folder)."""
    from PIL import Image

    from headprep.artifacts import save_npz
    from headprep.infer.eval_tables import write_tables
    from headprep.infer.evaluate import EvalSettings, evaluate
    from headprep.pipeline.runner import select_rows

    specs = [
        FakeScan("s0"),
        FakeScan("s1", fit_rms_mm=12.0, plausible=False, flags=("landmark RMS 12.0 mm > 8.0",)),
        FakeScan("s2", fail_stage="landmarks", fail_code="E611", stages=("render", "landmarks")),
    ]
    cfg, manifest, cache_root = make_fake_cache(tmp_path / "data", flame, specs)
    recon = tmp_path / "recon" / "s0"  # a fit-scan result for s0: points + its picture
    recon.mkdir(parents=True)
    pts, cols = gt_points(flame, specs[0])
    save_npz(recon / "recon.npz", {"points": pts + 0.01, "colors": cols})
    Image.fromarray(np.full((16, 32, 3), 90, np.uint8)).save(recon / "posed_front.png")
    rows = select_rows(manifest)
    res = evaluate(cfg, manifest, cache_root, rows, EvalSettings(n_points=N_GT), recon.parent, flame)
    write_tables(res, cache_root / "evaluation")
    run = tmp_path / "runs" / "20260101-000000"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "last.pt").write_bytes(b"x" * 1000)
    (run / "config.toml").write_text('name = "tiny"\n')
    lines = ["step,epoch,loss,occ,iou"] + [
        f"{s},{s // 10},{1.0 / (s + 1)},{0.5 / (s + 1)},{s / 50}" for s in range(50)
    ]
    (run / "metrics.csv").write_text("\n".join(lines) + "\n")
    (run / "generate").mkdir()
    Image.fromarray(np.full((20, 30, 3), 200, np.uint8)).save(run / "generate" / "head_000.png")
    return cfg, manifest, cache_root, tmp_path / "runs"
