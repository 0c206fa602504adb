"""render: camera conventions, buffers, framing, backends, colour sources, orientation."""

import copy

import numpy as np
import pytest
from render_testlib import rng0

from headprep.artifacts import read_json
from headprep.demo.synthetic_head import astronaut_head, write_obj
from headprep.errors import StageError
from headprep.geometry.cameras import project
from headprep.imaging import backends as rb
from headprep.scan.load import read_scan
from headprep.stages import render
from headprep.tolerances import TOL


def test_pixels_project_back_to_their_centres(head, head_render):
    """A pixel's face id + barycentrics give a surface point that projects onto that pixel's
    centre (OpenCV convention: centre of (row i, col j) at (u, v) = (j, i)) at its depth."""
    scan, out = head[0], head_render
    for v in (0, 2, 5):
        rows, cols = np.nonzero(out.face_id[v] >= 0)
        sel = slice(None, None, 97)
        rows, cols = rows[sel], cols[sel]
        fid, bary = out.face_id[v][rows, cols], out.bary[v][rows, cols].astype(np.float64)
        pts = np.einsum("nk,nkd->nd", bary, scan.vertices[scan.faces[fid]])
        uv, z = project(out.K[v], out.c2w[v], pts)
        np.testing.assert_allclose(uv, np.stack([cols, rows], 1), rtol=0, atol=1e-2)
        # depth is stored in scan units (here mm); float32 storage (~6e-5 mm at 1 m)
        np.testing.assert_allclose(out.depth[v][rows, cols], z, rtol=0, atol=1e-3)


def test_view_ring_geometry(head_render):
    """Frontal camera looks along -forward with up up; +yaw moves it to the subject's left."""
    out = head_render
    assert out.view_names == ("yaw-30", "yaw-15", "yaw+0", "yaw+15", "yaw+30", "pitch+15", "pitch-15")
    front = out.c2w[2]
    np.testing.assert_allclose(front[:3, 2], [0, 0, -1], rtol=0, atol=TOL.f64)  # looks along -z
    np.testing.assert_allclose(front[:3, 1], [0, -1, 0], rtol=0, atol=TOL.f64)  # image down = -up
    np.testing.assert_allclose(front[:3, 0], [1, 0, 0], rtol=0, atol=TOL.f64)  # image right = subject's left
    assert out.c2w[4][0, 3] > out.c2w[2][0, 3] > out.c2w[0][0, 3]  # yaw +30 on +x (left)
    assert out.c2w[5][1, 3] > out.c2w[2][1, 3] > out.c2w[6][1, 3]  # pitch +15 above
    for c2w in out.c2w:  # proper rotations
        np.testing.assert_allclose(c2w[:3, :3] @ c2w[:3, :3].T, np.eye(3), rtol=0, atol=TOL.f64)
        assert np.linalg.det(c2w[:3, :3]) > 0
    f = 256.0 / np.tan(np.deg2rad(15.0))  # 512 px, 30 deg horizontal field of view
    np.testing.assert_allclose(out.K[0], [[f, 0, 255.5], [0, f, 255.5], [0, 0, 1]], rtol=0, atol=TOL.f64)


def test_buffers_are_consistent(head_render):
    out = head_render
    fg = out.face_id >= 0
    assert fg.any(axis=(1, 2)).all()
    assert (out.mask == fg).all()  # embree: coverage = pixel-centre hits
    assert (out.depth[fg] > 0).all() and (out.depth[~fg] == 0).all()
    F16 = 2e-3  # normals are stored as float16 (spacing 2^-11 near 1, 3 components)
    n = out.normal[fg].astype(np.float64)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, rtol=0, atol=F16)
    b = out.bary[fg].astype(np.float64)
    assert b.min() > -1e-5
    np.testing.assert_allclose(b.sum(1), 1.0, rtol=0, atol=1e-5)
    # normals face the camera: n . (camera centre - point) > 0, checked on the frontal view
    K, c2w = out.K[2], out.c2w[2]
    rows, cols = np.nonzero(fg[2])
    ray = (
        np.stack([(cols - K[0, 2]) / K[0, 0], (rows - K[1, 2]) / K[1, 1], np.ones(len(rows))], 1)
        @ c2w[:3, :3].T
    )
    assert (np.einsum("nd,nd->n", out.normal[2][rows, cols], ray) < 0).all()
    # images: uint8, C-contiguous; the face is lit and textured
    for name in ("rgb_lit", "rgb_unlit", "depth", "normal", "mask", "face_id", "bary"):
        assert getattr(out, name).flags.c_contiguous, name
    assert out.rgb_unlit[2][fg[2]].std() > 20
    assert out.color_source == "texture" and out.axes_source == "manifest"


