"""GANHead-format export: exact keys / shapes / dtypes, reference-style read-back, frames."""

import csv
import pickle

import numpy as np
import PIL.Image
import pytest
import torch
from sample_toys import flame_params, make_case

from headprep.errors import StageError
from headprep.export.ganhead import export_scan, write_csv
from headprep.fit.ganhead_params import scan_to_ganhead, to_ganhead
from headprep.geometry.frames import apply, flame_to_train
from headprep.geometry.winding import inside_labels
from headprep.imaging.ortho import yaw_rotation
from headprep.stages import sample as sample_stage

FRAME_TOL = 1e-5  # training units; float32 storage of ~1-unit coordinates

OCC_LAYOUT = {
    "scan_name": ((), "U"),
    "flame_params": ((169,), np.float64),
    "scan_colors": (("V", 3), np.float32),
    "scan_verts": (("V", 3), np.float32),
    "scan_faces": (("F", 3), np.int64),
    "pts_d": ((200000, 3), np.float32),
    "occ_gt": ((200000, 1), np.float32),
}
SURF_LAYOUT = {k: ((100000, 3), np.float32) for k in ("surface_points", "surface_normals", "surface_colors")}


@pytest.fixture(scope="module", params=["faceverse", "y_up"])
def exported(request, toy_flame, tmp_path_factory):
    c = make_case(toy_flame, seed=2, faceverse=request.param == "faceverse")
    out = sample_stage.run(
        sample_stage.Config(), {"fit-flame": c.fit}, c.scan, rng=np.random.default_rng(0), flame=toy_flame
    )
    root = tmp_path_factory.mktemp(f"ganhead_{request.param}")
    folder = export_scan(root, "scan_001", out, c.fit, toy_flame, c.scan)
    write_csv(root, ["scan_001", "scan_000"])
    return c, out, root, folder


def _flame6(flame, fp169):
    pose, shape, expr = fp169[4:19], fp169[19:119], fp169[119:169]
    p = dict(
        betas=shape,
        expression=expr,
        global_orient=pose[0:3],
        neck_pose=pose[3:6],
        jaw_pose=pose[6:9],
        leye_pose=pose[9:12],
        reye_pose=pose[12:15],
        transl=np.zeros(3),
    )
    with torch.no_grad():
        out = flame.layer()(flame_params(p))
    T = flame_to_train(flame.v_template)
    return apply(T, out["vertices"][0].numpy()), apply(T, out["joints"][0, :1].numpy())[0]


def test_export_exact_keys_shapes_dtypes(exported):
    c, _, root, folder = exported
    dims = {"V": len(c.scan.vertices), "F": len(c.scan.faces)}
    for name, layout in (("occupancy.npz", OCC_LAYOUT), ("surface.npz", SURF_LAYOUT)):
        with np.load(folder / name) as f:  # plain numpy, no pickles (the reference's np.load)
            assert sorted(f.files) == sorted(layout)
            for key, (shape, dtype) in layout.items():
                want = tuple(dims.get(s, s) for s in shape)
                assert f[key].shape == want, key
                assert f[key].dtype.kind == "U" if dtype == "U" else f[key].dtype == dtype, key
    for k in range(9):
        for kind in ("normal", "rgb"):
            with PIL.Image.open(folder / "multi_view_256" / f"{k:04d}_{kind}.png") as im:
                assert im.mode == "RGBA" and im.size == (256, 256)
                assert np.asarray(im).dtype == np.uint8
    assert sorted(p.name for p in (folder / "multi_view_256").iterdir()) == sorted(
        f"{k:04d}_{kind}.png" for k in range(9) for kind in ("normal", "rgb")
    )
    assert (root / "scan_001" / "scan_001_flame.pkl").is_file()


