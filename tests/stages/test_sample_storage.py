"""Compact storage of sample and skin-targets (issue 16): what the next stage and the trainer
read from a loaded output equals what they read from the computed one, exactly where the
storage is exact and within headprep.tolerances.STORE where it is float16 / quantised."""

import numpy as np

from headprep.stages import sample as sample_stage
from headprep.stages import skin_targets as skin
from headprep.tolerances import STORE
from headprep.train.data_sources import scan_from_outputs


def _skin(sample, case, flame):
    return skin.run(
        skin.Config(),
        {"sample": sample, "fit-flame": case.fit},
        case.scan,
        rng=np.random.default_rng(0),
        flame=flame,
    )


def test_skin_targets_of_a_loaded_sample_are_identical(small_sample, case, toy_flame, tmp_path):
    small_sample.save(tmp_path)
    loaded = sample_stage.Output.load(tmp_path)
    a, b = _skin(small_sample, case, toy_flame), _skin(loaded, case, toy_flame)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a.save(tmp_path / "a")
    b.save(tmp_path / "b")
    assert (tmp_path / "a" / "artifact.npz").read_bytes() == (tmp_path / "b" / "artifact.npz").read_bytes()


def test_training_data_from_loaded_outputs_is_within_the_storage_tolerance(
    small_sample, case, toy_flame, tmp_path
):
    targets = _skin(small_sample, case, toy_flame)
    (tmp_path / "s").mkdir()
    (tmp_path / "k").mkdir()
    small_sample.save(tmp_path / "s")
    targets.save(tmp_path / "k")
    ls, lk = sample_stage.Output.load(tmp_path / "s"), skin.Output.load(tmp_path / "k")
    want = scan_from_outputs("s", small_sample, case.fit, targets, toy_flame, with_views=True)
    got = scan_from_outputs("s", ls, case.fit, lk, toy_flame, with_views=True)
    exact = (
        "occ_points",
        "occ_labels",
        "occ_uniform",
        "surface_points",
        "nn_face",
        "view_rgb",
        "view_normal",
    )
    for name in (*exact, "view_mask", "view_global_orient"):
        x, y = getattr(want, name), getattr(got, name)
        assert x.dtype == y.dtype and np.array_equal(x, y), name
    np.testing.assert_allclose(got.surface_colors, want.surface_colors, rtol=0, atol=STORE.color_abs)
    np.testing.assert_allclose(got.surface_normals, want.surface_normals, rtol=0, atol=STORE.normal_abs)
    np.testing.assert_allclose(got.nn_bary, want.nn_bary, rtol=0, atol=STORE.bary_abs)
    np.testing.assert_allclose(got.nn_dist, want.nn_dist, rtol=STORE.dist_rel, atol=STORE.dist_abs)
    # the loss's nearness test (dist^2 < flame_max_sq_dist) flips only within the tolerance
    for thr in (0.01, 0.05):
        flip = (got.nn_dist**2 < thr) != (want.nn_dist**2 < thr)
        assert np.all(np.abs(want.nn_dist[flip] - np.sqrt(thr)) <= STORE.dist_rel * np.sqrt(thr) + 1e-7)


def test_compact_sample_and_skin_entries_are_a_fraction_of_the_arrays(
    small_sample, case, toy_flame, tmp_path
):
    targets = _skin(small_sample, case, toy_flame)
    for out, d in ((small_sample, tmp_path / "s"), (targets, tmp_path / "k")):
        d.mkdir()
        out.save(d)
        raw = sum(v.nbytes for v in vars(out).values() if isinstance(v, np.ndarray))
        stored = sum(p.stat().st_size for p in d.iterdir() if not p.name.startswith("qa_"))
        assert stored < 0.6 * raw, (d.name, stored, raw)
