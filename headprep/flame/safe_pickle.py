"""Restricted unpickling of the FLAME model, landmark-embedding and mask files.

A pickle is a program: ``pickle.load`` calls whatever global the file names
(``os.system``, ``builtins.eval``, ...). The FLAME files are Python-2 pickles that name
numpy, scipy.sparse and chumpy globals, and DECA's ``landmark_embedding.npy`` is an
``.npy`` holding a pickled dict with torch tensors inside. This module reads them with an
allow-list and never imports chumpy or torch:

* numpy array / dtype / scalar reconstruction (``numpy.core.*`` and ``numpy._core.*``);
* scipy.sparse matrix classes under any (legacy or current) ``scipy.sparse`` module path,
  rebuilt as data-only :class:`SparseStub` objects (no scipy code runs while unpickling);
* any ``chumpy*`` class, rebuilt as a data-only :class:`ChumpyStub` that keeps its state;
* ``set``/``frozenset``/``object``/``collections.OrderedDict``, ``copy_reg._reconstructor``
  for stub classes only, and ``_codecs.encode`` for latin-1 text only (Python 3 writes
  bytes that way at protocol <= 2);
* torch tensors pickled inside plain pickles (``torch._utils._rebuild_tensor_v2`` +
  ``torch.storage._load_from_bytes``), decoded by :mod:`headprep.flame.torch_pickle`.

Every other global raises ``FlameFileError("E502")`` naming the file and the global, from
``find_class``, i.e. before the refused callable can run. A file that is not a readable
pickle / ``.npy`` raises ``E503``. :func:`to_plain` then turns stubs into plain arrays:
chumpy ``Ch`` -> ``x``, ``Select`` -> ``a.ravel()[idxs].reshape(preferred_shape)``,
sparse -> dense ndarray (reference/flame.md section 2.3).

Codes: E502 refused global, E503 malformed file.
"""

from __future__ import annotations

import ast
import io
import pickle
import struct
from collections import OrderedDict
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from headprep.errors import FlameFileError

try:  # numpy >= 2
    from numpy._core import multiarray as _multiarray
    from numpy._core import numeric as _numeric
except ImportError:  # pragma: no cover - numpy 1.x
    from numpy.core import multiarray as _multiarray
    from numpy.core import numeric as _numeric

_MAX_NPY_HEADER = 100_000  # bytes; numpy itself refuses headers over 10_000 by default
_HINT_UNSAFE = (
    "headprep only rebuilds numpy / scipy.sparse / chumpy / torch-tensor data from pickles. "
    "Use the original files (FLAME from https://flame.is.tue.mpg.de, the embedding from TF_FLAME, "
    "the masks from MICA / the FLAME site); do not load files of unknown origin"
)

_NUMPY_GLOBALS: dict[tuple[str, str], Any] = {}
for _mod in ("numpy.core", "numpy._core"):
    _NUMPY_GLOBALS[(f"{_mod}.multiarray", "_reconstruct")] = _multiarray._reconstruct
    _NUMPY_GLOBALS[(f"{_mod}.multiarray", "scalar")] = _multiarray.scalar
    _NUMPY_GLOBALS[(f"{_mod}.numeric", "_frombuffer")] = _numeric._frombuffer
_NUMPY_GLOBALS[("numpy", "ndarray")] = np.ndarray
_NUMPY_GLOBALS[("numpy", "dtype")] = np.dtype

_BUILTIN_GLOBALS: dict[str, Any] = {"set": set, "frozenset": frozenset, "object": object}

SPARSE_CLASS_NAMES = frozenset(
    f"{fmt}_{kind}"
    for fmt in ("csc", "csr", "coo", "bsr", "dia", "lil", "dok")
    for kind in ("matrix", "array")
)


class PickledStub:
    """A data-only stand-in for a pickled class: stores constructor args and state, runs nothing."""

    pickled_module: ClassVar[str] = ""
    pickled_name: ClassVar[str] = ""

    def __new__(cls, *args: Any, **kwargs: Any) -> PickledStub:
        obj = object.__new__(cls)
        obj.args = args
        obj.state = {}
        return obj

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        pass

    def __setstate__(self, state: Any) -> None:
        if (
            isinstance(state, tuple)
            and len(state) == 2
            and all(s is None or isinstance(s, dict) for s in state)
        ):
            state = {**(state[0] or {}), **(state[1] or {})}  # (dict state, slot state)
        self.state = dict(state) if isinstance(state, dict) else {"__state__": state}

    def __reduce__(self):
        raise TypeError(f"{type(self).__name__} is a loading stub and cannot be pickled")

    @classmethod
    def qualname(cls) -> str:
        return f"{cls.pickled_module}.{cls.pickled_name}"


