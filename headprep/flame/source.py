"""Where the FLAME model comes from: the real files or the seeded stand-in.

``get_flame(cfg.flame)`` is the one entry point the stages' runner uses. With
``source = "files"`` it reads the files in ``cfg.resolved_dir()`` (``flame.dir`` or
``$HEADPREP_FLAME_DIR``) through :func:`headprep.flame.loader.load_flame_files`; with
``source = "standin"`` it builds ``headprep.flame.standin.make_standin(seed)``. Both are
memoised per process (a worker loads the model once). Memoised models are shared: treat
their arrays as read-only.

The converted real files are also cached on disk as a pickle-free ``.npz`` under
``$HEADPREP_FLAME_CACHE_DIR`` (default ``$XDG_CACHE_HOME/headprep/flame`` or
``~/.cache/headprep/flame``; set it to ``off`` to disable). It is a derivative of the
licensed model: keep it out of repositories and shared data sets.

:func:`flame_files_hash` gives the FLAME part of the cache keys of FLAME-using stages.

Saying which model is in use: :func:`flame_info` is the ``{"source", "name"}`` record stamped
into FLAME-using cache entries (``meta.json``), run summaries, the report and every exported
file; :func:`standin_notice` is the one line every command that uses the stand-in prints at
its start (on stderr), with how to switch to the real files.

Codes: E501 (no folder / file), plus the loader's E502 / E503.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from headprep.artifacts import canonical_json
from headprep.errors import FlameFileError
from headprep.flame.config import FlameConfig, standin_notice  # noqa: F401  (re-exported)
from headprep.flame.loader import (
    DIR_HINT,
    LOADER_VERSION,
    WHERE_TO_GET,
    file_sha256,
    load_flame_files,
    missing_file_error,
)
from headprep.flame.model import FlameModel

_STANDIN_MEMO: dict[int, FlameModel] = {}
_FILES_MEMO: dict[tuple, FlameModel] = {}


def flame_cache_dir() -> Path | None:
    """Disk cache folder for converted FLAME files, or ``None`` when disabled."""
    env = os.environ.get("HEADPREP_FLAME_CACHE_DIR")
    if env is not None:
        return None if env.strip().lower() in ("", "0", "off", "none", "false") else Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "headprep" / "flame"


def flame_file_paths(cfg: FlameConfig) -> dict[str, Path | None]:
    """The model / embedding / masks paths of a ``source="files"`` config (masks may be ``None``)."""
    d = cfg.resolved_dir()
    if d is None:
        raise FlameFileError(
            "E501",
            "flame.source is 'files' but no FLAME folder is configured",
            f"{WHERE_TO_GET['model']}; {DIR_HINT}",
        )
    d = d.expanduser()
    return {
        "model": d / cfg.model_file,
        "embedding": d / cfg.embedding_file,
        "masks": d / cfg.masks_file if cfg.masks_file else None,
    }


def _files_key(paths: dict[str, Path | None]) -> tuple:
    key = []
    for role, p in sorted(paths.items()):
        st = p.stat() if p is not None and p.is_file() else None
        key.append((role, str(p), None if st is None else (st.st_size, st.st_mtime_ns)))
    return tuple(key)


def _standin(seed: int) -> FlameModel:
    if seed not in _STANDIN_MEMO:
        from headprep.flame.standin import make_standin  # written separately; imported on demand

        _STANDIN_MEMO[seed] = make_standin(seed)
    return _STANDIN_MEMO[seed]


def get_flame(cfg: FlameConfig) -> FlameModel:
    """The FLAME model a pipeline config asks for (memoised per process).

    Args:
        cfg: the ``flame`` section of the pipeline config.

    Raises:
        FlameFileError: E501 no folder / missing file, E502 unsafe pickle, E503 malformed file.
    """
    if cfg.source == "standin":
        return _standin(cfg.standin_seed)
    paths = flame_file_paths(cfg)  # raises E501 without a folder
    key = _files_key(paths)
    if key not in _FILES_MEMO:
        _FILES_MEMO[key] = load_flame_files(
            cfg.resolved_dir(),
            cfg.model_file,
            cfg.embedding_file,
            cfg.masks_file or None,
            cache_dir=flame_cache_dir(),
        )
    return _FILES_MEMO[key]


def flame_info(cfg: FlameConfig, model: FlameModel | None = None) -> dict[str, str]:
    """``{"source": "standin" | "files", "name": <FlameModel.name>}`` of the model ``cfg``
    selects (``model``: that model, when the caller has it; else :func:`get_flame`, memoised).

    Raises:
        FlameFileError: E501-E503 when ``source="files"`` and the files cannot be loaded.
    """
    model = model if model is not None else get_flame(cfg)
    return {"source": cfg.source, "name": model.name}


def flame_files_hash(cfg: FlameConfig) -> str:
    """Content hash of the FLAME model a config selects, for stage cache keys.

    ``source="files"``: sha256 of canonical JSON of each file's name and sha256 (masks
    ``null`` when absent) plus the loader version. ``source="standin"``:
    ``"standin-<seed>-<model.content_hash()>"``.
    """
    if cfg.source == "standin":
        return f"standin-{cfg.standin_seed}-{_standin(cfg.standin_seed).content_hash()}"
    parts: dict[str, object] = {"loader": LOADER_VERSION}
    for role, p in flame_file_paths(cfg).items():
        if p is not None and p.is_file():
            parts[role] = [p.name, file_sha256(p)]
        elif role == "masks":
            parts[role] = None
        else:
            raise missing_file_error(p, role)
    return hashlib.sha256(canonical_json(parts).encode()).hexdigest()
