"""fit-flame on the demo scans (hair, shoulders, mouth interior, noise, holes): recovery of
the true FLAME mesh, unit and pose invariance, seeding.

Landmarks are the ground-truth 3D landmarks plus 2 mm noise with a third of the inner 51
marked invalid and moved 40 mm (test_fit_detector.py runs the real render + dlib path).
"""

import numpy as np
import torch
from conftest import Landmarks, face_errors, noisy_landmarks, run_fit
from scipy.spatial.transform import Rotation

from headprep.geometry.frames import apply, similarity
from headprep.scan.load import Scan
from headprep.stages import fit_flame as ff

# the acceptance figures (mm, FLAME face region, fitted vs true mesh, scan frame)
RECOVERY_MEDIAN_MM = 1.5
RECOVERY_P95_MM = 4.0
INVARIANCE_MEDIAN_MM = 0.5


def test_recovers_the_true_flame_mesh(demo, fits, standin):
    for i, ((scan, gt), out) in enumerate(zip(demo, fits)):
        err = face_errors(out, gt["flame_vertices"], standin)
        med, p95 = np.median(err), np.percentile(err, 95)
        print(
            f"{scan.scan_id}: face median {med:.3f} mm, p95 {p95:.3f} mm, lmk {out.lmk_rms_mm:.2f} mm, "
            f"s2m {out.s2m_median_mm:.3f}/{out.s2m_p90_mm:.3f} mm, it {out.iterations}, flags {out.flags}"
        )
        assert med <= RECOVERY_MEDIAN_MM and p95 <= RECOVERY_P95_MM
        assert out.plausible and out.unit_source == "declared"
        assert out.s2m_median_mm < 1.0 and out.face_coverage > 0.8
        lm = noisy_landmarks(gt["landmarks3d"], i)
        assert np.isnan(out.lmk_residual_mm[~lm.valid]).all()
        assert np.isfinite(out.lmk_residual_mm[lm.valid]).all()
        # FlameLayer(params) reproduces the stored mesh; T maps the scan onto it

        with torch.no_grad():
            v = standin.layer()(out.params())["vertices"][0].numpy()
        np.testing.assert_allclose(v, out.vertices, rtol=0, atol=1e-9)


def test_same_scan_in_metres_and_moved_gives_the_same_fit(demo, fits, standin):
    scan, gt = demo[0]
    lm = noisy_landmarks(gt["landmarks3d"], 0)
    base = fits[0].vertices_in_scan()
    in_m = Scan(scan.scan_id, scan.vertices / 1000.0, scan.faces, unit="m")
    out_m = run_fit(in_m, Landmarks(lm.lmk3d / 1000.0, lm.valid, lm.spread / 1000.0), standin)
    err = np.linalg.norm(out_m.vertices_in_scan() * 1000.0 - base, axis=1)
    assert np.median(err) <= INVARIANCE_MEDIAN_MM
    rng = np.random.default_rng(7)
    M = similarity(1.0, Rotation.random(random_state=7).as_matrix(), rng.normal(size=3) * 300.0)
    moved = Scan(scan.scan_id, apply(M, scan.vertices), scan.faces, unit="mm")
    out_r = run_fit(moved, Landmarks(apply(M, lm.lmk3d), lm.valid, lm.spread), standin)
    err = np.linalg.norm(apply(np.linalg.inv(M), out_r.vertices_in_scan()) - base, axis=1)
    assert np.median(err) <= INVARIANCE_MEDIAN_MM


def test_wrong_and_unknown_units(demo, fits, standin):
    scan, gt = demo[0]
    lm = noisy_landmarks(gt["landmarks3d"], 0)
    wrong = Scan(scan.scan_id, scan.vertices, scan.faces, unit="m")  # millimetres declared as metres
    out = run_fit(wrong, lm, standin)
    assert out.unit_source == "corrected:mm" and "unit_corrected:mm" in out.flags
    np.testing.assert_allclose(out.vertices, fits[0].vertices, rtol=0, atol=1e-6)
    k = 1.0 / 250.0  # an arbitrary unit (no common one within 35 %): the scale is estimated, free in the fit
    odd = Scan(scan.scan_id, scan.vertices * k, scan.faces, unit="mm")
    out = run_fit(odd, Landmarks(lm.lmk3d * k, lm.valid, lm.spread * k), standin)
    assert out.unit_source == "estimated" and "scale_estimated" in out.flags
    err = face_errors(out, gt["flame_vertices"] * k, standin) / k
    assert np.median(err) <= RECOVERY_MEDIAN_MM and np.percentile(err, 95) <= RECOVERY_P95_MM


def test_same_seed_same_fit_different_seed_different_samples(demo, standin):
    scan, gt = demo[0]
    lm = noisy_landmarks(gt["landmarks3d"], 0)
    quick = ff.Config(iterations=(2, 3, 3, 1), n_samples=4000, qa_size=0)
    a, b = run_fit(scan, lm, standin, quick, seed=3), run_fit(scan, lm, standin, quick, seed=3)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    c = run_fit(scan, lm, standin, quick, seed=4)
    assert not np.array_equal(c.vertices, a.vertices)
