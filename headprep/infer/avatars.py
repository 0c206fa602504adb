"""Trained models and avatars for inference: load a checkpoint, pick / sample / interpolate codes.

An :class:`Avatar` is what the networks need to build one head: the three codes
(z_shape, z_detail, z_color) and the FLAME identity ``betas`` that conditions the
shape-removal net and the skeleton. It is saved as ``avatar.npz`` (float32 arrays).

Sampling (:func:`sample_avatars`) follows the auto-decoder view: the trained code tables
are samples of the code distribution, so new codes are drawn from the Gaussian with the
tables' mean and covariance, ``z = mu + scale (Z - mu)^T g / sqrt(n - 1)``, g ~ N(0, I_n),
which is exactly N(mu, scale^2 Sigma) for the empirical covariance Sigma (singular when
there are fewer rows than dimensions: samples stay in the span of the training codes).
With fewer than ``min_codes`` rows, codes come from N(0, sigma^2). Identities are drawn the
same way from the training scans' betas (zero betas for a stage-1 checkpoint, which does
not store them). The reference builds z_color from z_detail's statistics (its §2.13 bug);
each table here has its own.

Errors: E718 a checkpoint, avatar file or scan name is not usable for inference.
"""

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from headprep.artifacts import load_npz, save_npz
from headprep.errors import StageError
from headprep.flame.model import FlameModel
from headprep.infer.config_diff import weight_config_diff
from headprep.model.ganhead_full import GANHeadFull
from headprep.train.checkpoint import load_checkpoint
from headprep.train.run_config import Stage1RunConfig

AVATAR_KEYS = ("z_shape", "z_detail", "z_color", "betas")


@dataclass
class LoadedModel:
    """A checkpoint ready for inference.

    Attributes:
        model: the model (eval mode, on ``device``); ``model.fine_trained`` says whether
            N and T are trained (stage-2 checkpoint).
        config: the run config stored in the checkpoint.
        flame: the FLAME-format model (FLAME frame).
        scan_ids: training scans in code-table order.
        stage: 1 or 2.
        path: the checkpoint file.
        digest: sha256 of the checkpoint file (recorded with every output).
    """

    model: GANHeadFull
    config: Stage1RunConfig
    flame: FlameModel
    scan_ids: list[str]
    stage: int
    path: Path
    digest: str

    @property
    def device(self) -> torch.device:
        return self.model.z_detail.weight.device

    @property
    def has_fine(self) -> bool:
        return bool(self.model.fine_trained)


def resolve_device(name: str = "auto") -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with Path(path).open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def load_model(path: str | Path, flame: FlameModel | None = None, device: str = "auto") -> LoadedModel:
    """Load a stage-1 or stage-2 checkpoint (``flame`` default: the run config's FLAME source)."""
    from headprep.train.stage2 import checkpoint_stage

    path = Path(path)
    dev = resolve_device(device)
    state = load_checkpoint(path, dev)
    cfg = Stage1RunConfig.model_validate(state["run_config"])
    if flame is None:
        from headprep.flame.source import get_flame

        flame = get_flame(cfg.flame)
    stage = checkpoint_stage(state)
    model = GANHeadFull(cfg.model, flame, len(state["scan_ids"]), cfg.train)
    target = model if stage == 2 else model.coarse
    try:
        target.load_state_dict(state["model"])
    except RuntimeError as exc:
        pre = "" if stage == 2 else "coarse."
        diff = weight_config_diff(
            {pre + k: v for k, v in state["model"].items()},
            {pre + k: v for k, v in target.state_dict().items()},
        )
        raise StageError(
            "E718",
            f"checkpoint {path} (stage {stage}, config {cfg.name!r}) does not fit its own model config; "
            f"differing keys: {'; '.join(diff) or str(exc).splitlines()[0]}",
            "the weights come from a run with other model sizes (or another FLAME model): use that run's "
            "checkpoint with its own config, or retrain",
        ) from exc
    model.to(dev).eval()
    for p in model.parameters():
        p.requires_grad_(False)
    return LoadedModel(model, cfg, flame, list(state["scan_ids"]), stage, path, file_digest(path))


