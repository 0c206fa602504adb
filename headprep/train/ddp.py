"""One code path for one CPU process, one GPU and ``torchrun`` data parallelism.

``torchrun --nproc_per_node=N -m headprep.train --config ...`` sets RANK / WORLD_SIZE /
LOCAL_RANK / MASTER_ADDR / MASTER_PORT; :func:`init_distributed` then joins the group with
NCCL on GPUs and gloo on CPUs. Without those variables it is a single process. The group's
timeout (``train.ddp_timeout_min``, default 6 h) bounds every collective and barrier: the
barrier after the stage-2 precompute waits for the slowest rank's share of the scans, which
at the reference size takes far longer than NCCL's default 10 minutes. Errors: E715
distributed set-up failed.
"""

import os
from dataclasses import dataclass
from datetime import timedelta

import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from headprep.errors import StageError


@dataclass(frozen=True)
class DistInfo:
    """This process in the data-parallel group."""

    rank: int
    world_size: int
    local_rank: int
    device: torch.device
    backend: str | None  # None: not distributed

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def pick_device(pref: str, local_rank: int = 0) -> torch.device:
    """``"auto"`` -> CUDA (this rank's GPU) when available, else CPU."""
    if pref == "cuda" and not torch.cuda.is_available():
        raise StageError(
            "E715",
            "train.device = 'cuda' but no CUDA device is visible",
            "set train.device = 'cpu' or 'auto'",
        )
    if pref in ("auto", "cuda") and torch.cuda.is_available():
        return torch.device("cuda", local_rank % torch.cuda.device_count())
    return torch.device("cpu")


def init_distributed(device_pref: str = "auto", timeout_min: float | None = None) -> DistInfo:
    """Join the torchrun group if the environment names one (idempotent: a group already
    joined keeps its timeout). ``timeout_min``: the group's collective / barrier timeout
    (None: torch's default)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    device = pick_device(device_pref, local_rank)
    if world <= 1 and not dist.is_initialized():
        return DistInfo(0, 1, 0, device, None)
    backend = "nccl" if device.type == "cuda" else "gloo"
    if not dist.is_initialized():
        if device.type == "cuda":
            torch.cuda.set_device(device)
        try:
            kw = {} if timeout_min is None else {"timeout": timedelta(minutes=timeout_min)}
            dist.init_process_group(backend=backend, init_method="env://", **kw)
        except Exception as exc:
            raise StageError(
                "E715",
                f"could not join the process group ({backend}): {exc}",
                "launch with torchrun, or check MASTER_ADDR / MASTER_PORT",
            ) from exc
    return DistInfo(dist.get_rank(), dist.get_world_size(), local_rank, device, dist.get_backend())


def wrap(model: nn.Module, info: DistInfo) -> nn.Module:
    """DistributedDataParallel around ``model`` when distributed (gradients averaged), else ``model``."""
    if not info.distributed:
        return model
    ids = [info.device.index] if info.device.type == "cuda" else None
    return DistributedDataParallel(model, device_ids=ids)


def mean_across(values: torch.Tensor, info: DistInfo) -> torch.Tensor:
    """Average a tensor over the ranks (identity in one process)."""
    if not info.distributed:
        return values
    out = values.clone()
    dist.all_reduce(out, op=dist.ReduceOp.SUM)
    return out / info.world_size


def any_across(flag: bool, info: DistInfo) -> bool:
    """True on every rank if ``flag`` is true on any rank."""
    if not info.distributed:
        return flag
    t = torch.tensor([1.0 if flag else 0.0], device=info.device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item() > 0)


def barrier(info: DistInfo) -> None:
    if info.distributed:
        dist.barrier()


def shutdown(info: DistInfo) -> None:
    """Leave the process group (only if this module's caller joined one)."""
    if info.distributed and dist.is_initialized():
        dist.destroy_process_group()
