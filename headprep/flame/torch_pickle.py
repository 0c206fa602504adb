"""Torch tensors inside plain pickles, decoded without torch (used by :mod:`safe_pickle`).

When a torch tensor is pickled with the plain ``pickle`` module (as ``np.save`` does for
DECA's ``landmark_embedding.npy``), it becomes
``torch._utils._rebuild_tensor_v2(storage, offset, size, stride, requires_grad, hooks)``
where ``storage`` is ``torch.storage._load_from_bytes(b)`` and ``b`` is a storage written
by ``torch.save(..., _use_new_zipfile_serialization=False)``: the "legacy" format, a
sequence of pickles (magic number, protocol 1001, sys info, the object with persistent
ids ``('storage', <torch.XStorage>, key, location, numel, view_metadata)``, the sorted
storage keys) followed, per key, by an int64 element count and the raw little-endian data.

This module parses that format itself: the inner pickles go through the same
:class:`~headprep.flame.unpickler.AllowListUnpickler` plus the storage-type names, so
torch's own unpickler is never handed a file. Tensors come back as numpy arrays.
Strides and offsets are checked against the storage size before any view is made.

Codes: E502 refused global (via :mod:`headprep.flame.unpickler`), E503 malformed tensor data.
"""

from __future__ import annotations

import io
import struct
from typing import Any

import numpy as np

from headprep.flame.unpickler import AllowListUnpickler, malformed, refuse

_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C
_LEGACY_PROTOCOL = 1001

# torch.<name> storage classes -> numpy dtype of one element (bfloat16 is widened to float32).
STORAGE_DTYPES = {
    "DoubleStorage": "f8", "FloatStorage": "f4", "HalfStorage": "f2", "BFloat16Storage": "bf16",
    "LongStorage": "i8", "IntStorage": "i4", "ShortStorage": "i2", "CharStorage": "i1",
    "ByteStorage": "u1", "BoolStorage": "?", "ComplexDoubleStorage": "c16", "ComplexFloatStorage": "c8",
    "UntypedStorage": "u1",
}  # fmt: skip


