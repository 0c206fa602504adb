"""The restricted unpickler refuses code-running pickles (E502) before anything runs."""

import builtins
import io
import os
import pickle
import subprocess
from collections import OrderedDict

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from headprep.errors import FlameFileError
from headprep.flame import safe_pickle
from headprep.flame.loader import load_flame_files


class Reduce:
    """Pickles as ``func(*args)``: what a malicious pickle runs on load."""

    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


def protocol0_call(module: str, name: str, arg: str) -> bytes:
    """A hand-written protocol-0 pickle calling ``module.name(arg)``."""
    return f"c{module}\n{name}\n(S{arg!r}\ntR.".encode()


def assert_refused(err, path, global_name: str) -> None:
    e = err.value
    assert e.code == "E502", str(e)
    assert str(path) in e.message and global_name in e.message, e.message


@pytest.fixture
def marker(tmp_path):
    m = tmp_path / "pwned"
    yield m
    assert not m.exists(), "the payload ran"


def test_os_system_is_refused(tmp_path, marker):
    path = tmp_path / "generic_model.pkl"
    path.write_bytes(protocol0_call("os", "system", f"touch {marker}"))
    with pytest.raises(FlameFileError) as err:
        safe_pickle.load_pickle(path)
    assert_refused(err, path, "'os.system'")


def test_os_system_refused_through_the_loader(tmp_path, marker):
    (tmp_path / "generic_model.pkl").write_bytes(
        pickle.dumps(Reduce(os.system, f"touch {marker}"), protocol=2)
    )
    (tmp_path / "flame_static_embedding_68.pkl").write_bytes(pickle.dumps({}))
    with pytest.raises(FlameFileError) as err:
        load_flame_files(tmp_path)
    assert_refused(err, tmp_path / "generic_model.pkl", f"'{os.system.__module__}.system'")


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_builtins_eval_is_refused(tmp_path, marker, protocol):
    path = tmp_path / "evil.pkl"
    code = f"__import__('os').system('touch {marker}')"
    path.write_bytes(pickle.dumps({"v_template": Reduce(builtins.eval, code)}, protocol=protocol))
    with pytest.raises(FlameFileError) as err:
        safe_pickle.load_pickle(path)
    # protocol <= 2 writes Python 2 module names (fix_imports)
    assert_refused(err, path, "'builtins.eval'" if protocol > 2 else "'__builtin__.eval'")


def test_subprocess_popen_is_refused(tmp_path, marker):
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps([1, Reduce(subprocess.Popen, ["touch", str(marker)])], protocol=3))
    with pytest.raises(FlameFileError) as err:
        safe_pickle.load_pickle(path)
    assert_refused(err, path, "'subprocess.Popen'")


def test_payload_hidden_in_npy_is_refused(tmp_path, marker, write_small_flame):
    write_small_flame(tmp_path)
    path = tmp_path / "landmark_embedding.npy"
    arr = np.array([{"full_lmk_faces_idx": Reduce(os.system, f"touch {marker}")}], dtype=object)
    np.save(path, arr, allow_pickle=True)
    with pytest.raises(FlameFileError) as err:
        safe_pickle.load_npy(path)
    assert_refused(err, path, "system'")
    with pytest.raises(FlameFileError) as err:
        load_flame_files(tmp_path, embedding_file="landmark_embedding.npy")
    assert_refused(err, path, "system'")


def test_payload_hidden_in_torch_storage_bytes_is_refused(tmp_path, marker):
    # A legacy torch stream whose object pickle calls os.system, fed to _load_from_bytes.
    inner = b"".join(pickle.dumps(x, protocol=2) for x in (0x1950A86A20F9469CFC6C, 1001, {}))
    inner += protocol0_call("os", "system", f"touch {marker}")
    outer = b"\x80\x02ctorch.storage\n_load_from_bytes\nC" + bytes([len(inner)]) + inner + b"\x85R."
    path = tmp_path / "evil.pkl"
    path.write_bytes(outer)
    with pytest.raises(FlameFileError) as err:
        safe_pickle.load_pickle(path)
    assert_refused(err, path, "'os.system'")


@pytest.mark.parametrize(
    ("module", "name"),
    [
        ("numpy.testing._private.utils", "runstring"),  # numpy does host exec gadgets
        ("numpy", "load"),
        ("scipy.sparse", "load_npz"),
        ("torch", "load"),
        ("torch.serialization", "load"),
        ("builtins", "getattr"),
        ("__builtin__", "__import__"),
        ("pickle", "loads"),
    ],
)
def test_other_globals_of_allowed_packages_are_refused(tmp_path, marker, module, name):
    path = tmp_path / "evil.pkl"
    path.write_bytes(protocol0_call(module, name, f"touch {marker}"))
    with pytest.raises(FlameFileError) as err:
        safe_pickle.load_pickle(path)
    assert_refused(err, path, f"'{module}.{name}'")


def test_copyreg_reconstructor_only_rebuilds_stubs(tmp_path):
    path = tmp_path / "evil.pkl"
    path.write_bytes(b"ccopy_reg\n_reconstructor\n(ccollections\nOrderedDict\nc__builtin__\nobject\nNtR.")
    with pytest.raises(FlameFileError) as err:
        safe_pickle.load_pickle(path)
    assert_refused(err, path, "copy_reg._reconstructor")