@dataclass(frozen=True)
class Avatar:
    """Codes and identity of one head (float32 numpy vectors)."""

    z_shape: np.ndarray
    z_detail: np.ndarray
    z_color: np.ndarray
    betas: np.ndarray
    name: str = "avatar"

    def save(self, path: Path) -> None:
        save_npz(path, {k: np.asarray(getattr(self, k), np.float32) for k in AVATAR_KEYS})

    @classmethod
    def load(cls, path: str | Path, lm: LoadedModel | None = None) -> "Avatar":
        path = Path(path)
        try:
            a = load_npz(path)
            av = cls(**{k: np.array(a[k], np.float32) for k in AVATAR_KEYS}, name=path.stem)
        except (OSError, KeyError, ValueError) as exc:
            raise StageError(
                "E718",
                f"avatar file {path} is unreadable: {exc}",
                f"an avatar.npz holds {', '.join(AVATAR_KEYS)}",
            ) from exc
        if lm is not None:
            check_sizes(av, lm)
        return av

    def tensors(self, device) -> dict[str, torch.Tensor]:
        """Each field as a (1, d) float32 tensor."""
        return {
            k: torch.as_tensor(getattr(self, k), dtype=torch.float32, device=device)[None]
            for k in AVATAR_KEYS
        }


def check_sizes(av: Avatar, lm: LoadedModel) -> None:
    m = lm.model
    want = {
        "z_shape": m.coarse.z_shape.embedding_dim,
        "z_detail": m.z_detail.embedding_dim,
        "z_color": m.z_color.embedding_dim,
        "betas": m.train_betas.shape[1],
    }
    for k, n in want.items():
        if getattr(av, k).shape != (n,):
            raise StageError(
                "E718",
                f"avatar {av.name!r}: {k} has shape {getattr(av, k).shape}, the model wants ({n},)",
                f"use an avatar written with checkpoint {lm.path.name}'s model",
            )


def code_tables(lm: LoadedModel) -> dict[str, np.ndarray]:
    """The trained code tables and identities (rows = training scans), float32 numpy."""
    m = lm.model
    t = lambda x: x.detach().cpu().float().numpy()  # noqa: E731
    return {
        "z_shape": t(m.coarse.z_shape.weight),
        "z_detail": t(m.z_detail.weight),
        "z_color": t(m.z_color.weight),
        "betas": t(m.train_betas),
    }


def training_avatar(lm: LoadedModel, scan: str) -> Avatar:
    """The codes of a training scan, by scan id (or its row number)."""
    if scan in lm.scan_ids:
        i = lm.scan_ids.index(scan)
    elif scan.isdigit() and int(scan) < len(lm.scan_ids):
        i = int(scan)
    else:
        shown = ", ".join(lm.scan_ids[:8]) + (" ..." if len(lm.scan_ids) > 8 else "")
        raise StageError("E718", f"scan {scan!r} is not a training scan of {lm.path}", f"one of: {shown}")
    tabs = code_tables(lm)
    return Avatar(**{k: tabs[k][i].copy() for k in AVATAR_KEYS}, name=lm.scan_ids[i])


def gaussian_rows(
    table: np.ndarray, n: int, rng: np.random.Generator, scale: float, min_rows: int, sigma: float
):
    """n draws of N(mean, scale^2 cov) of the table's rows (or N(0, sigma^2) with too few rows)."""
    rows, dim = table.shape
    if rows < max(min_rows, 2):
        return sigma * rng.standard_normal((n, dim))
    mu = table.mean(0)
    g = rng.standard_normal((n, rows))
    return mu + scale * g @ (table - mu) / np.sqrt(rows - 1)


def sample_avatars(
    lm: LoadedModel, n: int, seed: int, scale: float = 1.0, min_codes: int = 2, sigma: float = 0.5
) -> list[Avatar]:
    """n new avatars (see the module docstring); the same seed gives the same avatars."""
    rng = np.random.default_rng(seed)
    tabs = code_tables(lm)
    drawn = {}
    for k in AVATAR_KEYS:
        if k == "betas" and not lm.has_fine:  # stage 1 stores no identities: the mean head
            drawn[k] = np.zeros((n, tabs[k].shape[1]))
        else:
            drawn[k] = gaussian_rows(tabs[k], n, rng, scale, min_codes, sigma)
    return [
        Avatar(**{k: drawn[k][i].astype(np.float32) for k in AVATAR_KEYS}, name=f"sample_{i:03d}")
        for i in range(n)
    ]


def interpolate(a: Avatar, b: Avatar, steps: int) -> list[Avatar]:
    """``steps`` avatars from a to b (both included), every code and the identity linearly."""
    ts = np.linspace(0.0, 1.0, max(steps, 2))
    return [
        Avatar(
            **{k: ((1 - t) * getattr(a, k) + t * getattr(b, k)).astype(np.float32) for k in AVATAR_KEYS},
            name=f"interp_{i:03d}",
        )
        for i, t in enumerate(ts)
    ]
