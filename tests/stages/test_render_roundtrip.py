"""render Output: save/load round trip, contract checks, byte-identical reruns."""

import dataclasses

import numpy as np
import pytest
from render_testlib import rng0

from headprep.errors import ContractError
from headprep.stages import render
from headprep.tolerances import STORE

SMALL = dict(image_size=192, yaws_deg=(-15.0, 0.0, 15.0), pitches_deg=(15.0,))


def _save(out, path):
    path.mkdir()
    out.save(path)
    return path


FILES = ["artifact.npz", "output.json", "qa_render.png", "rgb_lit.webp", "rgb_unlit.webp"]


@pytest.mark.parametrize("keep", [(), render.OPTIONAL])
def test_save_load_round_trip(head_render, tmp_path, keep):
    """Exact but for depth (float16: relative error <= STORE.depth_rel); the optional arrays
    come back only when kept (then exactly)."""
    out = dataclasses.replace(head_render, keep=keep)
    back = render.Output.load(_save(out, tmp_path / "a"))
    for f in dataclasses.fields(render.Output):
        a, b = getattr(out, f.name), getattr(back, f.name)
        if f.name in render.OPTIONAL and f.name not in keep:
            assert b is None, f.name
        elif f.name == "depth":  # on a grid of 2^-13 of the largest depth (render docstring)
            assert b.dtype == np.float32 and ((b > 0) == (a > 0)).all()
            bound = STORE.depth_rel * float(a.max()) + 1e-7 * a
            assert (np.abs(b.astype(np.float64) - a) <= bound).all()
        elif isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and np.array_equal(a, b), f.name
        else:
            assert a == b, f.name
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == FILES
    size = sum(p.stat().st_size for p in (tmp_path / "a").iterdir())
    assert size < (0.2 if not keep else 0.9) * sum(
        getattr(out, n).nbytes for n in out.array_fields() if getattr(out, n) is not None
    )


def test_depth_codec_error_is_bounded_in_any_unit():
    """Error <= STORE.depth_rel x the largest depth (+ float32 rounding); background stays 0."""
    rng = np.random.default_rng(0)
    for scale in (1e-3, 1.0, 700.0, 7e5):  # km .. um
        d = (rng.uniform(0.5, 1.5, (2, 8, 8)) * scale).astype(np.float32)
        d[0, 0, 0] = 0.0
        back = render.decode_depth(*render.encode_depth(d))
        assert back.dtype == np.float32 and back[0, 0, 0] == 0.0 and (back[d > 0] > 0).all()
        err = np.abs(back.astype(np.float64) - d)
        assert (err <= STORE.depth_rel * d.max() + 1e-7 * d).all()


@pytest.mark.parametrize("backend", ["embree", "auto"])
def test_same_input_gives_identical_bytes(head, tmp_path, backend):
    cfg = render.Config(backend=backend, **SMALL)
    a = render.run(cfg, {}, head[0], rng=rng0())
    b = render.run(cfg, {}, head[0], rng=np.random.default_rng(123))  # rng is unused
    pa, pb = _save(a, tmp_path / "a"), _save(b, tmp_path / "b")
    for name in FILES:
        assert (pa / name).read_bytes() == (pb / name).read_bytes(), name


def test_compressed_artifact_loads_the_same(head, tmp_path):
    plain = render.run(render.Config(keep=("face_id",), **SMALL), {}, head[0], rng=rng0())
    packed = dataclasses.replace(plain, compress=True)
    p1, p2 = _save(plain, tmp_path / "plain"), _save(packed, tmp_path / "packed")
    assert (p2 / "artifact.npz").stat().st_size <= (p1 / "artifact.npz").stat().st_size
    back, back1 = render.Output.load(p2), render.Output.load(p1)
    assert np.array_equal(back.depth, back1.depth) and np.array_equal(back.face_id, plain.face_id)
    assert render.Config(compress=True).semantic_dict() == render.Config().semantic_dict()
    assert render.Config(keep=("bary",)).semantic_dict() != render.Config().semantic_dict()


def test_contract_violations_are_refused(head_render):
    with pytest.raises(ContractError, match="E301.*depth"):
        dataclasses.replace(head_render, depth=head_render.depth.astype(np.float64))
    bad = head_render.face_id.copy()
    bad[0, 0, 0] = head_render.n_faces
    with pytest.raises(ContractError, match="face_id"):
        dataclasses.replace(head_render, face_id=bad)
