"""Deterministic artifact I/O: ``.npz`` with fixed zip timestamps, JSON, read-only arrays, and
the compact codecs the stages store their arrays with (issue 16, "cache footprint"):

- :func:`write_image_stack` / :func:`read_image_stack`: a (V, H, W, 3) uint8 stack as one
  lossless WebP (views one under the other): 8 bits are the data, so the round trip is exact;
- :func:`pack_bool` / :func:`unpack_bool`: bool arrays as bits (exact);
- :func:`quantize_unit_bary` / :func:`dequantize_unit_bary`: barycentrics on a 1/65535 grid
  whose three weights stay >= 0 and sum to 1 (error <= 7.7e-6 on the first two weights);
- :func:`box_grid` / :func:`to_grid` / :func:`from_grid`: points on a 16-bit grid over their
  bounding box (error <= half a step, step = extent / 65535 per axis).

Float16 needs no codec: a value in [2^e, 2^(e+1)) is kept within 2^(e-11), a relative error
of at most 2^-11 = 4.9e-4 (values below 6.1e-5 lose more: scale them first).
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

_EPOCH = (1980, 1, 1, 0, 0, 0)


def save_npz(
    path: str | Path,
    arrays: dict[str, np.ndarray],
    compress: bool = False,
    level: int = 1,
    levels: dict[str, int] | None = None,
) -> None:
    """Write arrays as an ``.npz`` whose bytes depend only on the arrays (sorted keys,
    fixed timestamps), so that equal outputs give byte-identical files. ``compress``:
    deflate at zlib ``level`` (1: fast; float arrays shrink little, masks and ids a lot);
    ``levels``: per-array levels that override it (0: stored, for arrays deflate cannot
    shrink; 6: for smooth ones where the time pays)."""
    path = Path(path)
    levels = levels or {}
    with zipfile.ZipFile(path, "w") as zf:
        for key in sorted(arrays):
            arr = np.asarray(arrays[key])
            if not arr.flags.c_contiguous:
                arr = np.ascontiguousarray(arr)  # (never on 0-d arrays: it would make them 1-d)
            lvl = levels.get(key, level) if compress else 0
            info = zipfile.ZipInfo(f"{key}.npy", date_time=_EPOCH)
            info.compress_type = zipfile.ZIP_DEFLATED if lvl else zipfile.ZIP_STORED
            if lvl:  # a hand-made ZipInfo ignores ZipFile's compresslevel (3.11: a private name)
                info._compresslevel = lvl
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


# ---------------------------------------------------------------------------- compact codecs


def write_image_stack(dir: str | Path, stem: str, images: np.ndarray) -> str:
    """(V, H, W, 3) uint8 as one lossless image, the V images one under the other:
    ``<stem>.webp`` (WebP at ``method=0`` encodes as fast as PNG at zlib level 1 and is about a
    fifth smaller on the demo renders), or ``<stem>.png`` past WebP's 16383 px limit. The
    round trip is exact. Returns the file name written."""
    from PIL import Image

    a = np.ascontiguousarray(images, dtype=np.uint8)
    v, h, w, c = a.shape
    flat = Image.fromarray(a.reshape(v * h, w, c))
    name = image_stack_file(stem, a.shape)
    if name.endswith(".webp"):
        flat.save(Path(dir) / name, format="WEBP", lossless=True, method=0, quality=50)
    else:
        flat.save(Path(dir) / name, format="PNG", compress_level=1)
    return name


def image_stack_file(stem: str, shape: tuple[int, ...]) -> str:
    """The file :func:`write_image_stack` writes a (V, H, W, 3) stack to: ``<stem>.webp``, or
    ``<stem>.png`` past WebP's 16383 px limit."""
    v, h, w = shape[:3]
    return f"{stem}.webp" if v * h <= 16383 and w <= 16383 else f"{stem}.png"


def read_image_stack(dir: str | Path, stem: str, n: int) -> np.ndarray:
    """The (n, H, W, 3) uint8 stack :func:`write_image_stack` wrote (read-only)."""
    from PIL import Image

    path = Path(dir) / f"{stem}.webp"
    if not path.is_file():
        path = Path(dir) / f"{stem}.png"
    with Image.open(path) as im:
        a = np.asarray(im.convert("RGB"), dtype=np.uint8)
    out = a.reshape(n, a.shape[0] // max(n, 1), a.shape[1], 3)
    out.flags.writeable = False
    return out


def pack_bool(a: np.ndarray) -> np.ndarray:
    """Bits of a bool array (its shape is stored by the caller)."""
    return np.packbits(np.asarray(a, dtype=bool).reshape(-1))


def unpack_bool(bits: np.ndarray, shape) -> np.ndarray:
    shape = tuple(int(s) for s in shape)
    return np.unpackbits(bits, count=int(np.prod(shape))).astype(bool).reshape(shape)


BARY_STEPS = 65535


def quantize_unit_bary(bary: np.ndarray) -> np.ndarray:
    """(N, 3) barycentrics -> (N, 2) uint16 steps of the first two weights (a + b <= 65535)."""
    q = np.rint(np.clip(np.asarray(bary, dtype=np.float64)[:, :2], 0.0, 1.0) * BARY_STEPS)
    q[:, 1] = np.minimum(q[:, 1], BARY_STEPS - q[:, 0])
    return q.astype(np.uint16)


def dequantize_unit_bary(q: np.ndarray) -> np.ndarray:
    """(N, 3) float32 weights >= 0 that sum to 1 (the third is the remainder)."""
    q = np.asarray(q, dtype=np.int64)
    w = np.concatenate([q, BARY_STEPS - q.sum(1, keepdims=True)], axis=1)
    return (w / BARY_STEPS).astype(np.float32)


def box_grid(points: np.ndarray) -> np.ndarray:
    """(2, D) float64 ``[lo, step]`` of a 65535-step grid over the points' bounding box."""
    p = np.asarray(points, dtype=np.float64)
    if len(p) == 0:
        return np.stack([np.zeros(p.shape[1]), np.ones(p.shape[1])])
    lo, hi = p.min(0), p.max(0)
    return np.stack([lo, np.where(hi > lo, (hi - lo) / 65535.0, 1.0)])


def to_grid(points: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """uint16 steps of the points on ``grid`` (:func:`box_grid`); points that
    :func:`from_grid` made come back to their own steps exactly."""
    q = np.rint((np.asarray(points, dtype=np.float64) - grid[0]) / grid[1])
    return np.clip(q, 0, 65535).astype(np.uint16)


def from_grid(q: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """float32 points ``lo + q * step`` (in float64, then cast)."""
    return (grid[0] + np.asarray(q, np.float64) * grid[1]).astype(np.float32)
