"""Restricted unpickling of the FLAME model, landmark-embedding and mask files.

A pickle is a program: ``pickle.load`` calls whatever global the file names
(``os.system``, ``builtins.eval``, ...). The FLAME files are Python-2 pickles that name
numpy, scipy.sparse and chumpy globals, and DECA's ``landmark_embedding.npy`` is an
``.npy`` holding a pickled dict with torch tensors inside. This module reads them with an
allow-list and never imports chumpy or torch:

* numpy array / dtype / scalar reconstruction (``numpy.core.*`` and ``numpy._core.*``);
* scipy.sparse matrix classes under any (legacy or current) ``scipy.sparse`` module path,
  rebuilt as data-only :class:`~headprep.flame.unpickler.SparseStub` objects (no scipy code
  runs while unpickling);
* any ``chumpy*`` class, rebuilt as a data-only :class:`~headprep.flame.unpickler.ChumpyStub`
  that keeps its state;
* ``set``/``frozenset``/``object``/``collections.OrderedDict``, ``copy_reg._reconstructor``
  for stub classes only, and ``_codecs.encode`` for latin-1 text only (Python 3 writes
  bytes that way at protocol <= 2);
* torch tensors pickled inside plain pickles (``torch._utils._rebuild_tensor_v2`` +
  ``torch.storage._load_from_bytes``), decoded by :mod:`headprep.flame.torch_pickle`.

The allow-list without torch is :class:`headprep.flame.unpickler.AllowListUnpickler` (which
the torch decoder's inner pickles use too); :class:`RestrictedUnpickler` adds the torch
globals. Every other global raises ``FlameFileError("E502")`` naming the file and the
global, from ``find_class``, i.e. before the refused callable can run. A file that is not
a readable pickle / ``.npy`` raises ``E503``. :func:`to_plain` then turns stubs into plain
arrays: chumpy ``Ch`` -> ``x``, ``Select`` -> ``a.ravel()[idxs].reshape(preferred_shape)``,
sparse -> dense ndarray (reference/flame.md section 2.3).

Codes: E502 refused global, E503 malformed file.
"""

from __future__ import annotations

import ast
import io
import struct
from pathlib import Path
from typing import Any

import numpy as np

from headprep.errors import FlameFileError
from headprep.flame import torch_pickle
from headprep.flame.unpickler import AllowListUnpickler, ChumpyStub, SparseStub, malformed

_MAX_NPY_HEADER = 100_000  # bytes; numpy itself refuses headers over 10_000 by default


class RestrictedUnpickler(AllowListUnpickler):
    """:class:`~headprep.flame.unpickler.AllowListUnpickler` plus the torch globals of a tensor
    pickled inside a plain pickle (decoded without torch by :mod:`headprep.flame.torch_pickle`).

    Args:
        file: binary file object positioned at the pickle.
        source: file name used in error messages.
    """

    def _lookup(self, module: str, name: str) -> Any:
        if module.startswith("torch"):
            return torch_pickle.outer_global(module, name, self.source)
        return super()._lookup(module, name)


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
