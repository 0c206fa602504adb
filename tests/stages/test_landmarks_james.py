"""landmarks on a real raw scan: menpo3d's ``james`` (mm, +y up, face along +z; open at the
back, holes, floating islands; 68 shipped 3D landmarks). Skips when the sdist cannot be had."""

import copy

import numpy as np
import pytest
from render_testlib import contour_errors, landmark_errors, rng0

from headprep.imaging import backends as rb
from headprep.scan.load import read_scan
from headprep.stages import landmarks, render

pytestmark = pytest.mark.network

JAMES_UP, JAMES_FORWARD = "+y", "+z"  # found by inspection: chin at -y, nose tip at max z
MAX_INNER_MM = 2.5  # textured; measured 2.07 mm (2.87 before the weighted fusion, issue 14)


@pytest.fixture(scope="module")
def james(james_dir):
    return read_scan(james_dir / "james.obj", scan_id="james", unit="mm", up=JAMES_UP, forward=JAMES_FORWARD)


def _run(scan, **render_kw):
    r = render.run(render.Config(**render_kw), {}, scan, rng=rng0())
    return r, landmarks.run(landmarks.Config(), {"render": r}, scan, rng=rng0())


def test_james_textured(james, james_truth):
    _, out = _run(james)
    inner, _, iod = landmark_errors(out.lmk3d, james_truth)
    n_jaw, jaw = contour_errors(out, james_truth)
    print(
        f"james textured: inner median {inner:.2f} mm ({100 * inner / iod:.1f} % IOD), "
        f"contour valid {n_jaw}/17, median {jaw:.1f} mm ({100 * jaw / iod:.1f} % IOD), "
        f"scores {np.round(out.score, 2).tolist()}, boxes {out.box_source.tolist()}"
    )
    assert out.image_kind == "unlit" and out.detected.sum() >= 5
    assert inner <= MAX_INNER_MM


def test_james_untextured_lit_only(james, james_truth):
    scan = copy.deepcopy(james)
    scan.texture, scan.uv = None, None
    r, out = _run(scan)
    inner, _, _ = landmark_errors(out.lmk3d, james_truth)
    n_jaw, jaw = contour_errors(out, james_truth)
    print(
        f"james untextured (lit only): inner median {inner:.2f} mm, contour valid {n_jaw}/17, "
        f"median {jaw:.1f} mm, scores {np.round(out.score, 2).tolist()}, boxes {out.box_source.tolist()}"
    )
    assert r.color_source == "none" and out.image_kind == "lit"
    assert inner <= 1.5 * MAX_INNER_MM  # measured 3.21 mm (2.90 with landmarks.fuse_point = "mean")


def test_james_orientation_probe(james):
    """Without axes the probe must pick +y/+z; seen from behind (open scan), the hollow face
    also fires dlib, and the nose test rejects it."""
    scan = copy.deepcopy(james)
    scan.up = scan.forward = None
    r = render.run(render.Config(yaws_deg=(0.0,), pitches_deg=()), {}, scan, rng=rng0())
    assert (r.up, r.forward) == (JAMES_UP, JAMES_FORWARD)
    behind = r.probe_scores["+y,-z"]
    assert behind["score"] is None or behind["nose_gap"] < 0


def test_james_backends_agree_on_depth(james):
    """A real scan (holes, islands, thin ears): the GL raster depth and embree agree to 1e-3
    of the head size at the 99th percentile of the pixels both call foreground (OSMesa)."""
    if not rb.gl_available():
        pytest.skip("no OpenGL context (OSMesa/EGL)")
    from test_render_views import raster_vs_ray_depth

    ray = render.run(render.Config(backend="embree"), {}, james, rng=rng0())
    diff, xor = raster_vs_ray_depth(james, ray)
    head_m = james.extent * james.unit_to_m
    print(
        f"james {rb.gl_platform()} raster vs embree depth: median {np.median(diff):.1e} m, "
        f"p99 {np.percentile(diff, 99):.1e} m, max {diff.max():.1e} m, coverage xor {xor:.1e}"
    )
    if rb.gl_platform() == "osmesa":
        assert np.percentile(diff, 99) <= 1e-3 * head_m
    assert xor < (1e-3 if rb.gl_platform() == "osmesa" else 5e-3)
