"""``headprep evaluate`` on fake caches whose answers are known."""

import csv
import json

import numpy as np
from conftest import N_GT, FakeScan, gt_points, make_fake_cache
from typer.testing import CliRunner

from headprep.cli import app
from headprep.geometry.frames import apply, flame_to_train
from headprep.geometry.mesh_sampling import face_areas_normals
from headprep.infer.eval_tables import write_tables
from headprep.infer.evaluate import METHOD_FLAME, METHOD_MODEL, EvalSettings, evaluate
from headprep.pipeline.runner import select_rows
from headprep.tolerances import TOL

SETTINGS = EvalSettings(n_points=N_GT)


def _run(tmp_path, flame, specs, recon_dir=None, settings=SETTINGS):
    cfg, manifest, cache_root = make_fake_cache(tmp_path, flame, specs)
    return evaluate(cfg, manifest, cache_root, select_rows(manifest), settings, recon_dir, flame)


def _by_method(result, sid):
    return {r["method"]: r for r in result.per_scan if r["scan_id"] == sid}


def test_flame_row_on_its_own_surface(tmp_path, flame):
    """Ground truth sampled on the fitted FLAME surface itself: the FLAME row is at the
    sampling floor, F ~ 100, colour not applicable; a scan without outputs is skipped."""
    res = _run(tmp_path, flame, [FakeScan("s0"), FakeScan("s1", fail_stage="landmarks")])
    m = res.means[METHOD_FLAME]
    assert res.n_scans == {METHOD_FLAME: 1}
    # Two independent uniform samplings of density rho = N / area (2D Poisson): mean nearest-
    # neighbour distance 1 / (2 sqrt(rho)), P(d >= tau) = exp(-rho pi tau^2).
    V = apply(flame_to_train(flame.v_template), flame.v_template)
    rho = N_GT / face_areas_normals(V, flame.faces)[0].sum()  # area 5.5 units^2 -> floor 0.021
    floor, f_expect = 0.5 / np.sqrt(rho), 100 * (1 - np.exp(-rho * np.pi * SETTINGS.threshold**2))
    np.testing.assert_allclose([m["cd_full"], m["cd_face"]], floor, rtol=0.15, atol=0)
    np.testing.assert_allclose([m["fscore_full"], m["fscore_face"]], f_expect, rtol=0, atol=1.0)
    assert np.isnan(m["color_full"]) and np.isnan(m["color_face"])
    assert [s["scan_id"] for s in res.skipped] == ["s1"]
    assert any("GANHead row skipped" in n for n in res.notes)


def test_far_blob_changes_only_full_recall(tmp_path, flame):
    """Adding K ground-truth points far from FLAME (hair / shoulders) leaves the face region
    and the precision untouched and scales the recall by N / (N + K) exactly."""
    k = 1000
    st = EvalSettings(n_points=N_GT + k)  # no subsampling, the same FLAME samples in both runs
    a = _by_method(_run(tmp_path / "a", flame, [FakeScan("s0")], settings=st), "s0")[METHOD_FLAME]
    b = _by_method(_run(tmp_path / "b", flame, [FakeScan("s0", blob=k)], settings=st), "s0")[METHOD_FLAME]
    no_colour = lambda d: {k: v for k, v in d.items() if k != "color"}  # noqa: E731 (NaN != NaN)
    assert no_colour(a["face"]) == no_colour(b["face"]) and np.isnan(b["face"]["color"])
    np.testing.assert_allclose(b["full"]["accuracy"], a["full"]["accuracy"], rtol=0, atol=TOL.f64)
    np.testing.assert_allclose(b["full"]["precision"], a["full"]["precision"], rtol=0, atol=TOL.f64)
    np.testing.assert_allclose(
        b["full"]["recall"], a["full"]["recall"] * N_GT / (N_GT + k), rtol=0, atol=TOL.f64
    )
    p, r = b["full"]["precision"], b["full"]["recall"]
    np.testing.assert_allclose(b["full"]["fscore"], 2 * p * r / (p + r), rtol=0, atol=TOL.f64)
    assert b["full"]["completeness"] > a["full"]["completeness"] + 0.4 * k / (N_GT + k)  # blob >= ~0.45 away
    assert b["face"]["n_gt"] == a["face"]["n_gt"] > 0 and b["full"]["n_gt"] == N_GT + k