@pytest.mark.parametrize("unit", ["cm", "m"])
def test_framing_does_not_depend_on_the_unit(head_render, unit):
    scan, _ = astronaut_head(40_000, unit=unit)
    out = render.run(render.Config(backend="embree"), {}, scan, rng=rng0())
    k = {"cm": 10.0, "m": 1000.0}[unit]
    np.testing.assert_allclose(out.K, head_render.K, rtol=0, atol=TOL.f64)
    np.testing.assert_allclose(out.c2w[:, :3, 3] * k, head_render.c2w[:, :3, 3], rtol=0, atol=1e-6)
    both = out.mask & head_render.mask
    # scan units: the same in metres (float32 storage; a few pixels on creases hit a neighbouring face)
    np.testing.assert_allclose(out.depth[both] * k * 1e-3, head_render.depth[both] * 1e-3, rtol=0, atol=1e-5)
    assert (out.mask != head_render.mask).mean() < 1e-4


def raster_vs_ray_depth(scan, ray_out) -> tuple[np.ndarray, float]:
    """|GL raster depth - embree depth| (m) on the pixels both call foreground, over the
    views of ``ray_out``, and the fraction of pixels whose coverage differs."""
    backend = rb.PyrenderBackend(rb.SceneData(scan))
    diffs, xor = [], []
    size = ray_out.depth.shape[1]
    for v in range(len(ray_out.view_names)):
        buf = backend.render(ray_out.K[v], ray_out.c2w[v], size, size, 0.35)
        both = buf.mask & ray_out.mask[v]
        diffs.append(np.abs(buf.raster_depth[both] - ray_out.depth[v][both]) * scan.unit_to_m)
        xor.append((buf.mask ^ ray_out.mask[v]).mean())
    backend.close()
    return np.concatenate(diffs), float(np.mean(xor))


def test_backends_agree_on_depth(head, head_render):
    """pyrender (OpenGL) and embree agree to 1e-3 of the head size. Silhouette pixels differ
    (GL multisampling, coverage at sample 0), so the comparison is on pixels both call
    foreground, at the 99th percentile; checked for the stage outputs and for the raw GL
    depth buffer (OSMesa; EGL's depth buffer is coarser, ~1e-4, and only reported)."""
    if not rb.gl_available():
        pytest.skip("no OpenGL context (OSMesa/EGL)")
    scan, ray = head[0], head_render
    head_size_m = scan.extent * scan.unit_to_m
    gl = render.run(render.Config(backend="pyrender"), {}, scan, rng=rng0())
    assert gl.backend.startswith("pyrender:") and ray.backend == "embree"
    both = gl.mask & ray.mask
    out_diff = np.abs(gl.depth - ray.depth)[both].astype(np.float64) * scan.unit_to_m
    raster_diff, xor = raster_vs_ray_depth(scan, ray)
    p99 = np.percentile(raster_diff, 99)
    print(
        f"{gl.backend} raster vs embree depth: median {np.median(raster_diff):.2e} m, p99 {p99:.2e} m, "
        f"head {head_size_m:.3f} m, coverage xor {xor:.2e}; "
        f"stage outputs p99 {np.percentile(out_diff, 99):.1e} m"
    )
    assert np.percentile(out_diff, 99) <= 1e-3 * head_size_m
    if gl.backend == "pyrender:osmesa":
        assert p99 <= 1e-3 * head_size_m
    assert xor < 5e-3 and (gl.mask ^ ray.mask).mean() < 5e-3
    # colours: GL mip-mapped bilinear vs numpy bilinear on a mip level; mean difference small
    assert np.abs(gl.rgb_unlit.astype(int) - ray.rgb_unlit)[both].mean() < 6
    assert (gl.face_id[both] == ray.face_id[both]).mean() > 0.999
    for name in ("rgb_lit", "rgb_unlit", "depth", "normal", "mask", "face_id", "bary"):
        assert getattr(gl, name).flags.c_contiguous, name  # pyrender returns negative strides


