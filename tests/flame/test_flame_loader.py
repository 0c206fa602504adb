"""The real-file loader on files written the way the FLAME / TF_FLAME / DECA / MICA files are.

The FLAME-format model pickle is written by a subprocess that has fake ``chumpy.ch.Ch`` and
``chumpy.reordering.Select`` modules on its path, with a Python-2-style protocol-2 pickler
(byte strings as BINSTRING, latin-1), legacy ``numpy.core`` / ``scipy.sparse.csc`` global
paths, a scipy csc ``J_regressor`` and ``4294967295`` as the root parent. It is loaded here,
where no ``chumpy`` module exists.
"""

import importlib.util
import logging
import pickle
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

from headprep.errors import FlameFileError
from headprep.flame import loader
from headprep.flame.loader import load_flame_files

FAKE_CH = '''
import numpy as np

class Ch(object):
    """Pickles like chumpy 0.70: __getstate__ drops _parents and _cache."""
    def __init__(self, x=None):
        if x is not None:
            self.x = np.asarray(x)
        self._depends_on_deps = set()
        self._dirty_vars = set(["x"])
        self._itr = 0
        self._make_dense = False
        self._make_sparse = False
        self._status = "undefined"
        self._parents = {}
        self._cache = {"r": None}

    def __getstate__(self):
        return {k: v for k, v in self.__dict__.items() if k not in ("_parents", "_cache")}
'''
FAKE_REORDERING = """
from chumpy.ch import Ch

class Select(Ch):
    def __init__(self, a, idxs, preferred_shape=None):
        Ch.__init__(self)
        self.a, self.idxs, self.preferred_shape = a, idxs, preferred_shape
"""
WRITER = '''
import struct, sys
from pathlib import Path
import numpy as np
import scipy.sparse as sp
from chumpy.ch import Ch
from chumpy.reordering import Select

out = Path(sys.argv[1])

class Py2Pickler(pickle._Pickler):
    """Writes bytes and str as Python-2 byte strings (SHORT_BINSTRING / BINSTRING)."""
    dispatch = pickle._Pickler.dispatch.copy()

    def save_py2_str(self, obj):
        data = obj.encode("latin1") if isinstance(obj, str) else obj
        if len(data) < 256:
            self.write(pickle.SHORT_BINSTRING + bytes([len(data)]) + data)
        else:
            self.write(pickle.BINSTRING + struct.pack("<i", len(data)) + data)
        self.memoize(obj)

    dispatch[bytes] = save_py2_str
    dispatch[str] = save_py2_str

def py2_dump(obj, path, protocol=2):
    with open(path, "wb") as f:
        Py2Pickler(f, protocol=protocol).dump(obj)
    data = path.read_bytes()
    for new, old in ((b"cnumpy._core.multiarray\\n", b"cnumpy.core.multiarray\\n"),
                     (b"cscipy.sparse._csc\\n", b"cscipy.sparse.csc\\n")):
        data = data.replace(new, old)  # the global paths of files written by numpy 1 / old scipy
    path.write_bytes(data)

a = random_flame_arrays(int(sys.argv[2]), V=5023, F=9976)
perm = np.random.default_rng(0).permutation(a["posedirs"].size)
flat = np.zeros(a["posedirs"].size)
flat[perm] = a["posedirs"].ravel()  # Select(a=Ch(flat), idxs=perm) == posedirs
model = {
    "v_template": Ch(a["v_template"]), "f": a["f"], "shapedirs": Ch(a["shapedirs"]),
    "posedirs": Select(Ch(flat), perm, a["posedirs"].shape), "weights": Ch(a["weights"]),
    "J_regressor": sp.csc_matrix(a["J_regressor"]), "kintree_table": a["kintree_table"],
    "J": Ch(a["J_regressor"] @ a["v_template"]), "bs_style": "lbs", "bs_type": "lrotmin",
}
py2_dump(model, out / "generic_model.pkl")
py2_dump({"lmk_face_idx": a["lmk_face_idx"], "lmk_b_coords": a["lmk_b_coords"]},
         out / "flame_static_embedding_68.pkl")
py2_dump({"J": Ch(a["v_template"][:5])}, out / "protocol1_ch.pkl", protocol=1)
with open(out / "FLAME_masks.pkl", "wb") as f:  # MICA's file: a Python-3 pickle of int64 arrays
    pickle.dump({k: v.astype(np.int64) for k, v in a["masks"].items()}, f, protocol=4)
expected = {k: v for k, v in a.items() if k != "masks"}
expected.update({"mask__" + k: v for k, v in a["masks"].items()})
np.savez(out / "expected.npz", **expected)
'''


