"""Load the real FLAME files into a :class:`~headprep.flame.model.FlameModel`, without chumpy.

Files (reference/flame.md sections 2 and 4), all read through the restricted unpickler of
:mod:`headprep.flame.safe_pickle` (a pickle can run code; these cannot):

* the model: FLAME 2020 ``generic_model.pkl`` or FLAME 2023 ``flame2023.pkl`` (Python-2
  pickle of a dict, chumpy arrays, scipy-sparse ``J_regressor``). ``shapedirs`` columns
  0-299 are identity and 300-399 expression: ``FlameModel.shapedirs = shapedirs[:, :, :300]``,
  ``exprdirs = shapedirs[:, :, 300:]``. ``J_regressor`` is densified, ``kintree_table`` row 0
  gives the parents with ``parents[0] = -1``, ``f`` becomes int64, floats float64.
* the 68-point landmark embedding, recognised by its keys (not its name):
  TF_FLAME ``flame_static_embedding_68.pkl`` (``lmk_face_idx`` (68,), ``lmk_b_coords``
  (68, 3); the recommended file: 17 contour points + the revised 51, iBUG order) or DECA's
  ``landmark_embedding.npy`` (an ``.npy`` holding a pickled dict with torch tensors). From
  DECA's file we take ``full_lmk_faces_idx`` / ``full_lmk_bary_coords`` (1, 68): the only
  68-point static set in it, in iBUG order. (Its ``static_*`` part is the older 51-point
  RingNet set and its contour a yaw LUT; DECA's full contour differs from TF_FLAME's by
  0.5-12 mm on the template, reference/flame.md 4.3.)
* the region masks ``FLAME_masks.pkl`` (dict region -> vertex ids). Optional: when it is
  missing the model gets empty masks and a warning is logged.

Validation (reference/flame.md 2.3) before the model is trusted: the shapes of 2.1 for the
model's own vertex count, 5 joints with FLAME's parents, rows of ``J_regressor`` and
``weights`` summing to 1, a template about 0.2-0.3 m across (metres), finite values, face
and landmark ids in range.

Converted arrays can be cached as a plain ``.npz`` (no pickle) in a user cache folder,
keyed by the sha256 of the files; it is a derivative of the licensed model, never ship it.

Codes: E501 file missing (with where to get it), E502 unsafe pickle, E503 malformed file.
"""

from __future__ import annotations

import hashlib
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

from headprep.artifacts import canonical_json, save_npz
from headprep.errors import FlameFileError
from headprep.flame.model import FLAME_PARENTS, FlameModel
from headprep.flame.safe_pickle import load_pickle, loads_npy, restricted_loads, to_plain
from headprep.flame.unpickler import malformed

logger = logging.getLogger("headprep")

LOADER_VERSION = 1  # bump when the conversion changes: part of cache keys
N_IDENTITY = 300  # shapedirs columns [0, 300) identity, [300, 400) expression
N_BLENDSHAPES = 400
ROW_SUM_ATOL = 1e-4  # rows of J_regressor / weights / barycentrics must sum to 1 within this
TEMPLATE_EXTENT_M = (0.1, 0.6)  # FLAME's template is ~0.32 m along its longest axis (in metres)

