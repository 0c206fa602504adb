"""landmarks: render -> dlib -> lift -> fuse recovers known 3D landmarks; invariance to the
scan's unit and axes; robustness to holes; failures with codes."""

import copy

import numpy as np
import pytest
import trimesh
from render_testlib import demo_scan, landmark_errors, rng0

from headprep.demo.synthetic_head import astronaut_head
from headprep.errors import StageError
from headprep.scan.load import Scan, read_scan
from headprep.stages import landmarks, render

MAX_INNER_IOD = 0.03  # median inner-51 error / outer inter-ocular distance (iBUG 36-45)
MAX_SCAN_INNER_IOD = 0.04  # the same, for the worst single demo scan
MAX_CONTOUR_IOD = 0.10  # median error of the valid contour points / IOD, every demo scan
# The demo scans of the test data (3): measured pooled 2.52 %, worst scan 3.06 % (demo001)
DEMO_POOLED_IOD = 0.028
DEMO_SCAN_IOD = 0.035


def _run(scan, render_cfg=None, lmk_cfg=None):
    r = render.run(render_cfg or render.Config(), {}, scan, rng=rng0())
    return r, landmarks.run(lmk_cfg or landmarks.Config(), {"render": r}, scan, rng=rng0())


def test_synthetic_head_landmarks(head, head_landmarks):
    scan, truth = head
    out = head_landmarks
    inner, jaw, iod = landmark_errors(out.lmk3d, truth)
    print(
        f"synthetic head: inner median {inner:.2f} mm = {100 * inner / iod:.2f} % IOD, jaw median "
        f"{jaw:.2f} mm = {100 * jaw / iod:.2f} % IOD, detected {int(out.detected.sum())}/{len(out.detected)}"
    )
    assert out.valid.all() and out.detected.all()
    assert inner <= MAX_INNER_IOD * iod
    assert jaw <= 0.10 * iod  # jaw line follows the 2D silhouette: reported, loosely bounded
    # the fused point lies on the surface given by its face id + barycentrics
    tri = scan.vertices[scan.faces[out.face_ids]]
    np.testing.assert_allclose(np.einsum("nk,nkd->nd", out.bary, tri), out.lmk3d, rtol=0, atol=1e-9)
    assert out.used.any(axis=1).all() and (out.spread >= 0).all()
    assert out.image_kind == "unlit"


def test_demo_scans_landmarks(demo_data):
    """Demo scans (mm, +y up, face along +z, with hair, shoulders, noise and holes).

    The median over all inner-51 landmarks of all demo scans (each error relative to its
    scan's outer inter-ocular distance) must be <= 2.8 %; no single scan may exceed 3.5 %
    (measured on 8 demo scans: 1.6-2.4 %, one at 3.1 %: dlib's own 2D error on that
    face's most frontal render is 2.4 %, 3.0 % on the others; pooled 2.22 %).
    """
    from headprep.artifacts import load_npz
    from headprep.scan.manifest import read_manifest

    manifest = read_manifest(demo_data / "manifest.csv")
    ratios, pooled, contour = [], [], []
    for row in manifest.sorted_rows():
        tex = manifest.resolve(row, "texture") if row.texture else None
        scan = read_scan(
            manifest.resolve(row),
            scan_id=row.scan_id,
            unit=row.unit,
            texture_path=tex,
            up=row.up or None,
            forward=row.forward or None,
            allowed_root=manifest.root,
        )
        truth = load_npz(demo_data / "ground_truth" / f"{row.scan_id}.npz")["landmarks3d"]
        _, out = _run(scan)
        inner, _, iod = landmark_errors(out.lmk3d, truth)
        print(
            f"demo {row.scan_id}: inner median {100 * inner / iod:.2f} % IOD, "
            f"valid {int(out.valid.sum())}/68, "
            f"detected {int(out.detected.sum())}/{len(out.detected)}"
        )
        ratios.append(inner / iod)
        err = np.linalg.norm(out.lmk3d - truth, axis=1) / iod
        pooled.append(err[17:])
        jv = out.valid[:17]
        print(
            f"    contour: valid {int(jv.sum())}/17, valid median {100 * np.median(err[:17][jv]):.1f} % IOD; "
            f"most frontal view {out.view_angle_deg.min():.0f} deg; boxes {out.box_source.tolist()}; "
            f"invalid: {sorted(set(r for r in out.reason if r))}"
        )
        contour.append((int(jv.sum()), float(np.median(err[:17][jv])), float(out.view_angle_deg.min())))
        # Every view with the head in it has 68 points (a box from geometry where HOG misses).
        assert out.detected.all() and (out.box_source > 0).all()
        assert np.isfinite(out.residual2d[:, out.valid]).all()
        assert all(bool(r) != bool(ok) for r, ok in zip(out.reason, out.valid))
    print(f"demo pooled inner-51 median {100 * np.median(np.concatenate(pooled)):.2f} % IOD")
    assert np.median(np.concatenate(pooled)) <= DEMO_POOLED_IOD
    assert max(ratios) <= DEMO_SCAN_IOD
    # Contour points marked valid lie within 10 % IOD (median) on every scan; a scan that
    # faces a camera within 10 deg has at least 12 of 17 valid (measured on 8 demo scans:
    # valid medians 5.2-9.1 %, 10-15 valid; demo001, 12 deg off, has 5).
    for n_valid, med, angle in contour:
        assert med <= MAX_CONTOUR_IOD
        if angle <= 10.0:
            assert n_valid >= 12


