"""fit-flame on bad input (outlier landmarks, too few landmarks, non-heads, NaN, divergence),
the artifact round trip and the GANHead export of a real fit."""

import dataclasses

import numpy as np
import pytest
import trimesh
from conftest import Landmarks, face_errors, noisy_landmarks, run_fit

from headprep.errors import StageError
from headprep.fit import optimize
from headprep.fit.ganhead_params import from_ganhead, load_ganhead_pkl, save_ganhead_pkl, to_ganhead
from headprep.scan.load import Scan
from headprep.stages import fit_flame as ff

RECOVERY_MEDIAN_MM = 1.5
RECOVERY_P95_MM = 4.0


def test_outlier_landmarks_marked_valid_are_trimmed(demo, standin):
    scan, gt = demo[1]
    lm = noisy_landmarks(gt["landmarks3d"], 1)
    outliers = Landmarks(lm.lmk3d, np.ones(68, dtype=bool), lm.spread)  # the moved third stays "valid"
    out = run_fit(scan, outliers, standin)
    err = face_errors(out, gt["flame_vertices"], standin)
    assert np.median(err) <= RECOVERY_MEDIAN_MM and np.percentile(err, 95) <= RECOVERY_P95_MM
    moved = ~lm.valid
    assert (out.lmk_residual_mm[moved] > 20.0).all()  # reported, but trimmed from the fit


def test_too_few_landmarks_and_non_heads_fail_with_codes(demo, standin):
    scan, gt = demo[0]
    lm = noisy_landmarks(gt["landmarks3d"], 0)
    few = lm.valid.copy()
    few[17 + np.arange(40)] = False
    with pytest.raises(StageError, match=scan.scan_id) as e:
        run_fit(scan, Landmarks(lm.lmk3d, few, lm.spread), standin)
    assert e.value.code == "E621"
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=100.0)
    ball = Scan("ball", np.asarray(sphere.vertices), np.asarray(sphere.faces, dtype=np.int64), unit="mm")
    rng = np.random.default_rng(0)
    d = rng.normal(size=(68, 3))
    on_ball = 100.0 * d / np.linalg.norm(d, axis=1, keepdims=True)
    with pytest.raises(StageError, match="ball") as e:
        run_fit(ball, Landmarks(on_ball, np.ones(68, dtype=bool), np.zeros(68)), standin)
    assert e.value.code == "E622"
    # a face's landmarks on a scan with no surface near them
    far = Scan("far", np.asarray(sphere.vertices) + [0.0, 0.0, -2000.0], np.asarray(sphere.faces), unit="mm")
    with pytest.raises(StageError, match="far") as e:
        run_fit(far, Landmarks(gt["landmarks3d"], np.ones(68, dtype=bool), np.zeros(68)), standin)
    assert e.value.code == "E624"


def test_nan_and_divergence_are_caught(demo, standin, monkeypatch):
    scan, gt = demo[0]
    lm = noisy_landmarks(gt["landmarks3d"], 0)
    verts = scan.vertices.copy()
    verts[::97] = np.nan
    with pytest.raises(StageError, match=scan.scan_id) as e:
        run_fit(Scan(scan.scan_id, verts, scan.faces, unit="mm"), lm, standin)
    assert e.value.code == "E623"
    # a solver that blows up mid-fit (NaN after a few Jacobians) is caught, no Output returned
    calls = {"n": 0}
    real = optimize.Problem.normal_equations

    def exploding(self, x, active):
        calls["n"] += 1
        verts, H, g = real(self, x, active)
        return verts, H * (np.nan if calls["n"] > 3 else 1.0), g

    monkeypatch.setattr(optimize.Problem, "normal_equations", exploding)
    with pytest.raises(StageError, match="diverged") as e:
        run_fit(scan, lm, standin)
    assert e.value.code == "E623" and calls["n"] == 4
    monkeypatch.undo()
    # a configuration that drives the parameters out of bounds
    with pytest.raises(StageError) as e:
        run_fit(scan, lm, standin, ff.Config(max_abs_param=1e-3, iterations=(2, 2, 2, 2)))
    assert e.value.code == "E623"


def test_save_load_round_trip(demo, fits, standin, tmp_path):
    scan, _ = demo[0]
    out = fits[0]
    out.save(tmp_path)
    assert {p.name for p in tmp_path.iterdir()} == {
        "artifact.npz",
        "output.json",
        "fitted_flame.ply",
        "fitted_scan.ply",
        "qa_fit.png",
    }
    back = ff.Output.load(tmp_path)
    for f in dataclasses.fields(out):
        a, b = getattr(out, f.name), getattr(back, f.name)
        if isinstance(a, np.ndarray):
            np.testing.assert_array_equal(b, a)
        else:
            assert b == a or (a != a and b != b), f.name  # NaN == NaN here
    # the PLYs hold float32 vertices (viewing copies; the npz keeps float64)
    ply = trimesh.load(tmp_path / "fitted_scan.ply", process=False)
    np.testing.assert_allclose(ply.vertices, out.vertices_in_scan(), rtol=0, atol=1e-6 * scan.extent)
    np.testing.assert_array_equal(ply.faces, out.faces)
    ply = trimesh.load(tmp_path / "fitted_flame.ply", process=False)
    np.testing.assert_allclose(ply.vertices, out.vertices, rtol=0, atol=1e-7)
    other = tmp_path / "again"
    other.mkdir()
    back.save(other)
    assert (other / "artifact.npz").read_bytes() == (tmp_path / "artifact.npz").read_bytes()


def test_ganhead_export_of_a_fit(demo, fits, standin, tmp_path):
    scan, _ = demo[0]
    fits[0].save(tmp_path)
    loaded = ff.Output.load(tmp_path)  # read-only arrays, as the runner hands them on
    d = to_ganhead(loaded, standin, scan)
    save_ganhead_pkl(tmp_path / f"{scan.scan_id}_flame.pkl", d)
    got = from_ganhead(load_ganhead_pkl(tmp_path / f"{scan.scan_id}_flame.pkl"), standin, scan)
    np.testing.assert_allclose(got, fits[0].vertices_in_scan(), rtol=0, atol=1e-5 * scan.extent)