@pytest.fixture(scope="module")
def flame_dir(tmp_path_factory, random_flame_arrays_source):
    """FLAME-format files written by a subprocess with fake chumpy modules on its sys.path."""
    root = tmp_path_factory.mktemp("flame_files")
    fake = root / "fake_site"
    (fake / "chumpy").mkdir(parents=True)
    (fake / "chumpy" / "__init__.py").write_text("")
    (fake / "chumpy" / "ch.py").write_text(textwrap.dedent(FAKE_CH))
    (fake / "chumpy" / "reordering.py").write_text(textwrap.dedent(FAKE_REORDERING))
    out = root / "flame"
    out.mkdir()
    env = {"PYTHONPATH": str(fake), "PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1"}
    script = random_flame_arrays_source + WRITER  # numpy + scipy only: no torch, no headprep
    subprocess.run([sys.executable, "-c", script, str(out), "11"], check=True, env=env, timeout=120)
    return out


@pytest.fixture(scope="module")
def expected(flame_dir):
    with np.load(flame_dir / "expected.npz") as z:
        return {k: z[k] for k in z.files}


def test_file_is_written_like_the_real_one(flame_dir):
    data = (flame_dir / "generic_model.pkl").read_bytes()
    assert data[:2] == b"\x80\x02"  # protocol 2
    for needle in (
        b"cchumpy.ch\nCh\n",
        b"cchumpy.reordering\nSelect\n",
        b"cnumpy.core.multiarray\n_reconstruct\n",
        b"cscipy.sparse.csc\ncsc_matrix\n",
        b"c__builtin__\nset\n",
        b"U\nv_template",
    ):
        assert needle in data, needle
    assert b"numpy._core" not in data and b"_codecs" not in data


def test_loads_flame_format_without_chumpy(flame_dir, expected):
    assert importlib.util.find_spec("chumpy") is None, "this test needs an environment without chumpy"
    model = load_flame_files(flame_dir)
    assert "chumpy" not in sys.modules
    exact = lambda a, b: np.testing.assert_array_equal(a, b, strict=True)  # noqa: E731
    exact(model.v_template, expected["v_template"])
    exact(model.shapedirs, expected["shapedirs"][:, :, :300])
    exact(model.exprdirs, expected["shapedirs"][:, :, 300:])
    exact(model.posedirs, expected["posedirs"])  # via chumpy Select
    exact(model.J_regressor, expected["J_regressor"])  # csc -> dense
    exact(model.weights, expected["weights"])
    exact(model.faces, expected["f"].astype(np.int64))
    exact(model.parents, np.array([-1, 0, 1, 1, 1], dtype=np.int64))
    exact(model.lmk_faces, expected["lmk_face_idx"].astype(np.int64))
    exact(model.lmk_bary, expected["lmk_b_coords"])
    assert sorted(model.masks) == ["face", "scalp"]
    exact(model.masks["face"], expected["mask__face"].astype(np.int64))
    assert model.shapedirs.flags.c_contiguous and model.exprdirs.flags.c_contiguous
    zero = model.layer()(__import__("headprep.flame.model", fromlist=["FlameParams"]).FlameParams.zeros())
    np.testing.assert_allclose(zero["vertices"][0].numpy(), expected["v_template"], rtol=0, atol=1e-12)