def test_auto_falls_back_to_embree_without_gl(head_scan, monkeypatch):
    monkeypatch.setattr(rb, "_GL", {"error": "no OpenGL context (test): simulated"})
    out = render.run(
        render.Config(backend="auto", yaws_deg=(0.0,), pitches_deg=()), {}, head_scan, rng=rng0()
    )
    assert out.backend == "embree"
    with pytest.raises(StageError) as exc:
        render.run(render.Config(backend="pyrender"), {}, head_scan, rng=rng0())
    assert exc.value.code == "E610" and "astronaut" in exc.value.message


def test_untextured_scan_renders_lit_only(head_scan):
    head_scan.texture, head_scan.uv = None, None
    out = render.run(render.Config(yaws_deg=(0.0,), pitches_deg=()), {}, head_scan, rng=rng0())
    fg = out.mask[0]
    assert out.color_source == "none"
    assert any("lit shading only" in w for w in out.warnings)
    grey = round(255 * rb.UNTEXTURED_ALBEDO)
    # flat grey albedo (GL multisampling blends a few silhouette pixels with the background)
    assert (np.abs(out.rgb_unlit[0][fg].astype(int) - grey) <= 1).all(axis=1).mean() > 0.98
    assert out.rgb_lit[0][fg].std() > 10  # shading shows the shape


def test_vertex_colours_are_rendered(head_scan):
    head_scan.texture, head_scan.uv = None, None
    x = head_scan.vertices[:, 0]
    head_scan.vertex_colors = np.stack([(x > 0) * 0.9, np.full_like(x, 0.2), (x <= 0) * 0.9], 1)
    out = render.run(
        render.Config(backend="embree", yaws_deg=(0.0,), pitches_deg=()), {}, head_scan, rng=rng0()
    )
    img, fg = out.rgb_unlit[0], out.mask[0]
    right = fg.copy()
    right[:, :256] = False  # image right = subject's left = +x
    assert out.color_source == "vertex_colors"
    assert img[right][:, 0].mean() > 150 and img[right][:, 2].mean() < 60


def test_missing_texture_renders_untextured_and_says_so(tmp_path):
    scan, _ = astronaut_head(8_000)
    obj = write_obj(scan, tmp_path / "head.obj", texture_name="gone.png", write_texture=False)
    loaded = read_scan(obj, unit="mm", up="+y", forward="+z")
    assert loaded.texture is None and loaded.warnings
    out = render.run(render.Config(yaws_deg=(0.0,), pitches_deg=(), image_size=128), {}, loaded, rng=rng0())
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    out.save(out_dir)
    warnings = read_json(out_dir / "output.json")["warnings"]
    assert warnings[: len(loaded.warnings)] == loaded.warnings
    assert any("lit shading only" in w for w in warnings)
    assert (out_dir / "qa_render.png").is_file()


def test_orientation_probe_finds_rotated_axes(head):
    """Scan rotated so that up = +z and the face looks along -y; no axes in the manifest."""
    scan = copy.deepcopy(head[0])
    R = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # +y -> +z, +z -> -y
    scan.vertices = scan.vertices @ R.T
    scan.up = scan.forward = None
    out = render.run(render.Config(yaws_deg=(0.0,), pitches_deg=()), {}, scan, rng=rng0())
    assert (out.up, out.forward, out.axes_source) == ("+z", "-y", "probe")
    assert len(out.probe_scores) == 24
    best = out.probe_scores["+z,-y"]
    assert best["score"] > 1.0 and best["nose_gap"] > 0