class ChumpyStub(PickledStub):
    """Stand-in for a chumpy class (``chumpy.ch.Ch``, ``chumpy.reordering.Select``, ...)."""


class SparseStub(PickledStub):
    """Stand-in for a scipy.sparse matrix; :func:`to_plain` rebuilds it as a dense array."""


_STUB_TYPES: dict[tuple[type, str, str], type] = {}


def _stub_type(base: type, module: str, name: str) -> type:
    key = (base, module, name)
    if key not in _STUB_TYPES:
        attrs = {"pickled_module": module, "pickled_name": name, "__module__": __name__}
        _STUB_TYPES[key] = type(f"{base.__name__}_{name}", (base,), attrs)
    return _STUB_TYPES[key]


def refuse(source: str, what: str) -> FlameFileError:
    """The E502 error for a refused global / construct in ``source``."""
    return FlameFileError(
        "E502",
        f"{source}: refusing to unpickle {what} (a pickle can run arbitrary code; it was not called)",
        _HINT_UNSAFE,
    )


def malformed(source: str, what: str, hint: str = "") -> FlameFileError:
    """The E503 error for a file that does not parse / convert."""
    return FlameFileError(
        "E503", f"{source}: {what}", hint or "re-download the file; see README 'FLAME files'"
    )


class RestrictedUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` (latin-1 strings) whose ``find_class`` is an allow-list.

    Args:
        file: binary file object positioned at the pickle.
        source: file name used in error messages.
    """

    def __init__(self, file: io.BufferedIOBase, source: str) -> None:
        super().__init__(file, encoding="latin1", fix_imports=False)
        self.source = source

    def find_class(self, module: str, name: str) -> Any:
        found = self._lookup(module, name)
        if found is None:
            raise refuse(self.source, f"the global '{module}.{name}'")
        return found

    def _lookup(self, module: str, name: str) -> Any:
        if (module, name) in _NUMPY_GLOBALS:
            return _NUMPY_GLOBALS[(module, name)]
        if module in ("builtins", "__builtin__") and name in _BUILTIN_GLOBALS:
            return _BUILTIN_GLOBALS[name]
        if (module, name) == ("collections", "OrderedDict"):
            return OrderedDict
        if module in ("copy_reg", "copyreg") and name == "_reconstructor":
            return self._reconstructor
        if (module, name) == ("_codecs", "encode"):
            return self._latin1_encode
        if module == "chumpy" or module.startswith("chumpy."):
            return _stub_type(ChumpyStub, module, name)
        if (module == "scipy.sparse" or module.startswith("scipy.sparse.")) and name in SPARSE_CLASS_NAMES:
            return _stub_type(SparseStub, module, name)
        if module.startswith("torch"):
            from headprep.flame import torch_pickle  # imports this module: load it on demand

            return torch_pickle.outer_global(module, name, self.source)
        return None

    def persistent_load(self, pid: Any) -> Any:
        raise refuse(self.source, f"a persistent id ({type(pid).__name__}) outside torch storage data")

    def _reconstructor(self, cls: Any, base: Any, state: Any) -> Any:
        """``copyreg._reconstructor`` restricted to stub classes with ``object`` as base."""
        if not (isinstance(cls, type) and issubclass(cls, PickledStub)) or base is not object:
            raise refuse(self.source, f"copy_reg._reconstructor({cls!r}, {base!r})")
        return cls.__new__(cls)

    def _latin1_encode(self, text: Any, encoding: str = "utf-8", errors: str = "strict") -> bytes:
        """``_codecs.encode`` as Python 3 uses it for bytes at protocol <= 2 (latin-1 only)."""
        if not isinstance(text, str) or encoding.lower().replace("_", "-") not in ("latin1", "latin-1"):
            raise refuse(self.source, f"_codecs.encode(..., {encoding!r})")
        return text.encode("latin1")


def restricted_loads(data: bytes, source: str) -> Any:
    """Unpickle ``data`` with :class:`RestrictedUnpickler`; errors name ``source``."""
    try:
        return RestrictedUnpickler(io.BytesIO(data), source).load()
    except FlameFileError:
        raise
    except Exception as exc:  # noqa: BLE001 - any parse failure is a malformed file
        raise malformed(source, f"not a readable pickle ({type(exc).__name__}: {exc})") from exc


def load_pickle(path: str | Path) -> Any:
    """Read a ``.pkl`` file with the restricted unpickler (stubs are left in place)."""
    path = Path(path)
    return restricted_loads(path.read_bytes(), str(path))


def loads_npy(data: bytes, source: str) -> np.ndarray:
    """Parse ``.npy`` bytes without ``np.load``; an object payload goes to the restricted unpickler."""
    if not data.startswith(b"\x93NUMPY") or len(data) < 10:
        raise malformed(source, "not an .npy file (bad magic)")
    major = data[6]
    if major == 1:
        (hlen,), start = struct.unpack("<H", data[8:10]), 10
    elif major in (2, 3):
        (hlen,), start = struct.unpack("<I", data[8:12]), 12
    else:
        raise malformed(source, f"unsupported .npy format version {major}.{data[7]}")
    if hlen > _MAX_NPY_HEADER or start + hlen > len(data):
        raise malformed(source, f".npy header of {hlen} bytes is too long or truncated")
    try:
        header = ast.literal_eval(data[start : start + hlen].decode("utf8" if major == 3 else "latin1"))
        dtype = np.lib.format.descr_to_dtype(header["descr"])
        shape = tuple(int(s) for s in header["shape"])
        fortran = bool(header["fortran_order"])
    except Exception as exc:  # noqa: BLE001
        raise malformed(source, f"unreadable .npy header ({type(exc).__name__}: {exc})") from exc
    payload = data[start + hlen :]
    if dtype.hasobject:
        arr = restricted_loads(payload, source)
        if not isinstance(arr, np.ndarray):
            raise malformed(source, f".npy object payload is a {type(arr).__name__}, not an array")
        return arr
    count = int(np.prod(shape, dtype=np.int64))
    if count * dtype.itemsize > len(payload):
        raise malformed(source, f".npy data truncated (need {count * dtype.itemsize} bytes)")
    arr = np.frombuffer(payload, dtype=dtype, count=count)
    return arr.reshape(shape, order="F" if fortran else "C").copy()


def load_npy(path: str | Path) -> np.ndarray:
    """Read an ``.npy`` file safely (see :func:`loads_npy`)."""
    path = Path(path)
    return loads_npy(path.read_bytes(), str(path))


def to_plain(obj: Any, where: str) -> Any:
    """Replace stubs by plain data: chumpy nodes -> ndarray, sparse -> dense ndarray.

    Containers are walked recursively; ``where`` names the value in error messages
    (e.g. ``"generic_model.pkl['shapedirs']"``).
    """
    if isinstance(obj, ChumpyStub):
        return _chumpy_to_array(obj, where)
    if isinstance(obj, SparseStub):
        return _sparse_to_dense(obj, where)
    if isinstance(obj, dict):
        return {k: to_plain(v, f"{where}[{k!r}]") for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(to_plain(v, f"{where}[{i}]") for i, v in enumerate(obj))
    return obj


def _chumpy_to_array(stub: ChumpyStub, where: str) -> np.ndarray:
    state, name = stub.state, type(stub).pickled_name
    if name == "Ch" and "x" in state:
        return np.array(to_plain(state["x"], where))
    if name == "Select" and "a" in state and "idxs" in state:
        a = np.asarray(to_plain(state["a"], f"{where}.a"))
        idxs = np.asarray(to_plain(state["idxs"], f"{where}.idxs"))
        try:
            out = a.ravel()[idxs.astype(np.int64)]
            shape = state.get("preferred_shape")
            return out.reshape(tuple(shape)) if shape is not None else out
        except (IndexError, ValueError) as exc:
            raise malformed(where, f"chumpy Select does not apply to its array ({exc})") from exc
    raise malformed(
        where,
        f"chumpy node {type(stub).qualname()} (state keys {sorted(state)}) cannot be converted "
        "without chumpy (only Ch and Select can)",
        "convert the file once where chumpy works (take `.r` of every value) and save plain arrays",
    )


def _sparse_to_dense(stub: SparseStub, where: str) -> np.ndarray:
    import scipy.sparse as sp

    state, name = stub.state, type(stub).pickled_name
    fmt = name.split("_")[0]
    shape = state.get("_shape", state.get("shape"))
    try:
        shape = tuple(int(s) for s in shape)
        data = np.asarray(state["data"])
        if fmt in ("csc", "csr"):
            cls = sp.csc_matrix if fmt == "csc" else sp.csr_matrix
            mat = cls((data, np.asarray(state["indices"]), np.asarray(state["indptr"])), shape=shape)
        elif fmt == "coo":
            row, col = state["coords"] if "coords" in state else (state["row"], state["col"])
            mat = sp.coo_matrix((data, (np.asarray(row), np.asarray(col))), shape=shape)
        else:
            raise ValueError(f"sparse format {fmt!r} is not supported (csc, csr, coo are)")
        return np.asarray(mat.toarray())
    except Exception as exc:  # noqa: BLE001 - any inconsistency is a malformed file
        raise malformed(where, f"cannot rebuild pickled {type(stub).qualname()} ({exc})") from exc