DIR_HINT = (
    "put the files in one folder and point the config key `flame.dir` "
    "(e.g. --set flame.dir=/path/to/flame) or the environment variable HEADPREP_FLAME_DIR at it"
)
WHERE_TO_GET = {
    "model": "download FLAME 2020 (generic_model.pkl) or FLAME 2023 (flame2023.pkl) from "
    "https://flame.is.tue.mpg.de (free registration; the licence forbids redistribution)",
    "embedding": "get flame_static_embedding_68.pkl from the TF_FLAME repository "
    "(https://github.com/TimoBolkart/TF_FLAME, data/flame_static_embedding_68.pkl); DECA's "
    "data/landmark_embedding.npy also works (set flame.embedding_file)",
    "masks": "get FLAME_masks.pkl from MICA (https://github.com/Zielon/MICA, "
    "data/FLAME2020/FLAME_masks/FLAME_masks.pkl) or 'FLAME Vertex Masks' on https://flame.is.tue.mpg.de",
}
_MODEL_KEYS = ("v_template", "f", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table")
_SHA_MEMO: dict[tuple[str, int, int], str] = {}


def missing_file_error(path: Path, role: str) -> FlameFileError:
    """E501 for a missing FLAME file of ``role`` ('model', 'embedding', 'masks', 'dir')."""
    if role == "dir":
        return FlameFileError(
            "E501", f"FLAME folder {path} does not exist", f"{WHERE_TO_GET['model']}; {DIR_HINT}"
        )
    return FlameFileError("E501", f"FLAME {role} file not found: {path}", f"{WHERE_TO_GET[role]}; {DIR_HINT}")


def file_sha256(path: str | Path) -> str:
    """sha256 of a file's bytes (memoised per path, size and mtime)."""
    path = Path(path)
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _SHA_MEMO:
        h = hashlib.sha256()
        with path.open("rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        _SHA_MEMO[key] = h.hexdigest()
    return _SHA_MEMO[key]


def _read_any(path: Path) -> Any:
    """A ``.pkl`` or ``.npy`` file (told apart by its magic bytes), stubs resolved."""
    data = path.read_bytes()
    if data.startswith(b"\x93NUMPY"):
        obj = loads_npy(data, str(path))
        if obj.dtype == object and obj.ndim == 0:
            obj = obj.item()
    else:
        obj = restricted_loads(data, str(path))
    return to_plain(obj, path.name)


def _float(a: Any, name: str, src: str, ndim: int) -> np.ndarray:
    try:
        arr = np.array(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise malformed(src, f"{name} is not numeric ({type(a).__name__})") from exc
    if arr.ndim != ndim:
        raise malformed(src, f"{name} has shape {arr.shape}, expected {ndim} dimensions")
    if not np.isfinite(arr).all():
        raise malformed(src, f"{name} has non-finite values")
    return arr


def _index(a: Any, name: str, src: str, upper: int) -> np.ndarray:
    arr = np.asarray(a)
    if arr.dtype.kind not in "iu":
        raise malformed(src, f"{name} has dtype {arr.dtype}, expected integer ids")
    arr = arr.astype(np.int64)
    if arr.size and (arr.min() < 0 or arr.max() >= upper):
        raise malformed(src, f"{name} ids span [{arr.min()}, {arr.max()}], expected [0, {upper})")
    return arr


def _check_rows_sum_to_one(arr: np.ndarray, name: str, src: str) -> None:
    err = float(np.abs(arr.sum(axis=-1) - 1.0).max()) if arr.size else 0.0
    if err > ROW_SUM_ATOL:
        raise malformed(src, f"rows of {name} must sum to 1 (max deviation {err:.3g})")


def read_model_file(path: Path) -> dict[str, np.ndarray]:
    """Read and validate a FLAME model pickle into FlameModel's arrays (float64 / int64)."""
    src = str(path)
    raw = load_pickle(path)
    if not isinstance(raw, dict):
        raise malformed(src, f"expected a pickled dict of FLAME arrays, got {type(raw).__name__}")
    missing = [k for k in _MODEL_KEYS if k not in raw]
    if missing:
        raise malformed(
            src,
            f"missing key(s) {missing}; found {sorted(map(str, raw))}",
            "is this a FLAME model file (generic_model.pkl / flame2023.pkl)?",
        )
    d = {k: to_plain(raw[k], f"{path.name}[{k!r}]") for k in _MODEL_KEYS}
    v = _float(d["v_template"], "v_template", src, 2)
    V = v.shape[0]
    expect = {
        "v_template": ((V, 3), v),
        "shapedirs": ((V, 3, N_BLENDSHAPES), _float(d["shapedirs"], "shapedirs", src, 3)),
        "posedirs": ((V, 3, 36), _float(d["posedirs"], "posedirs", src, 3)),
        "J_regressor": ((5, V), _float(d["J_regressor"], "J_regressor", src, 2)),
        "weights": ((V, 5), _float(d["weights"], "weights", src, 2)),
    }
    for name, (shape, arr) in expect.items():
        if arr.shape != shape:
            raise malformed(
                src,
                f"{name} has shape {arr.shape}, expected {shape} (FLAME layout, "
                f"V = {V} from v_template; shapedirs = 300 identity + 100 expression)",
            )
    faces = np.asarray(d["f"])
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise malformed(src, f"f has shape {faces.shape}, expected (F, 3)")
    faces = _index(faces, "f", src, V)
    kin = np.asarray(d["kintree_table"])
    if kin.shape != (2, 5) or kin.dtype.kind not in "iuf":
        raise malformed(src, f"kintree_table has shape {kin.shape}, expected (2, 5)")
    parents = kin[0].astype(np.int64)
    parents[0] = -1  # the root parent is stored as a huge unsigned value (2**32 - 1)
    if not np.array_equal(parents, FLAME_PARENTS):
        raise malformed(src, f"kintree parents {parents.tolist()} are not FLAME's {FLAME_PARENTS.tolist()}")
    _check_rows_sum_to_one(expect["J_regressor"][1], "J_regressor", src)
    weights = expect["weights"][1]
    _check_rows_sum_to_one(weights, "weights", src)
    if weights.min() < -ROW_SUM_ATOL:
        raise malformed(src, f"weights has negative entries (min {weights.min():.3g})")
    extent = float(np.ptp(v, axis=0).max())
    if not TEMPLATE_EXTENT_M[0] <= extent <= TEMPLATE_EXTENT_M[1]:
        raise malformed(
            src,
            f"v_template spans {extent:.4g} along its longest axis; FLAME's template "
            f"is ~0.32 m (metres). Was the file rescaled (mm / cm / x6)?",
        )
    if V != 5023:
        logger.warning(
            "%s: %d vertices, not FLAME's 5023; landmark embedding and masks must match it", path, V
        )
    shapedirs = expect["shapedirs"][1]
    return {
        "v_template": v,
        "faces": faces,
        "shapedirs": np.ascontiguousarray(shapedirs[:, :, :N_IDENTITY]),
        "exprdirs": np.ascontiguousarray(shapedirs[:, :, N_IDENTITY:]),
        "posedirs": expect["posedirs"][1],
        "J_regressor": expect["J_regressor"][1],
        "weights": weights,
        "parents": parents,
    }


def read_embedding_file(path: Path, n_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """Read a 68-point embedding (TF_FLAME 68 pkl or DECA npy) -> (68,) face ids, (68, 3) bary."""
    src = str(path)
    obj = _read_any(path)
    if not isinstance(obj, dict):
        raise malformed(src, f"expected a dict of landmark arrays, got {type(obj).__name__}")
    if "full_lmk_faces_idx" in obj and "full_lmk_bary_coords" in obj:  # DECA landmark_embedding.npy
        faces, bary = obj["full_lmk_faces_idx"], obj["full_lmk_bary_coords"]
    elif "lmk_face_idx" in obj and "lmk_b_coords" in obj:  # TF_FLAME / flame-fitting pkl
        faces, bary = obj["lmk_face_idx"], obj["lmk_b_coords"]
    else:
        raise malformed(
            src, f"not a landmark embedding: keys {sorted(map(str, obj))}", WHERE_TO_GET["embedding"]
        )
    faces, bary = np.asarray(faces), np.asarray(bary)
    if faces.ndim == 2 and faces.shape[0] == 1:  # DECA stores (1, 68) / (1, 68, 3)
        faces, bary = faces[0], bary[0] if bary.ndim == 3 else bary
    if faces.shape == (51,):
        raise malformed(
            src,
            "this is a 51-point embedding (iBUG 17-67 only); headprep needs all 68",
            WHERE_TO_GET["embedding"],
        )
    if faces.shape != (68,) or bary.shape != (68, 3):
        raise malformed(src, f"embedding has shapes {faces.shape} / {bary.shape}, expected (68,) / (68, 3)")
    bary = _float(bary, "barycentric coordinates", src, 2)
    _check_rows_sum_to_one(bary, "barycentric coordinates", src)
    return _index(faces, "landmark face ids", src, n_faces), bary


def read_masks_file(path: Path | None, n_vertices: int) -> dict[str, np.ndarray]:
    """Read ``FLAME_masks.pkl`` (region -> vertex ids); missing -> warning and ``{}``."""
    if path is None:
        return {}
    if not path.is_file():
        logger.warning(
            "FLAME masks file %s not found: the model has no region masks, so stages that "
            "exclude eyeballs / scalp / the neck boundary cannot. Hint: %s",
            path,
            WHERE_TO_GET["masks"],
        )
        return {}
    obj = _read_any(path)
    if not isinstance(obj, dict):
        raise malformed(str(path), f"expected a dict region -> vertex ids, got {type(obj).__name__}")
    masks = {}
    for name, ids in obj.items():
        ids = np.asarray(ids)
        if ids.ndim != 1:
            raise malformed(str(path), f"mask {name!r} has shape {ids.shape}, expected (n,)")
        masks[str(name)] = _index(ids, f"mask {name!r}", str(path), n_vertices)
    return masks


def _cache_file(cache_dir: Path, files: dict[str, Path | None]) -> Path:
    key = {"loader": LOADER_VERSION}
    for role, p in files.items():
        key[role] = [p.name, file_sha256(p)] if p is not None and p.is_file() else None
    digest = hashlib.sha256(canonical_json(key).encode()).hexdigest()
    return cache_dir / f"flame-{digest[:32]}.npz"


def _load_cached(path: Path) -> FlameModel | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        masks = {k[len("mask__") :]: arrays.pop(k) for k in list(arrays) if k.startswith("mask__")}
        name = str(arrays.pop("name").reshape(-1)[0])  # save_npz stores 0-d arrays as (1,)
        return FlameModel(**arrays, masks=masks, name=name)
    except Exception as exc:  # noqa: BLE001 - a bad cache entry is rebuilt, never trusted
        logger.warning("ignoring unreadable FLAME cache %s (%s); rebuilding it", path, exc)
        return None


def _save_cached(path: Path, model: FlameModel) -> None:
    arrays = {
        k: getattr(model, k)
        for k in (
            "v_template",
            "faces",
            "shapedirs",
            "exprdirs",
            "posedirs",
            "J_regressor",
            "weights",
            "parents",
            "lmk_faces",
            "lmk_bary",
        )
    }
    arrays.update({f"mask__{k}": v for k, v in model.masks.items()})
    arrays["name"] = np.array(model.name)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        save_npz(tmp, arrays)
        os.replace(tmp, path)
    except OSError as exc:
        logger.warning("could not write the FLAME cache %s (%s); continuing without it", path, exc)
        tmp.unlink(missing_ok=True)


def load_flame_files(
    dir: str | Path,
    model_file: str = "generic_model.pkl",
    embedding_file: str = "flame_static_embedding_68.pkl",
    masks_file: str | None = "FLAME_masks.pkl",
    *,
    cache_dir: str | Path | None = None,
) -> FlameModel:
    """Load the FLAME model, 68-point embedding and masks from ``dir``.

    Args:
        dir: folder holding the files (names may also be absolute paths).
        model_file: ``generic_model.pkl`` (FLAME 2020) or ``flame2023.pkl``.
        embedding_file: ``flame_static_embedding_68.pkl`` (TF_FLAME) or ``landmark_embedding.npy`` (DECA).
        masks_file: ``FLAME_masks.pkl``; ``None`` / ``""`` for no masks (no warning).
        cache_dir: if given, converted arrays are cached there as ``.npz`` keyed by file sha256.

    Returns:
        The validated :class:`FlameModel` (float64 arrays, FLAME frame, metres).

    Raises:
        FlameFileError: E501 missing file, E502 unsafe pickle, E503 malformed file.
    """
    dir = Path(dir).expanduser()
    if not dir.is_dir():
        raise missing_file_error(dir, "dir")
    files: dict[str, Path | None] = {
        "model": dir / model_file,
        "embedding": dir / embedding_file,
        "masks": dir / masks_file if masks_file else None,
    }
    for role in ("model", "embedding"):
        if not files[role].is_file():
            raise missing_file_error(files[role], role)
    cache_path = _cache_file(Path(cache_dir).expanduser(), files) if cache_dir is not None else None
    if cache_path is not None and cache_path.is_file():
        model = _load_cached(cache_path)
        if model is not None:
            logger.debug("FLAME model from cache %s", cache_path)
            return model
    arrays = read_model_file(files["model"])
    lmk_faces, lmk_bary = read_embedding_file(files["embedding"], arrays["faces"].shape[0])
    masks = read_masks_file(files["masks"], arrays["v_template"].shape[0])
    model = FlameModel(
        **arrays,
        lmk_faces=lmk_faces,
        lmk_bary=lmk_bary,
        masks=masks,
        name=f"FLAME {Path(model_file).name} + {Path(embedding_file).name}",
    )
    if cache_path is not None:
        _save_cached(cache_path, model)
    return model