def test_protocol1_copyreg_reconstructor_path(flame_dir, expected):
    from headprep.flame.safe_pickle import load_pickle, to_plain

    data = (flame_dir / "protocol1_ch.pkl").read_bytes()
    assert b"ccopy_reg\n_reconstructor\n" in data
    out = to_plain(load_pickle(flame_dir / "protocol1_ch.pkl"), "protocol1_ch.pkl")
    np.testing.assert_array_equal(out["J"], expected["v_template"][:5])


def _deca_embedding(rng, full_as_torch: bool) -> dict:
    faces = rng.integers(0, 9976, (1, 68))
    bary = rng.dirichlet(np.ones(3), (1, 68))
    emb = {
        "static_lmk_faces_idx": rng.integers(0, 9976, 51),
        "static_lmk_bary_coords": rng.dirichlet(np.ones(3), 51),
        "dynamic_lmk_faces_idx": torch.as_tensor(rng.integers(0, 9976, (79, 17))),
        "dynamic_lmk_bary_coords": torch.as_tensor(rng.dirichlet(np.ones(3), (79, 17)), dtype=torch.float32),
        "full_lmk_faces_idx": faces,
        "full_lmk_bary_coords": bary,
    }
    if full_as_torch:  # non-contiguous views exercise storage offsets and strides
        emb["full_lmk_faces_idx"] = torch.as_tensor(np.concatenate([faces, faces + 1]).T.copy()).t()[:1]
        emb["full_lmk_bary_coords"] = torch.as_tensor(bary.transpose(0, 2, 1).copy()).transpose(1, 2)
    return emb, faces[0], bary[0]


@pytest.mark.parametrize("full_as_torch", [False, True])
def test_deca_landmark_embedding_npy(flame_dir, tmp_path, full_as_torch):
    d = tmp_path / "deca"
    d.mkdir()
    for name in ("generic_model.pkl", "FLAME_masks.pkl"):
        (d / name).symlink_to(flame_dir / name)
    emb, faces, bary = _deca_embedding(np.random.default_rng(3), full_as_torch)
    np.save(d / "landmark_embedding.npy", emb, allow_pickle=True)
    assert b"torch._utils" in (d / "landmark_embedding.npy").read_bytes()
    model = load_flame_files(d, embedding_file="landmark_embedding.npy")
    np.testing.assert_array_equal(model.lmk_faces, faces.astype(np.int64), strict=True)
    np.testing.assert_array_equal(model.lmk_bary, bary, strict=True)


