"""The stand-in's disk memo gives exactly the arrays of a fresh build, and a bad memo file is
rebuilt, not trusted."""

import dataclasses

import numpy as np

from headprep.flame import standin


def _arrays(model) -> dict[str, np.ndarray]:
    out = {f.name: getattr(model, f.name) for f in dataclasses.fields(model)}
    out = {k: v for k, v in out.items() if isinstance(v, np.ndarray)}
    out |= {f"mask:{k}": v for k, v in model.masks.items()}
    return out


def _same(a, b) -> bool:
    return a.keys() == b.keys() and all(a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]) for k in a)


def test_memo_equals_fresh_build_and_bad_file_is_rebuilt(tmp_path, monkeypatch):
    monkeypatch.setattr(standin, "_CACHE", {})
    monkeypatch.setenv("HEADPREP_STANDIN_CACHE", "off")
    fresh = _arrays(standin.make_standin(3))
    assert not list(tmp_path.iterdir())
    monkeypatch.setenv("HEADPREP_STANDIN_CACHE", str(tmp_path))
    monkeypatch.setattr(standin, "_CACHE", {})
    assert _same(_arrays(standin.make_standin(3)), fresh)  # built, then written
    (memo,) = tmp_path.glob("standin-seed3-*.npz")
    monkeypatch.setattr(standin, "_CACHE", {})
    monkeypatch.setattr(standin, "_build_arrays", lambda seed: (_ for _ in ()).throw(AssertionError))
    assert _same(_arrays(standin.make_standin(3)), fresh)  # read back, not rebuilt
    memo.write_bytes(b"not an npz")
    monkeypatch.undo()
    monkeypatch.setenv("HEADPREP_STANDIN_CACHE", str(tmp_path))
    monkeypatch.setattr(standin, "_CACHE", {})
    assert _same(_arrays(standin.make_standin(3)), fresh)  # corrupt: rebuilt (and rewritten)
    assert memo.stat().st_size > 1000
