"""The sample stage: protocol, region rules, determinism, save/load, errors."""

import dataclasses
from dataclasses import fields

import numpy as np
import pytest
from sample_toys import make_case

from headprep.errors import StageError
from headprep.geometry.frames import apply, flame_to_train
from headprep.stages import get_spec
from headprep.stages import sample as sample_stage
from headprep.tolerances import STORE, TOL


def _run(cfg, case, flame, seed=0):
    return sample_stage.run(
        cfg, {"fit-flame": case.fit}, case.scan, rng=np.random.default_rng(seed), flame=flame
    )


# stored as float16: loaded within headprep.tolerances.STORE (module docstring, "Storage")
LOSSY = {"surf_colors": STORE.color_abs, "surf_normals": STORE.normal_abs, "occ_winding": STORE.winding_abs}


def _assert_equal_outputs(a, b):
    for f in fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name == "occ_winding" and "occ_winding" not in a.keep:  # not stored
            assert y is None
        elif f.name in LOSSY:
            assert x.dtype == y.dtype and np.abs(x.astype(np.float64) - y).max() <= LOSSY[f.name], f.name
        elif f.name == "qa_slice":  # QA only: float16
            np.testing.assert_allclose(y, x, rtol=2.0**-11, atol=1e-7)
        elif isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and np.array_equal(x, y), f.name
        else:
            assert x == y, f.name


def test_sample_defaults_are_ganhead_values():
    cfg = sample_stage.Config()
    assert (cfg.n_near_face, cfg.n_near_rest, cfg.n_uniform, cfg.n_surface) == (70000, 30000, 100000, 100000)
    assert (cfg.near_sigma, cfg.uniform_bound, cfg.inside_threshold) == (0.01, 1.0, 0.5)
    assert (cfg.n_views, cfg.view_size, cfg.face_region, cfg.surface_sampling) == (9, 256, "z_half", "vertex")
    spec = get_spec("sample")
    assert spec.upstream == ("fit-flame",) and spec.needs_flame and spec.output_cls is sample_stage.Output


def test_sample_frames_and_counts(case, small_sample, small_cfg, toy_flame):
    T_f2t = flame_to_train(toy_flame.v_template)
    np.testing.assert_allclose(small_sample.T_flame_to_train, T_f2t, rtol=0, atol=0)
    np.testing.assert_allclose(
        small_sample.T_scan_to_train, T_f2t @ case.fit.T_scan_to_flame, rtol=0, atol=1e-12
    )
    # the scan (posed FLAME mesh) lands on the fitted FLAME mesh in the training frame
    np.testing.assert_allclose(
        apply(small_sample.T_scan_to_train, case.scan.vertices),
        apply(T_f2t, case.fit.vertices),
        rtol=0,
        atol=1e-9,
    )
    n_near = small_cfg.n_near_face + small_cfg.n_near_rest
    assert len(small_sample.occ_points) == n_near + small_cfg.n_uniform
    assert np.abs(small_sample.occ_points[n_near:]).max() <= small_cfg.uniform_bound
    assert len(small_sample.surf_points) == small_cfg.n_surface


@pytest.mark.parametrize("sampling", ["vertex", "area"])
def test_sample_face_region_z_half(case, toy_flame, small_cfg, sampling):
    cfg = small_cfg.model_copy(update={"surface_sampling": sampling, "near_sigma": 1e-4})
    out = _run(cfg, case, toy_flame)
    z = apply(out.T_scan_to_train, case.scan.vertices)[:, 2]
    half = z.max() / 2
    face_pts = out.occ_points[: cfg.n_near_face]
    rest_pts = out.occ_points[cfg.n_near_face : cfg.n_near_face + cfg.n_near_rest]
    tol = 5 * cfg.near_sigma + (0.0 if sampling == "vertex" else np.ptp(z) / 10)  # area: faces straddle
    assert face_pts[:, 2].min() > half - tol and rest_pts[:, 2].max() < half + tol
    if sampling == "vertex":  # base points are scan vertices: offsets are pure noise
        from scipy.spatial import cKDTree

        d, _ = cKDTree(apply(out.T_scan_to_train, case.scan.vertices)).query(face_pts)
        assert np.median(d) < 3 * cfg.near_sigma