def test_cache_roundtrip_and_key(flame_dir, tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    first = load_flame_files(flame_dir, cache_dir=cache)
    files = list(cache.glob("flame-*.npz"))
    assert len(files) == 1

    def no_pickle(*a, **k):
        raise AssertionError("cache miss: the pickle was read again")

    monkeypatch.setattr(loader, "read_model_file", no_pickle)
    second = load_flame_files(flame_dir, cache_dir=cache)
    assert first.content_hash() == second.content_hash() and second.name == first.name
    # another masks file -> another key (and a fresh conversion)
    monkeypatch.undo()
    d = tmp_path / "other"
    d.mkdir()
    for name in ("generic_model.pkl", "flame_static_embedding_68.pkl"):
        (d / name).symlink_to(flame_dir / name)
    (d / "FLAME_masks.pkl").write_bytes(pickle.dumps({"face": np.arange(10)}))
    third = load_flame_files(d, cache_dir=cache)
    assert len(list(cache.glob("flame-*.npz"))) == 2 and sorted(third.masks) == ["face"]


def test_missing_model_is_e501_with_where_to_get_it(tmp_path):
    with pytest.raises(FlameFileError) as err:
        load_flame_files(tmp_path)
    e = err.value
    assert e.code == "E501" and str(tmp_path / "generic_model.pkl") in e.message
    for words in ("flame.is.tue.mpg.de", "HEADPREP_FLAME_DIR", "flame.dir"):
        assert words in e.hint


def test_missing_embedding_and_dir_are_e501(tmp_path, write_small_flame):
    write_small_flame(tmp_path)
    (tmp_path / "flame_static_embedding_68.pkl").unlink()
    with pytest.raises(FlameFileError) as err:
        load_flame_files(tmp_path)
    assert err.value.code == "E501" and "TF_FLAME" in err.value.hint
    assert "data/flame_static_embedding_68.pkl" in err.value.hint
    with pytest.raises(FlameFileError) as err:
        load_flame_files(tmp_path / "nope")
    assert err.value.code == "E501" and "does not exist" in err.value.message


def test_missing_masks_warns_and_gives_empty_masks(tmp_path, write_small_flame, caplog):
    write_small_flame(tmp_path)
    (tmp_path / "FLAME_masks.pkl").unlink()
    with caplog.at_level(logging.WARNING, logger="headprep"):
        model = load_flame_files(tmp_path)
    assert model.masks == {}
    assert any("FLAME_masks.pkl" in r.getMessage() and "MICA" in r.getMessage() for r in caplog.records)


def _set(key, value):
    def edit(d):
        d[key] = value(d[key]) if callable(value) else value

    return edit


MALFORMED = {
    "shapedirs-300": ({"model": _set("shapedirs", lambda a: a[:, :, :300])}, "shapedirs"),
    "posedirs": ({"model": _set("posedirs", lambda a: a[:, :, :27])}, "posedirs"),
    "J_regressor-rows": ({"model": _set("J_regressor", lambda a: a * 2.0)}, "J_regressor"),
    "weights-rows": ({"model": _set("weights", lambda a: a * 0.5)}, "weights"),
    "millimetres": ({"model": _set("v_template", lambda a: a * 1000.0)}, "v_template"),
    "parents": ({"model": _set("kintree_table", lambda k: np.array([[-1, 0, 0, 1, 1], k[1]]))}, "parents"),
    "faces-range": ({"model": _set("f", lambda f: f + 1000)}, "f ids"),
    "nan": ({"model": _set("weights", lambda w: np.where(w > 0.9, np.nan, w))}, "weights"),
    "missing-key": ({"model": lambda d: {k: v for k, v in d.items() if k != "weights"}}, "weights"),
    "not-a-dict": ({"model": lambda d: [1, 2, 3]}, "dict"),
    "embedding-51": ({"embedding": lambda e: {k: v[:51] for k, v in e.items()}}, "51-point"),
    "embedding-keys": ({"embedding": lambda e: {"foo": 1}}, "not a landmark embedding"),
    "embedding-range": ({"embedding": _set("lmk_face_idx", lambda f: f + 100)}, "landmark face ids"),
    "mask-range": ({"masks": _set("face", lambda m: m + 60)}, "mask 'face'"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_files_are_e503(tmp_path, write_small_flame, case):
    edits, words = MALFORMED[case]
    write_small_flame(tmp_path, **edits)
    with pytest.raises(FlameFileError) as err:
        load_flame_files(tmp_path)
    e = err.value
    assert e.code == "E503", str(e)
    assert words in e.message, e.message
    assert str(tmp_path) in e.message  # names the file


def test_truncated_pickle_is_e503(tmp_path, write_small_flame):
    write_small_flame(tmp_path)
    data = (tmp_path / "generic_model.pkl").read_bytes()
    (tmp_path / "generic_model.pkl").write_bytes(data[: len(data) // 2])
    with pytest.raises(FlameFileError) as err:
        load_flame_files(tmp_path)
    assert err.value.code == "E503" and "generic_model.pkl" in err.value.message


def test_small_valid_folder_loads(tmp_path, write_small_flame):
    a = write_small_flame(tmp_path)
    model = load_flame_files(tmp_path, model_file="generic_model.pkl")
    np.testing.assert_array_equal(model.J_regressor, a["J_regressor"])
    assert model.faces.dtype == np.int64 and model.name.startswith("FLAME generic_model.pkl")
