"""render Output: save/load round trip, contract checks, byte-identical reruns."""

import dataclasses

import numpy as np
import pytest
from render_testlib import rng0

from headprep.errors import ContractError
from headprep.stages import render

SMALL = dict(image_size=192, yaws_deg=(-15.0, 0.0, 15.0), pitches_deg=(15.0,))


def _save(out, path):
    path.mkdir()
    out.save(path)
    return path


def test_save_load_round_trip(head_render, tmp_path):
    out = head_render
    back = render.Output.load(_save(out, tmp_path / "a"))
    for f in dataclasses.fields(render.Output):
        a, b = getattr(out, f.name), getattr(back, f.name)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and np.array_equal(a, b), f.name
        else:
            assert a == b, f.name
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == [
        "artifact.npz",
        "output.json",
        "qa_render.png",
    ]


@pytest.mark.parametrize("backend", ["embree", "auto"])
def test_same_input_gives_identical_bytes(head, tmp_path, backend):
    cfg = render.Config(backend=backend, **SMALL)
    a = render.run(cfg, {}, head[0], rng=rng0())
    b = render.run(cfg, {}, head[0], rng=np.random.default_rng(123))  # rng is unused
    pa, pb = _save(a, tmp_path / "a"), _save(b, tmp_path / "b")
    for name in ("artifact.npz", "output.json", "qa_render.png"):
        assert (pa / name).read_bytes() == (pb / name).read_bytes(), name


def test_compressed_artifact_loads_the_same(head, tmp_path):
    plain = render.run(render.Config(**SMALL), {}, head[0], rng=rng0())
    packed = dataclasses.replace(plain, compress=True)
    p1, p2 = _save(plain, tmp_path / "plain"), _save(packed, tmp_path / "packed")
    assert (p2 / "artifact.npz").stat().st_size < 0.5 * (p1 / "artifact.npz").stat().st_size
    back = render.Output.load(p2)
    assert np.array_equal(back.depth, plain.depth) and np.array_equal(back.face_id, plain.face_id)
    assert render.Config(compress=True).semantic_dict() == render.Config().semantic_dict()


def test_contract_violations_are_refused(head_render):
    with pytest.raises(ContractError, match="E301.*depth"):
        dataclasses.replace(head_render, depth=head_render.depth.astype(np.float64))
    bad = head_render.face_id.copy()
    bad[0, 0, 0] = head_render.n_faces
    with pytest.raises(ContractError, match="face_id"):
        dataclasses.replace(head_render, face_id=bad)
