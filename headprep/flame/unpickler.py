"""The allow-list unpickler under :mod:`headprep.flame.safe_pickle` and :mod:`torch_pickle`.

:class:`AllowListUnpickler` rebuilds numpy arrays / dtypes / scalars, scipy.sparse matrices
and chumpy objects (as data-only stubs: no scipy or chumpy code runs while unpickling), a few
builtins and ``collections.OrderedDict``; any other global is refused (E502) from
``find_class``, before it can run. Torch tensors inside plain pickles are added on top by
:class:`headprep.flame.safe_pickle.RestrictedUnpickler`; the torch storage format's own inner
pickles (:mod:`headprep.flame.torch_pickle`) use this class with the storage names added.

Codes: E502 refused global (:func:`refuse`), E503 malformed file (:func:`malformed`).
"""

from __future__ import annotations

import io
import pickle
from collections import OrderedDict
from typing import Any, ClassVar

import numpy as np

from headprep.errors import FlameFileError

try:  # numpy >= 2
    from numpy._core import multiarray as _multiarray
    from numpy._core import numeric as _numeric
except ImportError:  # pragma: no cover - numpy 1.x
    from numpy.core import multiarray as _multiarray
    from numpy.core import numeric as _numeric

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


class AllowListUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` (latin-1 strings) whose ``find_class`` is an allow-list (no torch
    globals: :class:`headprep.flame.safe_pickle.RestrictedUnpickler` adds those).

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