def test_same_landmarks_in_every_unit_and_axis_frame(head):
    """mm / cm / m, and the scan rotated to up = +z, forward = -y (given, and probed): the
    lifted landmarks agree in each scan's own frame to 1e-3 of the head size."""
    ref = _run(head[0])[1].lmk3d
    tol = 1e-3 * head[0].extent
    for unit, k in (("cm", 0.1), ("m", 1e-3)):
        scan, _ = astronaut_head(40_000, unit=unit)
        lmk = _run(scan)[1].lmk3d
        np.testing.assert_allclose(lmk / k, ref, rtol=0, atol=tol)
    R = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # +y -> +z, +z -> -y
    rotated = copy.deepcopy(head[0])
    rotated.vertices = rotated.vertices @ R.T
    rotated.up, rotated.forward = "+z", "-y"
    np.testing.assert_allclose(_run(rotated)[1].lmk3d @ R, ref, rtol=0, atol=tol)
    rotated.up = rotated.forward = None
    r, out = _run(rotated)
    assert (r.up, r.forward, r.axes_source) == ("+z", "-y", "probe")
    np.testing.assert_allclose(out.lmk3d @ R, ref, rtol=0, atol=tol)


def test_hole_under_a_landmark_is_not_read_through(head):
    """Punch holes (r = 3 mm) under both corners of the right eye: a depth lookup there
    reads the inside of the back of the head; the lift must not."""
    scan, truth = copy.deepcopy(head[0]), head[1]
    centres = scan.vertices[scan.faces].mean(1)
    keep = (np.linalg.norm(centres[:, None] - truth[[36, 39]][None], axis=2) > 3.0).all(1)
    scan.faces = scan.faces[keep]
    r, out = _run(scan)
    front = r.view_names.index("yaw+0")
    u, v = np.rint(out.pts2d[front, 36]).astype(int)
    z_true = (truth[36] - r.c2w[front][:3, 3]) @ r.c2w[front][:3, 2]
    assert r.depth[front][v, u] * 1e3 - z_true > 50.0  # the naive depth lookup falls through
    iod = np.linalg.norm(truth[36] - truth[45])
    err = np.linalg.norm(out.lmk3d - truth, axis=1)
    for k in (36, 39):
        assert not out.valid[k] or err[k] < 0.1 * iod, (k, err[k])
    assert np.median(err[17:]) <= MAX_INNER_IOD * iod


@pytest.mark.parametrize("axes", [("+y", "+z"), (None, None)])
def test_sphere_has_no_face(axes):
    m = trimesh.creation.icosphere(subdivisions=4, radius=100.0)
    scan = Scan(
        "sphere01",
        np.asarray(m.vertices),
        np.asarray(m.faces, dtype=np.int64),
        unit="mm",
        up=axes[0],
        forward=axes[1],
    )
    r = render.run(render.Config(), {}, scan, rng=rng0())
    with pytest.raises(StageError) as exc:
        landmarks.run(landmarks.Config(), {"render": r}, scan, rng=rng0())
    err = exc.value
    assert err.code == "E611"
    assert "sphere01" in err.message and all(name in err.message for name in r.view_names)
    assert "orientation" in err.hint or "up/forward" in err.hint
    assert "head" in err.hint and "unit" in err.hint


def test_render_of_another_scan_is_refused(head, head_render):
    other = Scan("other", head[0].vertices[:100], head[0].faces[:10], unit="mm")
    with pytest.raises(StageError) as exc:
        landmarks.run(landmarks.Config(), {"render": head_render}, other, rng=rng0())
    assert exc.value.code == "E613"


@pytest.mark.slow  # the CNN detector: ~1.7 s a view
def test_cnn_fallback_where_hog_finds_nothing(demo_data):
    """With HOG made blind (a score threshold no face reaches), the CNN detector finds the
    faces and the landmarks stay within the demo bar; without the fallback it is E611."""
    from headprep.artifacts import load_npz

    scan = demo_scan(demo_data, "demo000")
    truth = load_npz(demo_data / "ground_truth" / "demo000.npz")["landmarks3d"]
    r = render.run(render.Config(), {}, scan, rng=rng0())
    blind = landmarks.Config(score_threshold=50.0)
    out = landmarks.run(blind, {"render": r}, scan, rng=rng0())
    inner, _, iod = landmark_errors(out.lmk3d, truth)
    print(f"CNN fallback: boxes {out.box_source.tolist()}, inner median {100 * inner / iod:.2f} % IOD")
    assert (out.box_source == landmarks.CNN).sum() >= 5 and (out.box_source > 0).all()
    assert inner <= MAX_SCAN_INNER_IOD * iod
    with pytest.raises(StageError) as e:
        landmarks.run(blind.model_copy(update={"cnn_fallback": False}), {"render": r}, scan, rng=rng0())
    assert e.value.code == "E611"