def test_export_reads_back_like_the_reference_loader(exported):
    _, out, root, folder = exported
    f = np.load(folder / "occupancy.npz")
    batch = {
        "flame_params": f["flame_params"].astype(np.float32),
        "scan_name": str(f["scan_name"]),
        "pts_d": f["pts_d"],
        "occ_gt": f["occ_gt"],
    }
    assert batch["scan_name"] == "scan_001"
    fp = f["flame_params"]
    assert fp[0] == 1.0 and np.array_equal(fp[1:4], np.zeros(3))
    batch.update(np.load(folder.parent / batch["scan_name"] / "surface.npz"))
    assert set(np.unique(batch["occ_gt"])) <= {0.0, 1.0}
    img = np.asarray(
        PIL.Image.open(folder / "multi_view_256" / "0003_rgb.png").convert("RGB"), dtype=np.float32
    )
    t = (img / 255.0 - 0.5) / 0.5  # ToTensor + Normalize(0.5, 0.5)
    alpha = np.asarray(PIL.Image.open(folder / "multi_view_256" / "0003_rgb.png"))[..., 3]
    assert np.all(t[alpha == 0] == 1.0) and (alpha == 255).any()
    with open(root / "scan_001" / "scan_001_flame.pkl", "rb") as fh:
        pkl = pickle.load(fh)
    assert sorted(pkl) == ["betas", "pose", "scale", "transl"]
    assert pkl["transl"].shape == (1, 3) and pkl["pose"].shape == (15,) and pkl["betas"].shape == (150,)
    np.testing.assert_array_equal(fp[4:19], pkl["pose"])
    np.testing.assert_array_equal(fp[19:], pkl["betas"])
    with open(root / "faceverse.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert rows == [{"id": "scan_001", "dataset": "faceverse"}, {"id": "scan_000", "dataset": "faceverse"}]


def test_export_frame_is_flame6_of_the_169_vector_and_of_the_pkl(exported, toy_flame):
    c, out, root, folder = exported
    f = np.load(folder / "occupancy.npz")
    v169, _ = _flame6(toy_flame, f["flame_params"])
    # the scan is the posed FLAME mesh: it must coincide with FLAME6(169) in the exported frame
    np.testing.assert_allclose(f["scan_verts"], v169, rtol=0, atol=FRAME_TOL)
    # and the reference preprocess.py mapping of the pkl lands there too
    pkl = pickle.load(open(root / "scan_001" / "scan_001_flame.pkl", "rb"))
    ref = 6.0 / pkl["scale"][0] * (scan_to_ganhead(c.scan, c.scan.vertices) - pkl["transl"])
    ref[:, 2] += flame_to_train(toy_flame.v_template)[2, 3]
    np.testing.assert_allclose(f["scan_verts"], ref, rtol=0, atol=FRAME_TOL)
    # labels carried over: the winding number of pts_d against the exported scan agrees
    inside, _, _ = inside_labels(
        f["scan_verts"].astype(np.float64), f["scan_faces"], f["pts_d"].astype(np.float64)
    )
    assert np.mean(inside == f["occ_gt"][:, 0].astype(bool)) >= 0.999
    s = np.load(folder / "surface.npz")
    np.testing.assert_allclose(np.linalg.norm(s["surface_normals"], axis=1), 1.0, rtol=0, atol=1e-5)


def test_export_surface_colors_keep_the_reference_min_max_quirk(exported):
    _, out, _, folder = exported
    s = np.load(folder / "surface.npz")["surface_colors"]
    c = out.surf_colors.astype(np.float64)
    expect = ((c - c.min()) / (c.max() - c.min()) - 0.5) / 0.5
    np.testing.assert_allclose(s, expect, rtol=0, atol=1e-6)
    assert s.min() == -1.0 and s.max() == 1.0


def test_export_views_turn_about_the_root_joint_of_the_export_frame(exported, toy_flame):
    c, out, _, folder = exported
    f = np.load(folder / "occupancy.npz")
    verts = f["scan_verts"].astype(np.float64)
    _, j0 = _flame6(toy_flame, f["flame_params"])
    for k in (0, 4):
        mask = np.asarray(PIL.Image.open(folder / "multi_view_256" / f"{k:04d}_rgb.png"))[..., 3] == 255
        v = (verts - j0) @ yaw_rotation(2 * np.pi * k / 9).T + j0
        col = np.floor((v[:, 0] + 1) / 2 * 256).astype(int)
        row = np.floor((1 - v[:, 1]) / 2 * 256).astype(int)
        ok = (col >= 1) & (col < 255) & (row >= 1) & (row < 255)
        assert ok.sum() > 50  # part of the head is in the window
        grown = np.zeros_like(mask)  # 1-pixel dilation: silhouette vertices sit between pixel centres
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                grown |= np.roll(np.roll(mask, dr, axis=0), dc, axis=1)
        assert grown[row[ok], col[ok]].all()
        # and the silhouette is the projected head: few hit pixels are far from any vertex
        hit_r, hit_c = np.nonzero(mask)
        assert hit_r.min() >= row[ok].min() - 1 and hit_r.max() <= row[ok].max() + 1


def test_export_orientation_follows_the_pkl_frame(exported):
    """FaceVerse-oriented scans (y down, face -z) come out upright, facing +z, in the window;
    +y-up scans come out upside down (the y/z flip of scan''), as the reference would make them."""
    from scipy.spatial.transform import Rotation

    c, _, _, folder = exported
    R = Rotation.from_rotvec(np.load(folder / "occupancy.npz")["flame_params"][4:7]).as_matrix()
    up, forward = R[1, 1], R[2, 2]  # e_y . R e_y, e_z . R e_z
    faceverse = c.T_flame_to_scan[1, 1] < 0
    if faceverse:
        assert up > 0.9 and forward > 0.9
        mask = np.asarray(PIL.Image.open(folder / "multi_view_256" / "0000_rgb.png"))[..., 3] == 255
        assert mask.sum() > 0.1 * mask.size and not mask[0].any() and not mask[:, 0].any()
    else:
        assert up < -0.9 and forward < -0.9


def test_export_is_deterministic(exported, toy_flame, tmp_path):
    c, out, root, folder = exported
    again = export_scan(tmp_path, "scan_001", out, c.fit, toy_flame, c.scan)
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            assert p.read_bytes() == (again / p.relative_to(folder)).read_bytes(), p.name
    pk = "scan_001/scan_001_flame.pkl"
    assert (root / pk).read_bytes() == (tmp_path / pk).read_bytes()


def test_export_refuses_parameters_that_do_not_describe_the_fit(exported, toy_flame, tmp_path):
    c, out, _, _ = exported
    good = to_ganhead(c.fit, toy_flame, c.scan)
    bad = {**good, "pose": good["pose"] + np.r_[np.zeros(6), 0.1, np.zeros(8)]}  # jaw differs
    with pytest.raises(StageError) as e:
        export_scan(tmp_path, "x", out, c.fit, toy_flame, c.scan, bad)
    assert e.value.code == "E683"
    shifted = {**good, "transl": good["transl"] + 0.01}
    with pytest.raises(StageError) as e:
        export_scan(tmp_path, "x", out, c.fit, toy_flame, c.scan, shifted)
    assert e.value.code == "E683"
    with pytest.raises(StageError) as e:
        export_scan(tmp_path, "x", out, c.fit, toy_flame, c.scan, {"pose": good["pose"]})
    assert e.value.code == "E682"


def test_export_stamps_the_flame_model_where_the_reference_ignores_it(exported, toy_flame, tmp_path):
    """The pkl gets an extra ``flame`` key and the csv two extra columns; read as the reference
    does (``pandas.read_pickle`` = pickle; ``read_csv(dtype=str)`` then ``['id']`` only), the
    four arrays and the ids are unchanged."""
    c, out, root, _ = exported
    info = {"source": "standin", "name": "standin-seed0"}
    folder = export_scan(tmp_path, "scan_001", out, c.fit, toy_flame, c.scan, flame_info=info)
    with open(folder / "scan_001_flame.pkl", "rb") as fh:
        stamped = pickle.load(fh)
    with open(root / "scan_001" / "scan_001_flame.pkl", "rb") as fh:
        plain = pickle.load(fh)
    assert stamped.pop("flame") == info and sorted(stamped) == sorted(plain)
    for k in plain:
        np.testing.assert_array_equal(stamped[k], plain[k])
    for name in ("occupancy.npz", "surface.npz"):
        assert (folder / name).read_bytes() == (root / "scan_001" / name).read_bytes()
    path = write_csv(tmp_path, ["scan_001", "scan_000"], name="faceverse_val.csv", flame_info=info)
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["id"] for r in rows] == ["scan_001", "scan_000"]
    assert rows[0] == {"id": "scan_001", "dataset": "faceverse", "flame_source": "standin",
                       "flame_model": "standin-seed0"}  # fmt: skip
    assert not any(line.startswith("#") for line in path.read_text().splitlines())
