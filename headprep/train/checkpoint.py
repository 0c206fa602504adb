"""Checkpoints that resume a run exactly: model, optimiser, RNG states, step, configs.

Written atomically (temporary file + ``os.replace``) and read with
``torch.load(weights_only=True)``: every RNG state is stored as tensors / plain Python
values, so no pickled objects are needed. Errors: E712 a checkpoint is missing, unreadable
or from an incompatible run.
"""

import os
import random
from pathlib import Path

import numpy as np
import torch
from torch import nn

from headprep.errors import StageError

CHECKPOINT_VERSION = 1


def rng_state() -> dict:
    """The global RNG states (torch CPU / CUDA, numpy, python) as tensors and plain values."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "name": name,
            "keys": torch.from_numpy(keys.astype(np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached": float(cached),
        },
        "python": _to_plain(random.getstate()),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    """Restore :func:`rng_state`."""
    torch.set_rng_state(state["torch"].cpu())  # map_location may have moved it
    n = state["numpy"]
    np.random.set_state(
        (n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"])
    )
    random.setstate(_to_tuple(state["python"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([t.cpu() for t in state["cuda"]])


def _to_plain(x):
    return [_to_plain(v) for v in x] if isinstance(x, tuple | list) else x


def _to_tuple(x):
    return tuple(_to_tuple(v) for v in x) if isinstance(x, list) else x


def save_checkpoint(
    path: str | Path,
    *,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    step: int,
    run_config: dict,
    dataset_key: str,
    scan_ids: list[str],
) -> Path:
    """Write a checkpoint for the state *after* ``step`` optimiser steps."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {
        "version": CHECKPOINT_VERSION,
        "step": int(step),
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "rng": rng_state(),
        "run_config": run_config,
        "dataset_key": dataset_key,
        "scan_ids": list(scan_ids),
    }
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    torch.save(state, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    """Read a checkpoint written by :func:`save_checkpoint`."""
    path = Path(path)
    if not path.is_file():
        raise StageError(
            "E712", f"checkpoint {path} not found", "pass a runs/<timestamp>/checkpoints/*.pt file"
        )
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # corrupt or foreign file
        raise StageError("E712", f"checkpoint {path} is unreadable: {exc}", "use another checkpoint") from exc
    if not isinstance(state, dict) or state.get("version") != CHECKPOINT_VERSION:
        raise StageError(
            "E712",
            f"checkpoint {path} has version {state.get('version')!r}, expected {CHECKPOINT_VERSION}",
            "resume with the headprep version that wrote it",
        )
    return state


def restore(
    state: dict,
    model: nn.Module,
    optimizer: torch.optim.Optimizer | None = None,
    dataset_key: str | None = None,
    rng: bool = True,
) -> int:
    """Load a checkpoint's state into ``model`` (and ``optimizer``); returns the step to resume at."""
    if dataset_key is not None and state["dataset_key"] != dataset_key:
        raise StageError(
            "E712",
            f"checkpoint was trained on dataset {state['dataset_key'][:16]}, this run has {dataset_key[:16]}",
            "resume with the same scans and stage outputs, or start a new run",
        )
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as exc:  # other network sizes or another FLAME model
        raise StageError(
            "E712",
            f"checkpoint does not fit this model: {str(exc).splitlines()[0]}",
            "resume with the model config and FLAME model of the checkpoint's run (its config.toml)",
        ) from exc
    if optimizer is not None:
        optimizer.load_state_dict(state["optimizer"])
    if rng:
        set_rng_state(state["rng"])
    return int(state["step"])