class StorageType:
    """Stand-in for a ``torch.XStorage`` class named in a persistent id."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.bfloat16 = STORAGE_DTYPES[name] == "bf16"
        self.dtype = np.dtype("f4") if self.bfloat16 else np.dtype(STORAGE_DTYPES[name])
        self.file_itemsize = 2 if self.bfloat16 else self.dtype.itemsize


def outer_global(module: str, name: str, source: str) -> Any:
    """Allowed ``torch*`` globals of a plain pickle (or ``None``: refused by the caller)."""
    if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
        return lambda *args: rebuild_tensor(source, *args, copy=True)
    if (module, name) == ("torch._utils", "_rebuild_parameter"):
        return lambda data, requires_grad=False, hooks=None: data
    if (module, name) == ("torch.storage", "_load_from_bytes"):
        return lambda data: load_legacy_bytes(data, source)
    return None


def rebuild_tensor(
    source: str, storage: Any, offset: int, size: Any, stride: Any, requires_grad: bool = False,
    hooks: Any = None, metadata: Any = None, *, copy: bool,
) -> np.ndarray:  # fmt: skip
    """``_rebuild_tensor_v2`` on a numpy storage, with bounds checks (no torch)."""
    if not isinstance(storage, np.ndarray) or storage.ndim != 1:
        raise malformed(source, f"tensor storage is a {type(storage).__name__}, not decoded tensor data")
    try:
        size = tuple(int(s) for s in size)
        stride = tuple(int(s) for s in stride)
        offset = int(offset)
    except (TypeError, ValueError) as exc:
        raise malformed(source, f"bad tensor size/stride ({exc})") from exc
    if len(size) != len(stride) or offset < 0 or any(s < 0 for s in size + stride):
        raise malformed(source, f"bad tensor geometry size={size} stride={stride} offset={offset}")
    if 0 in size:
        return np.zeros(size, dtype=storage.dtype)
    last = offset + sum((n - 1) * s for n, s in zip(size, stride))
    if last >= storage.size:
        raise malformed(
            source,
            f"tensor (size={size}, stride={stride}, offset={offset}) runs past its "
            f"storage of {storage.size} elements",
        )
    view = np.lib.stride_tricks.as_strided(
        storage[offset:], shape=size, strides=tuple(s * storage.itemsize for s in stride), writeable=False
    )
    return np.array(view) if copy else view


class _LegacyUnpickler:
    """One inner pickle of the legacy format: restricted globals + storage persistent ids."""

    def __init__(self, f: io.BytesIO, source: str, storages: dict, limit: int) -> None:
        outer = self

        class _Inner(AllowListUnpickler):
            def find_class(self, module: str, name: str) -> Any:
                if module == "torch" and name in STORAGE_DTYPES:
                    return StorageType(name)
                if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
                    return lambda *args: rebuild_tensor(source, *args, copy=False)
                if module.startswith("torch"):
                    raise refuse(source, f"the global '{module}.{name}' inside torch tensor data")
                return super().find_class(module, name)

            def persistent_load(self, pid: Any) -> Any:
                return outer.storage(pid)

        self.unpickler = _Inner(f, source)
        self.source, self.storages, self.limit = source, storages, limit

    def load(self) -> Any:
        return self.unpickler.load()

    def storage(self, pid: Any) -> np.ndarray:
        if not (isinstance(pid, tuple) and len(pid) == 6 and pid[0] == "storage"):
            raise malformed(self.source, f"unexpected persistent id {pid!r:.80} in torch tensor data")
        _, stype, key, _location, numel, view = pid
        if not isinstance(stype, StorageType) or not isinstance(numel, int) or numel < 0:
            raise malformed(self.source, f"bad storage record {pid!r:.80}")
        if numel * stype.file_itemsize > self.limit:
            raise malformed(self.source, f"storage of {numel} elements exceeds the data present")
        if key not in self.storages:
            self.storages[key] = (stype, np.zeros(numel, dtype=stype.dtype))
        root = self.storages[key][1]
        if view is None:
            return root
        _view_key, view_offset, view_size = view
        if not (0 <= view_offset and view_offset + view_size <= root.size):
            raise malformed(self.source, f"storage view {view!r} outside its storage")
        return root[view_offset : view_offset + view_size]


def load_legacy_bytes(data: Any, source: str) -> Any:
    """Decode ``torch.save(obj, _use_new_zipfile_serialization=False)`` bytes; tensors -> numpy.

    Args:
        data: the bytes (``str`` if the outer pickle was read with latin-1 from Python 2).
        source: file name for error messages.
    """
    if isinstance(data, str):
        data = data.encode("latin1")
    if not isinstance(data, bytes | bytearray):
        raise malformed(source, f"torch storage bytes are a {type(data).__name__}")
    data = bytes(data)
    if data[:2] == b"PK":
        raise malformed(source, "zip-format torch data inside a pickle is not supported")
    f = io.BytesIO(data)
    storages: dict[Any, tuple[StorageType, np.ndarray]] = {}
    read = lambda: _LegacyUnpickler(f, source, storages, len(data)).load()  # noqa: E731
    try:
        if read() != _LEGACY_MAGIC or read() != _LEGACY_PROTOCOL:
            raise malformed(source, "torch tensor data has a bad magic number / protocol")
        sys_info = read()
        little = bool(sys_info.get("little_endian", True)) if isinstance(sys_info, dict) else True
        result = read()
        keys = read()
        for key in keys:
            stype, array = storages[key]
            (numel,) = struct.unpack("<q" if little else ">q", f.read(8))
            nbytes = numel * stype.file_itemsize
            raw = f.read(nbytes)
            if numel != array.size or len(raw) != nbytes:
                raise malformed(source, f"torch storage {key!r} is truncated or has the wrong size")
            order = "<" if little else ">"
            if stype.bfloat16:  # bfloat16 = the high half of a float32
                bits = np.frombuffer(raw, dtype=order + "u2").astype(np.uint32) << 16
                array[:] = bits.view(np.float32)
            else:
                array[:] = np.frombuffer(raw, dtype=stype.dtype.newbyteorder(order))
    except (KeyError, struct.error, EOFError, TypeError, ValueError, AttributeError) as exc:
        raise malformed(source, f"unreadable torch tensor data ({type(exc).__name__}: {exc})") from exc
    return result
