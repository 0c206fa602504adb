"""Issue 12 item 2: ``unit = "auto"``. One demo scan saved in mm, cm, m and at an arbitrary
scale (x0.0173 of the mm file), all declared ``auto`` in one manifest, plus the mm file
declared ``m``; run through render -> landmarks -> fit-flame with the stand-in FLAME.

Bounds (issue 12): the unit found for mm/cm/m is the true one and the fitted FLAME vertices
agree within 0.5 mm (median over the FLAME face, FLAME frame); the arbitrary copy's
estimated scale is within 10 % of the truth, it has no shape flag, and its fitted shape
matches the mm fit up to a similarity within 0.5 mm (median over the face).
"""

import csv
import json
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from headprep.cli import app
from headprep.fit.align import umeyama

SCALE_ODD = 0.0173  # the arbitrary copy: 1 file unit = 1 / 0.0173 mm
SAME_FIT_MEDIAN_MM = 0.5
SCALE_RTOL = 0.10
SID = "demo000"

pytestmark = pytest.mark.slow


def _scaled_copy(src_dir, dst_dir, name, k):
    """The demo OBJ with every vertex line scaled by ``k`` (same MTL and texture)."""
    dst_dir.mkdir(parents=True)
    for p in src_dir.iterdir():
        if p.suffix != ".obj":
            shutil.copy(p, dst_dir / p.name)
    lines = []
    for line in (src_dir / f"{SID}.obj").read_text().splitlines():
        if line.startswith("v "):
            x = [float(t) * k for t in line.split()[1:4]]
            line = "v " + " ".join(repr(c) for c in x)
        lines.append(line)
    (dst_dir / f"{name}.obj").write_text("\n".join(lines) + "\n")
    return f"{dst_dir.name}/{name}.obj"


@pytest.fixture(scope="module")
def unit_run(demo_data, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("units")
    src = demo_data / "scans" / SID
    copies = {"in_mm": 1.0, "in_cm": 0.1, "in_m": 0.001, "odd": SCALE_ODD}
    rows = []
    for name, k in copies.items():
        rel = _scaled_copy(src, tmp / name, SID, k)
        rows.append({"scan_id": name, "mesh": rel, "unit": "auto", "up": "+y", "forward": "+z"})
    rows.append({"scan_id": "mm_as_m", "mesh": "in_mm/demo000.obj", "unit": "m", "up": "+y", "forward": "+z"})
    with open(tmp / "manifest.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["scan_id", "mesh", "unit", "up", "forward"])
        w.writeheader()
        w.writerows(rows)
    cache = tmp / "cache"
    res = CliRunner().invoke(
        app,
        [
            "run",
            "-m",
            str(tmp / "manifest.csv"),
            "--cache",
            str(cache),
            "--until",
            "fit-flame",
            "--workers",
            "2",
        ],
    )
    assert res.exit_code == 0, res.output
    from headprep.cache import Cache
    from headprep.stages import fit_flame, landmarks

    c = Cache(cache)
    out = {}
    for r in rows:
        sid = r["scan_id"]
        lm = landmarks.Output.load(c.latest("landmarks", sid).path)
        fit = fit_flame.Output.load(c.latest("fit-flame", sid).path)
        out[sid] = (lm, fit)
    return out, res.output, copies


def _face_median(a, b, face):
    return float(np.median(np.linalg.norm(a[face] - b[face], axis=1)) * 1000.0)


def test_true_units_are_found_and_fit_alike(unit_run, standin):
    out, _, _ = unit_run
    face = standin.masks["face"]
    for sid, unit in (("in_mm", "mm"), ("in_cm", "cm"), ("in_m", "m")):
        lm, fit = out[sid]
        print(sid, lm.unit_choice.describe(), fit.unit_source, fit.flags)
        assert lm.unit == unit and lm.unit_source == "snapped"
        assert fit.scan_unit == unit and fit.plausible
        assert not any(f.startswith(("unit_", "scale_")) for f in fit.flags)
    ref = out["in_mm"][1].vertices
    for sid in ("in_cm", "in_m"):
        d = _face_median(out[sid][1].vertices, ref, face)
        print(f"{sid} vs in_mm: face median {d:.3f} mm")
        assert d <= SAME_FIT_MEDIAN_MM


def test_arbitrary_scale_is_estimated_and_fits_the_same_shape(unit_run, standin):
    out, _, copies = unit_run
    lm, fit = out["odd"]
    true_m_per_unit = 0.001 / copies["odd"]
    print(lm.unit_choice.describe(), fit.unit_source, fit.flags, fit.betas[:3])
    assert lm.unit_source == "estimated" and fit.unit_source == "estimated"
    assert abs(lm.m_per_unit / true_m_per_unit - 1.0) <= SCALE_RTOL
    assert "scale_estimated" in fit.flags and fit.plausible  # flagged as estimated, no shape flag
    assert not any(f in fit.flags for f in ("betas_extreme", "expression_extreme", "pose_extreme"))
    face = standin.masks["face"]
    ref = out["in_mm"][1].vertices
    s, R, t = umeyama(fit.vertices[face], ref[face])
    aligned = s * fit.vertices @ R.T + t
    d = _face_median(aligned, ref, face)
    print(f"odd vs in_mm after a similarity (scale {s:.4f}): face median {d:.3f} mm")
    assert d <= SAME_FIT_MEDIAN_MM


def test_mm_declared_as_metres_is_fitted_and_flagged(unit_run, standin):
    out, text, _ = unit_run
    lm, fit = out["mm_as_m"]
    assert lm.unit == "mm" and lm.unit_source == "snapped" and lm.declared_unit == "m"
    assert "unit_disagrees:m->mm" in fit.flags
    assert any("unit_disagrees" in w for w in lm.warnings)
    d = _face_median(fit.vertices, out["in_mm"][1].vertices, standin.masks["face"])
    assert d <= SAME_FIT_MEDIAN_MM  # the same mesh as the in_mm row: fitted correctly
    assert "mm_as_m" in text and "unit_disagrees" in text  # flagged in the run summary


def test_unit_choice_is_written_into_the_outputs(unit_run, tmp_path):
    out, _, _ = unit_run
    lm, _ = out["odd"]
    lm.save(tmp_path)
    meta = json.loads((tmp_path / "output.json").read_text())
    assert meta["unit_choice"]["source"] == "estimated" and meta["unit_choice"]["declared"] == "auto"