def test_tensor_view_past_its_storage_is_e503(tmp_path):
    rebuild = torch._utils._rebuild_tensor_v2
    bad = Reduce(rebuild, torch.arange(3.0)._typed_storage(), 0, (10,), (1,), False, OrderedDict())
    path = tmp_path / "bad.pkl"
    path.write_bytes(pickle.dumps(bad, protocol=2))
    with pytest.raises(FlameFileError) as err:
        safe_pickle.load_pickle(path)
    assert err.value.code == "E503" and "runs past its storage" in err.value.message


def test_torch_tensors_in_npy_decode_without_torch_unpickler(tmp_path):
    base = torch.arange(24, dtype=torch.float32).reshape(4, 6)
    obj = {
        "t": base.t(),
        "slice": base[1:, 2:],
        "scalar": torch.tensor(3, dtype=torch.int64),
        "bf16": torch.arange(5, dtype=torch.bfloat16),
        "bool": torch.tensor([True, False]),
        "f16": torch.arange(4, dtype=torch.float16),
        "f64": torch.randn(2, 3, dtype=torch.float64),
        "empty": torch.zeros(0, 3),
        "np": np.arange(3),
    }
    path = tmp_path / "t.npy"
    np.save(path, obj, allow_pickle=True)
    out = safe_pickle.load_npy(path).item()
    for k, v in obj.items():
        ref = v.float().numpy() if k == "bf16" else (v.numpy() if isinstance(v, torch.Tensor) else v)
        np.testing.assert_array_equal(out[k], ref, strict=True)


def test_python3_protocol2_pickle_loads(tmp_path):
    # Python 3 writes bytes at protocol <= 2 as _codecs.encode(text, 'latin1').
    data = {
        "a": np.arange(6.0).reshape(2, 3),
        "s": {1, 2},
        "m": sp.csr_matrix(np.eye(3)),
        "c": sp.coo_matrix(np.eye(2) * 2),
        "x": np.float32(1.5),
    }
    path = tmp_path / "p2.pkl"
    path.write_bytes(pickle.dumps(data, protocol=2))
    assert b"_codecs" in path.read_bytes()
    out = safe_pickle.to_plain(safe_pickle.load_pickle(path), "p2.pkl")
    np.testing.assert_array_equal(out["a"], data["a"], strict=True)
    np.testing.assert_array_equal(out["m"], np.eye(3))
    np.testing.assert_array_equal(out["c"], np.eye(2) * 2)
    assert out["s"] == {1, 2} and out["x"] == np.float32(1.5)


def test_codecs_encode_other_than_latin1_is_refused(tmp_path):
    path = tmp_path / "evil.pkl"
    path.write_bytes(b"c_codecs\nencode\n(Vabc\nVrot13\ntR.")
    with pytest.raises(FlameFileError) as err:
        safe_pickle.load_pickle(path)
    assert err.value.code == "E502"


def test_unconvertible_chumpy_node_is_e503():
    stub = safe_pickle.RestrictedUnpickler(io.BytesIO(b""), "x").find_class("chumpy.ch_ops", "add")()
    stub.__setstate__({"a": 1, "b": 2})
    with pytest.raises(FlameFileError) as err:
        safe_pickle.to_plain({"shapedirs": stub}, "m.pkl")
    assert err.value.code == "E503" and "chumpy.ch_ops.add" in err.value.message
    assert "m.pkl['shapedirs']" in err.value.message


def test_not_a_pickle_or_npy_is_e503(tmp_path):
    path = tmp_path / "junk.npy"
    path.write_bytes(b"hello world, not a file format")
    with pytest.raises(FlameFileError) as err:
        safe_pickle.load_npy(path)
    assert err.value.code == "E503"
    with pytest.raises(FlameFileError) as err:
        safe_pickle.load_pickle(path)
    assert err.value.code == "E503"


class Py2StylePickler(pickle._Pickler):
    """Writes bytes as Python-2 byte strings (BINSTRING), as a Python 2 torch / numpy would."""

    dispatch = pickle._Pickler.dispatch.copy()

    def save_py2_bytes(self, obj):
        self.write(pickle.BINSTRING + len(obj).to_bytes(4, "little") + obj)
        self.memoize(obj)

    dispatch[bytes] = save_py2_bytes


def test_tensor_in_python2_style_pickle(tmp_path):
    # Unpickled with latin-1, the storage bytes arrive as str; they must decode the same.
    t = torch.arange(12, dtype=torch.int64).reshape(3, 4)[:, 1:]
    buf = io.BytesIO()
    Py2StylePickler(buf, protocol=2).dump({"dynamic_lmk_faces_idx": t})
    assert b"_codecs" not in buf.getvalue() and b"ctorch.storage\n_load_from_bytes" in buf.getvalue()
    out = safe_pickle.restricted_loads(buf.getvalue(), "py2.pkl")
    np.testing.assert_array_equal(out["dynamic_lmk_faces_idx"], t.numpy(), strict=True)
