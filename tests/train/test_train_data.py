"""Training-data contract, deterministic sampling, FLAME6 targets, the stage-output adapter."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from headprep.errors import ContractError
from headprep.flame.model import FlameParams
from headprep.geometry.frames import apply, flame_to_train
from headprep.train.dataset import FLAME_SIZES, ScanTrainData, Stage1Dataset, StepSampler, collate
from headprep.train.synthetic import posed_mesh, synthetic_scans


@pytest.fixture(scope="module")
def scans(rflame):
    return synthetic_scans(rflame, 2, seed=5, n_near=600, n_uniform=400, n_surface=300)


def test_synthetic_scans_are_consistent(rflame, scans):
    s = scans[0]
    assert s.occ_points.shape == (1000, 3) and s.occ_uniform.sum() == 400
    assert 0.2 < s.occ_labels[:600].mean() < 0.8  # near-surface points straddle the surface
    assert s.occ_labels[600:].mean() < 0.3  # the head fills a small part of the cube
    # nearest-surface targets point at the posed FLAME mesh (no hair) in the training frame
    fit = apply(flame_to_train(rflame.v_template), posed_mesh(rflame, s.flame, 0.0))
    near = np.einsum("nc,ncd->nd", s.nn_bary, fit[rflame.faces[s.nn_face]])
    np.testing.assert_allclose(np.linalg.norm(near - s.occ_points, axis=1), s.nn_dist, rtol=0, atol=1e-5)
    # same seed -> same bytes, other seed -> other points
    again = synthetic_scans(rflame, 1, seed=5, n_near=600, n_uniform=400, n_surface=300)[0]
    assert np.array_equal(again.occ_points, s.occ_points) and again.source_key == s.source_key
    other = synthetic_scans(rflame, 1, seed=6, n_near=600, n_uniform=400, n_surface=300)[0]
    assert not np.array_equal(other.occ_points, s.occ_points)


def test_contract_rejects_bad_data(scans):
    s = scans[0]
    fields = {k: getattr(s, k) for k in s.__dataclass_fields__}
    with pytest.raises(ContractError, match="E711"):
        ScanTrainData(**(fields | {"occ_labels": s.occ_labels[:-1]}))
    with pytest.raises(ContractError, match="betas"):
        ScanTrainData(**(fields | {"flame": {**s.flame, "betas": np.zeros(10)}}))
    with pytest.raises(ContractError, match="colours"):
        ScanTrainData(**(fields | {"surface_colors": s.surface_colors + 2}))
    with pytest.raises(ContractError, match="together"):
        ScanTrainData(**(fields | {"nn_bary": None}))


def test_items_are_deterministic_and_split_near_uniform(scans):
    ds = Stage1Dataset.from_scans(scans, 20, 5, with_nn=True)
    a, b, c = ds[(1, 7)], ds[(1, 7)], ds[(1, 8)]
    assert torch.equal(a["points"], b["points"]) and not torch.equal(a["points"], c["points"])
    s = scans[1]
    uniform = {tuple(p) for p in s.occ_points[s.occ_uniform]}
    flags = [tuple(p.tolist()) in uniform for p in a["points"].numpy()]
    assert flags == [False] * 20 + [True] * 5
    batch = collate([ds[(0, 1)], ds[(1, 2)]])
    assert batch.points.shape == (2, 25, 3) and batch.flame.betas.shape == (2, 100)
    assert batch.nn_face.dtype == torch.int64 and batch.seed == 1
    # the dataset key depends on the scans' identities only
    assert ds.key() == Stage1Dataset.from_scans(scans, 99, 1).key()
    assert ds.key() != Stage1Dataset.from_scans(scans[:1], 20, 5).key()


def test_sampler_is_a_function_of_the_step():
    full = StepSampler(3, 2, 10, seed=9, start_step=0, end_step=40)
    part = StepSampler(3, 2, 10, seed=9, start_step=17, end_step=40)
    assert list(full)[17:] == list(part)
    assert full.epoch_of(14) == 0 and full.epoch_of(15) == 1  # epoch = 30 items = 15 steps
    epoch0 = [i for step in range(15) for i, _ in full.batch(step)]
    assert sorted(epoch0) == sorted([0, 1, 2] * 10)


def test_flame6_barycentric_targets_match_vertex_attributes(rflame):
    from headprep.model.config import ModelConfig
    from headprep.model.ganhead import GANHead

    model = GANHead(ModelConfig.tiny(), rflame, 1)
    f = model.flame6
    face = torch.tensor([[3, 10]])
    corner = torch.tensor([[[1.0, 0, 0], [0, 0, 1.0]]])  # exactly at a vertex
    w, P, E = model.flame6.surface_attributes(face, corner)
    v = f.faces[face][..., [0, 2]].diagonal(dim1=-2, dim2=-1)  # corner 0 of face 3, corner 2 of face 10
    torch.testing.assert_close(w, f.weights[v], rtol=0, atol=1e-7)
    torch.testing.assert_close(
        P[0, 0], 6.0 * torch.as_tensor(rflame.posedirs[v[0, 0]].T, dtype=torch.float32), rtol=0, atol=1e-7
    )
    torch.testing.assert_close(
        E[0, 1],
        6.0 * torch.as_tensor(rflame.exprdirs[v[0, 1], :, :50], dtype=torch.float32),
        rtol=0,
        atol=1e-7,
    )


def _stage_outputs(rflame, s):
    """Hand-built sample / fit-flame Outputs of a synthetic scan, skin targets by the real stage."""
    from headprep.stages import fit_flame, sample, skin_targets

    n, m = len(s.occ_points), len(s.surface_points)
    n_near = int((~s.occ_uniform).sum())
    T = flame_to_train(rflame.v_template)
    samp = sample.Output(
        occ_points=s.occ_points,
        occ_labels=s.occ_labels.astype(np.uint8),
        occ_winding=s.occ_labels.copy(),
        surf_points=s.surface_points,
        surf_normals=s.surface_normals,
        surf_colors=s.surface_colors,
        surf_face_ids=np.zeros(m, np.int64),
        view_rgb=np.zeros((1, 8, 8, 3), np.uint8),
        view_normal=np.zeros((1, 8, 8, 3), np.uint8),
        view_mask=np.zeros((1, 8, 8), bool),
        view_yaw=np.zeros(1),
        view_global_orient=np.zeros((1, 3)),
        T_scan_to_train=T,
        T_flame_to_train=T,
        root_joint=np.zeros(3),
        qa_slice=np.zeros((8, 8), np.float32),
        n_near_face=n_near // 2,
        n_near_rest=n_near - n_near // 2,
        face_region="z_half",
        surface_sampling="area",
        color_source="vertex",
        orientation_sign=1.0,
        inside_threshold=0.5,
        view_extent=1.0,
    )
    fit = fit_flame.Output(
        **{
            k: s.flame[k]
            for k in (
                "betas",
                "expression",
                "global_orient",
                "neck_pose",
                "jaw_pose",
                "leye_pose",
                "reye_pose",
                "transl",
            )
        },
        scale=1.0,
        T_scan_to_flame=np.eye(4),
        vertices=posed_mesh(rflame, s.flame, 0.0),
        faces=rflame.faces,
        lmk_residual_mm=np.zeros(68),
        lmk_rms_mm=0.0,
        s2m_median_mm=0.0,
        s2m_p90_mm=0.0,
        face_coverage=1.0,
        iterations=(1,),
        unit_source="declared",
        flags=(),
        plausible=True,
    )
    skin = skin_targets.run(
        skin_targets.Config(),
        {"sample": samp, "fit-flame": fit},
        SimpleNamespace(scan_id="x"),
        rng=np.random.default_rng(0),
        flame=rflame,
    )
    assert n == len(skin.occ_face_ids)
    return samp, fit, skin


def test_adapter_reads_stage_outputs(rflame, scans):
    from headprep.train.data_sources import scan_from_outputs

    s = scans[0]
    samp, fit, skin = _stage_outputs(rflame, s)
    got = scan_from_outputs("x", samp, fit, skin, rflame, source_key="k")
    assert np.array_equal(got.occ_points, s.occ_points) and np.array_equal(got.occ_uniform, s.occ_uniform)
    assert np.array_equal(got.occ_labels, s.occ_labels)
    for k, v in s.flame.items():
        np.testing.assert_allclose(got.flame[k], v, rtol=0, atol=0)
    np.testing.assert_allclose(got.nn_dist, s.nn_dist, rtol=0, atol=1e-5)  # the stage's exact nearest points
    bad = SimpleNamespace(**{**samp.__dict__, "T_flame_to_train": np.eye(4)})  # another model's frame
    with pytest.raises(ContractError, match="E711"):
        scan_from_outputs("x", bad, fit, skin, rflame)


def test_cache_dataset_end_to_end(rflame, scans, tmp_path):
    from headprep.cache import Cache
    from headprep.scan.manifest import ScanRow, write_manifest
    from headprep.train.data_sources import cache_dataset
    from headprep.train.run_config import DataConfig, Stage1RunConfig

    cache = Cache(tmp_path / "cache")
    rows = []
    for i, s in enumerate(scans):
        sid = f"scan{i}"
        rows.append(ScanRow(scan_id=sid, mesh=f"{sid}.obj"))
        for stage, out in zip(("sample", "fit-flame", "skin-targets"), _stage_outputs(rflame, s)):
            cache.write(stage, sid, f"{stage}-{i}".ljust(64, "0"), out.save, {"created": 1.0})
    manifest = write_manifest(rows, tmp_path / "manifest.csv")
    cfg = Stage1RunConfig.tiny().model_copy(
        update={"data": DataConfig(source="cache", cache_dir=str(tmp_path / "cache"), manifest=str(manifest))}
    )
    ds = cache_dataset(cfg, rflame, with_nn=True)
    assert ds.scan_ids == ["scan0", "scan1"] and not ds.loaded.keys()  # lazy until used
    ds.loaded.size = 1
    key = ds.key()
    item = ds[(1, 3)]
    assert item["points"].shape == (cfg.train.points_near + cfg.train.points_uniform, 3)
    assert "nn_face" in item and ds.key() == key
    ds[(0, 3)]
    assert ds.loaded.keys() == [0]  # least recently used scan dropped
    assert torch.equal(ds[(1, 3)]["points"], item["points"])  # reloaded identically


def test_nearest_vertex_matches_brute_force():
    from headprep.model.losses import nearest_vertex

    g = torch.Generator().manual_seed(0)
    pts, verts = torch.rand(2, 300, 3, generator=g), torch.rand(2, 50, 3, generator=g)
    idx, d2 = nearest_vertex(pts, verts, chunk=64)
    full = ((pts[:, :, None] - verts[:, None]) ** 2).sum(-1)
    assert torch.equal(idx, full.argmin(-1))
    torch.testing.assert_close(d2, full.min(-1).values, rtol=0, atol=1e-6)


def test_batches_check_their_shapes_when_built():
    """The jaxtyping batch classes reject a field of the wrong rank or a size that disagrees."""
    import jaxtyping

    from headprep.model.batch import Stage1Batch, Stage2Batch

    flame = FlameParams(**{k: torch.zeros(2, n, dtype=torch.float64) for k, n in FLAME_SIZES.items()})
    ok = dict(index=torch.arange(2), points=torch.zeros(2, 5, 3), labels=torch.zeros(2, 5), flame=flame)
    Stage1Batch(**ok)
    with pytest.raises(jaxtyping.TypeCheckError):
        Stage1Batch(**(ok | {"points": torch.zeros(2, 5, 4)}))  # not 3-d points
    with pytest.raises(jaxtyping.TypeCheckError):
        Stage1Batch(**(ok | {"labels": torch.zeros(2, 6)}))  # N disagrees with points
    with pytest.raises(jaxtyping.TypeCheckError):
        Stage1Batch(**ok, nn_face=torch.zeros(2, 5))  # face ids must be integers
    f3 = torch.zeros(2, 7, 3)
    ok2 = dict(
        index=torch.arange(2),
        flame=flame,
        surf_points=f3,
        surf_normals=f3,
        surf_colors=f3,
        view_orient=torch.zeros(2, 3),
        pix_canonical=torch.zeros(2, 4, 3),
        pix_rgb=torch.zeros(2, 4, 3),
        pix_normal=torch.zeros(2, 4, 3),
        pix_weight=torch.zeros(2, 4),
    )
    Stage2Batch(**ok2).to("cpu")
    with pytest.raises(jaxtyping.TypeCheckError):
        Stage2Batch(**(ok2 | {"pix_weight": torch.zeros(3, 4)}))  # B disagrees
