"""GANHead parameter export: the documented relation reproduces the fit in the scan frame."""

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from headprep.fit.ganhead_params import (
    from_ganhead,
    ganhead_vertices,
    load_ganhead_pkl,
    save_ganhead_pkl,
    scan_to_ganhead,
    to_ganhead,
)
from headprep.geometry.frames import similarity
from headprep.scan.load import Scan
from headprep.stages.fit_flame import Output

REL = 1e-5  # the round-trip tolerance, relative to the scan's extent


def synthetic_output(flame, seed: int, unit: str) -> tuple[Output, Scan]:
    """An Output with random parameters and a random scan -> FLAME similarity."""
    rng = np.random.default_rng(seed)
    u = {"mm": 1e-3, "m": 1.0, "cm": 1e-2}[unit]
    T = similarity(
        u * rng.uniform(0.9, 1.1), Rotation.random(random_state=seed).as_matrix(), rng.normal(size=3) * 0.05
    )
    pose = {
        n: rng.normal(size=3) * 0.2
        for n in ("global_orient", "neck_pose", "jaw_pose", "leye_pose", "reye_pose")
    }
    betas, expr, transl = rng.normal(size=100), rng.normal(size=50), rng.normal(size=3) * 0.02
    layer = flame.layer()
    t = lambda a: torch.as_tensor(a)[None]  # noqa: E731
    from headprep.flame.model import FlameParams

    params = FlameParams(t(betas), t(expr), *(t(pose[n]) for n in pose), transl=t(transl))
    with torch.no_grad():
        verts = layer(params)["vertices"][0].numpy()
    out = Output(
        betas=betas,
        expression=expr,
        **pose,
        transl=transl,
        scale=float(np.cbrt(np.linalg.det(T[:3, :3]))),
        T_scan_to_flame=T,
        vertices=verts,
        faces=flame.faces,
        lmk_residual_mm=np.zeros(68),
        lmk_rms_mm=0.0,
        s2m_median_mm=0.0,
        s2m_p90_mm=0.0,
        face_coverage=1.0,
        iterations=(1, 1, 1),
        unit_source="declared",
        flags=(),
        plausible=True,
    )
    scan_pts = out.vertices_in_scan() + rng.normal(size=verts.shape) * 0.01 / u
    scan = Scan("synthetic", scan_pts, flame.faces, unit=unit)
    return out, scan


def test_round_trip_reproduces_the_fit_in_the_scan_frame(rand_flame, tmp_path):
    for seed, unit in ((0, "mm"), (1, "m"), (2, "cm")):
        out, scan = synthetic_output(rand_flame, seed, unit)
        d = to_ganhead(out, rand_flame, scan)
        assert d["scale"].shape == (1,) and d["transl"].shape == (1, 3)
        assert d["pose"].shape == (15,) and d["betas"].shape == (150,)
        path = tmp_path / f"{seed}_flame.pkl"
        save_ganhead_pkl(path, d)
        loaded = load_ganhead_pkl(path)
        got = from_ganhead(loaded, rand_flame, scan)
        want = out.vertices_in_scan()
        np.testing.assert_allclose(got, want, rtol=0, atol=REL * scan.extent)
        # the relation itself, in the GANHead frame (metres, y/z negated, z-centred)
        np.testing.assert_allclose(
            ganhead_vertices(loaded, rand_flame),
            scan_to_ganhead(scan, want),
            rtol=0,
            atol=REL * scan.extent * scan.unit_to_m,
        )


def test_ganhead_frame_is_flipped_and_z_centred(rand_flame):
    _, scan = synthetic_output(rand_flame, 3, "mm")
    g = scan_to_ganhead(scan, scan.vertices)
    np.testing.assert_allclose(g[:, 0], scan.vertices[:, 0] * 1e-3, rtol=0, atol=1e-12)
    np.testing.assert_allclose(g[:, 1], -scan.vertices[:, 1] * 1e-3, rtol=0, atol=1e-12)
    np.testing.assert_allclose(g[:, 2].max() + g[:, 2].min(), 0.0, rtol=0, atol=1e-12)


def test_pkl_loader_refuses_foreign_globals(tmp_path):
    import pickle

    import pytest

    path = tmp_path / "evil_flame.pkl"
    path.write_bytes(pickle.dumps({"scale": np.ones(1), "x": print}))
    with pytest.raises(pickle.UnpicklingError):
        load_ganhead_pkl(path)