def test_model_row_from_reconstruction_files(tmp_path, flame):
    """A reconstruction equal to the ground truth scores 0 / 100 / 0; a scan without one is skipped."""
    from headprep.artifacts import save_npz

    specs = [FakeScan("s0", blob=200), FakeScan("s1")]
    recon = tmp_path / "recon"
    (recon / "s0").mkdir(parents=True)
    pts, cols = gt_points(flame, specs[0])
    cols = cols.astype(np.float16)  # the truth's colours as the sample stage stores them (float16)
    save_npz(
        recon / "s0" / "recon.npz", {"points": pts.astype(np.float32), "colors": cols.astype(np.float32)}
    )
    res = _run(tmp_path / "c", flame, specs, recon, EvalSettings(n_points=N_GT + 200))  # no subsampling
    g = res.means[METHOD_MODEL]
    # means over the scans every method has (s0); FLAME's s1 stays in the per-scan values
    assert res.n_scans == {METHOD_FLAME: 1, METHOD_MODEL: 1}
    assert any("FLAME: means over the 1 scans" in n and "s1" in n for n in res.notes)
    assert sorted((r["scan_id"], r["method"]) for r in res.per_scan) == [
        ("s0", METHOD_FLAME), ("s0", METHOD_MODEL), ("s1", METHOD_FLAME)]  # fmt: skip
    np.testing.assert_allclose(
        [g["cd_full"], g["cd_face"], g["color_full"], g["color_face"]], 0.0, rtol=0, atol=TOL.f64
    )
    assert g["fscore_full"] == 100.0 and g["fscore_face"] == 100.0
    assert [(s["scan_id"], s["method"]) for s in res.skipped] == [("s1", METHOD_MODEL)]

    paths = write_tables(res, tmp_path / "out")
    with paths["csv"].open() as fh:
        rows = {r["method"]: r for r in csv.DictReader(fh)}
    assert list(rows) == [METHOD_FLAME, METHOD_MODEL]
    assert rows[METHOD_FLAME]["color_full"] == "--" and rows[METHOD_MODEL]["color_full"] == "0.0000"
    assert rows[METHOD_MODEL]["fscore_face"] == "100.000" and rows[METHOD_FLAME]["n_scans"] == "1"
    data = json.loads(paths["json"].read_text())
    assert data["means"][METHOD_FLAME]["color_full"] is None
    assert [r[:2] for r in data["paper_rows"]] == [["Full avatar", "FLAME"], ["Full avatar", "GANHead"],
                                                   ["Face", "FLAME"], ["Face", "GANHead"]]  # fmt: skip
    assert "8.33 mm" in data["units"]["fscore"]


def test_evaluate_cli_table_and_no_outputs_error(tmp_path, flame):
    cfg, manifest, cache_root = make_fake_cache(tmp_path, flame, [FakeScan("s0")])
    runner = CliRunner()
    args = ["evaluate", "--manifest", str(manifest.path), "--cache", str(cache_root), "--points", str(N_GT)]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "Full avatar" in res.output and "FLAME" in res.output and "GANHead row skipped" in res.output
    assert (cache_root / "evaluation" / "evaluation.csv").is_file()
    res = runner.invoke(app, [*args[:3], "--cache", str(tmp_path / "empty")])
    assert res.exit_code == 1 and "[E751]" in res.output
    res = runner.invoke(app, [*args, "--face-rule", "nose"])
    assert res.exit_code == 2 and "[E902]" in res.output


def test_model_row_from_fit_scan_meshes(tmp_path, flame):
    """fit-scan's posed.ply is read (never canonical.ply); a one-colour mesh has no colour distance."""
    import trimesh

    V = apply(flame_to_train(flame.v_template), flame.v_template)
    recon = tmp_path / "recon"
    for sid, grey in (("s0", False), ("s1", True)):
        (recon / sid).mkdir(parents=True)
        rgb = (
            np.full((len(V), 4), 180, np.uint8)
            if grey
            else np.random.default_rng(0).integers(0, 256, (len(V), 4))
        )
        posed = trimesh.Trimesh(V, flame.faces, vertex_colors=rgb.astype(np.uint8), process=False)
        (recon / sid / "posed.ply").write_bytes(trimesh.exchange.ply.export_ply(posed))
        far = trimesh.Trimesh(V + 5.0, flame.faces, process=False)  # would fail every threshold
        (recon / sid / "canonical.ply").write_bytes(trimesh.exchange.ply.export_ply(far))
    res = _run(tmp_path / "d", flame, [FakeScan("s0"), FakeScan("s1")], recon)
    rows = {r["scan_id"]: r for r in res.per_scan if r["method"] == METHOD_MODEL}
    for sid in ("s0", "s1"):  # the same surface as the ground truth: at the sampling floor
        assert rows[sid]["full"]["chamfer"] < 0.03 and rows[sid]["full"]["fscore"] > 95.0
    assert np.isfinite(rows["s0"]["full"]["color"]) and np.isnan(rows["s1"]["full"]["color"])
