"""Deterministic artifact I/O: ``.npz`` with fixed zip timestamps, JSON, read-only arrays."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

_EPOCH = (1980, 1, 1, 0, 0, 0)


def save_npz(path: str | Path, arrays: dict[str, np.ndarray], compress: bool = False) -> None:
    """Write arrays as an ``.npz`` whose bytes depend only on the arrays (sorted keys,
    fixed timestamps), so that equal outputs give byte-identical files."""
    path = Path(path)
    mode = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with zipfile.ZipFile(path, "w", compression=mode) as zf:
        for key in sorted(arrays):
            arr = np.asarray(arrays[key])
            if not arr.flags.c_contiguous:
                arr = np.ascontiguousarray(arr)  # (never on 0-d arrays: it would make them 1-d)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=_EPOCH)
            info.compress_type = mode
            info.external_attr = 0o644 << 16
            # streamed into the member (no in-memory copy of the array); zip64 always, so the
            # header does not depend on the size
            with zf.open(info, "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, arr, allow_pickle=False)


def load_npz(path: str | Path) -> dict[str, np.ndarray]:
    """Load every array of an ``.npz`` (no pickles); returned arrays are read-only."""
    out = {}
    with np.load(path, allow_pickle=False) as data:
        for key in data.files:
            arr = data[key]
            arr.flags.writeable = False
            out[key] = arr
    return out


def write_json(path: str | Path, obj) -> None:
    Path(path).write_text(json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n")


def read_json(path: str | Path):
    return json.loads(Path(path).read_text())


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def canonical_json(obj) -> str:
    """Key-order-independent JSON used for cache keys."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=_json_default)
