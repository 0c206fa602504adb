"""fit-flame on landmarks from the real detector path: render -> dlib 68 -> lift -> fit."""

import numpy as np
import pytest

from headprep.artifacts import load_npz
from headprep.flame.standin import make_standin
from headprep.scan.load import read_scan
from headprep.stages import fit_flame as ff
from headprep.stages import landmarks, render

RECOVERY_MEDIAN_MM = 1.5
RECOVERY_P95_MM = 4.0


@pytest.fixture(scope="module")
def flame():
    return make_standin(0)


@pytest.mark.slow  # about 20 s: three renders + dlib + fits
def test_fit_from_detected_landmarks_recovers_the_true_mesh(demo_data, flame):
    face = flame.masks["face"]
    for gt_path in sorted((demo_data / "ground_truth").glob("*.npz")):
        sid = gt_path.stem
        gt = load_npz(gt_path)
        scan = read_scan(
            demo_data / "scans" / sid / f"{sid}.obj", scan_id=sid, unit="mm", up="+y", forward="+z"
        )
        rng = np.random.default_rng(0)
        views = render.run(render.Config(), {}, scan, rng=rng)
        lm = landmarks.run(landmarks.Config(), {"render": views}, scan, rng=rng)
        assert lm.valid[17:].sum() >= ff.Config().min_landmarks
        out = ff.run(ff.Config(), {"landmarks": lm}, scan, rng=np.random.default_rng(0), flame=flame)
        err = np.linalg.norm(out.vertices_in_scan()[face] - gt["flame_vertices"][face], axis=1)
        med, p95 = np.median(err), np.percentile(err, 95)
        print(
            f"{sid}: detected {int(lm.valid.sum())} landmarks; fit face median {med:.3f} mm, "
            f"p95 {p95:.3f} mm, "
            f"lmk rms {out.lmk_rms_mm:.2f} mm, s2m {out.s2m_median_mm:.3f}/{out.s2m_p90_mm:.3f} mm"
        )
        assert med <= RECOVERY_MEDIAN_MM and p95 <= RECOVERY_P95_MM
        assert out.plausible
