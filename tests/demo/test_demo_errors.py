"""The demo's errors against the truth count only landmarks marked valid (an invalid one is
stored as 0); a demo of fewer than 3 scans holds none out and says so."""

import numpy as np

from headprep.demo.run import _hold_out_last, landmark_errors
from headprep.scan.manifest import ScanRow, read_manifest, write_manifest


def test_invalid_landmarks_do_not_count():
    rng = np.random.default_rng(0)
    truth = rng.normal(size=(68, 3)) * 30.0
    truth[36], truth[45] = [-45.0, 0.0, 0.0], [45.0, 0.0, 0.0]  # IOD 90
    pred = truth + np.array([0.9, 0.0, 0.0])  # every point 1 % IOD off
    valid = np.ones(68, bool)
    valid[:5] = False
    pred[:5] = 0.0  # stored as 0: would be ~30-60 % IOD if counted
    e = landmark_errors(pred, truth, valid)
    np.testing.assert_allclose(e["lmk_jaw_median_pct_iod"], 1.0, rtol=0, atol=1e-9)
    np.testing.assert_allclose(e["lmk_inner51_median_pct_iod"], 1.0, rtol=0, atol=1e-9)
    assert e["lmk_jaw_valid"] == 12
    valid[:17] = False
    e = landmark_errors(pred, truth, valid)
    assert np.isnan(e["lmk_jaw_median_pct_iod"]) and e["lmk_jaw_valid"] == 0


def test_two_scans_hold_none_out(tmp_path):
    rows = [ScanRow(scan_id=f"demo{i:03d}", mesh=f"scans/demo{i:03d}.obj", unit="mm") for i in range(2)]
    path = tmp_path / "manifest.csv"
    write_manifest(rows, path)
    assert _hold_out_last(path) is False
    assert {r.split for r in read_manifest(path).sorted_rows()} == {"train"}
    write_manifest([*rows, ScanRow(scan_id="demo002", mesh="scans/demo002.obj", unit="mm")], path)
    assert _hold_out_last(path) is True
    assert [r.split for r in read_manifest(path).sorted_rows()] == ["train", "train", "test"]