def test_sample_face_region_flame_face(case, toy_flame, small_cfg):
    from scipy.spatial import cKDTree

    cfg = small_cfg.model_copy(update={"face_region": "flame_face", "near_sigma": 1e-6})
    out = _run(cfg, case, toy_flame)
    flame_train = apply(out.T_flame_to_train, case.fit.vertices)
    _, nearest = cKDTree(flame_train).query(out.occ_points[: cfg.n_near_face + cfg.n_near_rest])
    in_face = np.isin(nearest, toy_flame.masks["face"])
    assert in_face[: cfg.n_near_face].all() and not in_face[cfg.n_near_face :].any()


def test_sample_same_seed_same_bytes_different_seed_different_points(case, toy_flame, small_cfg, tmp_path):
    a, b, c = (_run(small_cfg, case, toy_flame, seed=s) for s in (3, 3, 4))
    for name, out in (("a", a), ("b", b), ("c", c)):
        (tmp_path / name).mkdir()
        out.save(tmp_path / name)
    for f in ("artifact.npz", "output.json", "qa_sample.png", "view_rgb.webp", "view_normal.webp"):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes()
    assert (tmp_path / "a" / "artifact.npz").read_bytes() != (tmp_path / "c" / "artifact.npz").read_bytes()
    assert not np.array_equal(a.occ_points, c.occ_points) and not np.array_equal(a.surf_points, c.surf_points)


@pytest.mark.parametrize("keep", [(), ("occ_winding",)])
def test_sample_save_load_round_trip(small_sample, tmp_path, keep):
    small_sample = dataclasses.replace(small_sample, keep=keep)
    small_sample.save(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "artifact.npz",
        "output.json",
        "qa_sample.png",
        "view_normal.webp",
        "view_rgb.webp",
    ]
    loaded = sample_stage.Output.load(tmp_path)
    _assert_equal_outputs(small_sample, loaded)
    n = loaded.surf_normals.astype(np.float64)
    assert np.abs(np.linalg.norm(n, axis=1) - 1.0).max() < TOL.f32  # renormalised on load
    # the occupancy points lie on their storage grid (labels were computed on them)
    lo, step = small_sample.occ_grid
    q = (small_sample.occ_points.astype(np.float64) - lo) / step
    assert np.abs(q - np.rint(q)).max() < 1e-2 and q.min() > -0.5 and q.max() < 65535.5
    from PIL import Image

    with Image.open(tmp_path / "qa_sample.png") as im:
        assert im.mode == "RGB" and im.width > im.height


def test_sample_errors(case, toy_flame, small_cfg):
    with pytest.raises(StageError) as e:
        sample_stage.run(
            small_cfg, {"fit-flame": case.fit}, case.scan, rng=np.random.default_rng(0), flame=None
        )
    assert e.value.code == "E661"
    wrong = make_case(toy_flame, seed=1)
    wrong.fit.vertices = wrong.fit.vertices[:-1]
    with pytest.raises(StageError) as e:
        _run(small_cfg, wrong, toy_flame)
    assert e.value.code == "E662"
    no_masks = type(toy_flame)(**{**toy_flame.__dict__, "masks": {}})
    with pytest.raises(StageError) as e:
        _run(small_cfg.model_copy(update={"face_region": "flame_face"}), case, no_masks)
    assert e.value.code == "E664" and "face" in e.value.message


def test_sample_empty_region_is_a_clear_error(case, toy_flame, small_cfg):
    from headprep.scan.load import Scan

    T_t2s = np.linalg.inv(flame_to_train(toy_flame.v_template) @ case.fit.T_scan_to_flame)
    quad = apply(T_t2s, np.array([[-0.2, -0.2, 0.5], [0.2, -0.2, 0.5], [0.2, 0.2, 0.5], [-0.2, 0.2, 0.5]]))
    scan = Scan("quad", quad, np.array([[0, 1, 2], [0, 2, 3]]), unit="mm")  # every vertex has z > z_max / 2
    with pytest.raises(StageError) as e:
        sample_stage.run(
            small_cfg, {"fit-flame": case.fit}, scan, rng=np.random.default_rng(0), flame=toy_flame
        )
    assert e.value.code == "E663" and "'quad'" in e.value.message and "rest" in e.value.message
