"""The one training loop: stepping, the non-finite check, clipping, metrics, checkpoints,
the progress bar and the run folder, for stage 1 and stage 2 alike.

A stage sets up what it trains and hands the loop a :class:`Trainee` (as each nerfstudio
model hands the one ``Trainer`` its parameter groups and a loss dict): the model, the
optimiser over its parameter groups (:func:`make_optimizer`), the dataset, the loss-dict
call and, where it needs them, a learning-rate schedule and an after-step hook. The loop
then runs steps ``[start, end)``; one step is a batch from the
:class:`~headprep.train.dataset.StepSampler`, the loss dict, the non-finite check (E713,
agreed over every DDP rank), backward, global-norm clipping of the optimiser's parameters
and the optimiser step. Rank 0 writes the run folder (``config.toml``, ``dataset.json``,
``metrics.csv``, ``checkpoints/step_*.pt`` + ``last.pt``) and the progress bar.

Its settings: :class:`~headprep.train.loop_config.LoopConfig`.
"""

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from rich.progress import Progress
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset

from headprep.errors import StageError
from headprep.pipeline.console import CONSOLE, stage_progress
from headprep.train import ddp
from headprep.train.checkpoint import save_checkpoint
from headprep.train.dataset import StepSampler
from headprep.train.loop_config import LoopConfig
from headprep.train.runlog import MetricsLog, make_run_dir, metric_fields, write_run_header
from headprep.train.stage1_config import TrainConfig

log = logging.getLogger("headprep")


@dataclass
class TrainResult:
    """What a finished (or resumed-and-finished) run leaves.

    Attributes:
        model: the trained model (unwrapped, on the training device).
        step: optimiser steps done in total.
        run_dir: the run folder (None on ranks > 0 or when writing is off).
        metrics: the last logged metrics (averaged over ranks).
        last_checkpoint: path of the final checkpoint (rank 0), or None.
        stage: 1 (model: GANHead), or 2 (model: GANHeadFull).
    """

    model: nn.Module
    step: int
    run_dir: Path | None
    metrics: dict[str, float] = field(default_factory=dict)
    last_checkpoint: Path | None = None
    stage: int = 1


@dataclass(frozen=True)
class RunRecord:
    """What the run folder and every checkpoint record of a run.

    Attributes:
        config: the resolved run config (``model_dump(mode="json")``).
        dataset_key: the dataset's key (:meth:`~headprep.train.dataset.Stage1Dataset.key`).
        scan_ids: the scans in latent-code order.
    """

    config: dict
    dataset_key: str
    scan_ids: list[str]


@dataclass
class Trainee:
    """What one stage hands the loop.

    Attributes:
        stage: 1 or 2 (the result's ``stage``; the E713 message).
        model: the unwrapped model: what the checkpoints hold and the result returns.
        optimizer: over the stage's parameter groups (:func:`make_optimizer`); its parameters
            are the ones clipped.
        dataset: map-style dataset keyed by ``(scan index, item seed)`` with a ``collate(items)``
            that makes a batch (with ``.to(device)``).
        loss_dict: ``(net, batch, epoch) -> {"loss": total, <term>: value, ...}``; ``net`` is
            the model as wrapped for DDP, ``batch`` is on the training device. The metrics
            CSV's columns are the model's ``LOSS_KEYS`` (the model owns its losses).
        section: the TOML section of the loop settings (named in the E713 hint).
        lr_at: ``step -> lr`` set on every group before the step (a function of the step
            alone, so a resumed run gets the same values), or None (constant).
        after_step: called after every optimiser step, or None.
    """

    stage: int
    model: nn.Module
    optimizer: torch.optim.Optimizer
    dataset: Dataset
    loss_dict: Callable[[nn.Module, Any, int], dict[str, Tensor]]
    section: str
    lr_at: Callable[[int], float] | None = None
    after_step: Callable[[], None] | None = None


def make_optimizer(cfg: LoopConfig, params) -> torch.optim.Adam:
    """Adam with the loop's learning rate and betas over ``params`` (parameters or groups)."""
    return torch.optim.Adam(params, lr=cfg.lr, betas=tuple(cfg.adam_betas))


def lr_at(lr: float, final_frac: float, step: int, total: int, start: float = 0.0) -> float:
    """``lr`` for the first ``start`` fraction of the run, then a cosine decay to
    ``lr * final_frac`` at the last step."""
    first = start * (total - 1)
    if final_frac >= 1.0 or total <= 1 or step <= first:
        return lr
    t = min((step - first) / (total - 1 - first), 1.0)
    return lr * (final_frac + (1.0 - final_frac) * 0.5 * (1.0 + math.cos(math.pi * t)))


def choose_run_dir(run_dir: str | Path | None, continue_in: Path | None, runs_dir: str | Path) -> Path:
    """The run folder: ``run_dir`` if given (created); else ``continue_in`` (a resumed
    checkpoint's run folder) when it is one (holds ``config.toml``); else a new
    ``<runs_dir>/<timestamp>/``."""
    if run_dir is not None:
        out = Path(run_dir)
        out.mkdir(parents=True, exist_ok=True)
        return out
    if continue_in is not None and (continue_in / "config.toml").is_file():
        return continue_in
    return make_run_dir(runs_dir)


def write_checkpoint(
    out_dir: Path, model: nn.Module, opt: torch.optim.Optimizer, step: int, record: RunRecord
) -> Path:
    """``checkpoints/step_<step>.pt`` and ``checkpoints/last.pt`` (a hard link, swapped atomically)."""
    path = save_checkpoint(
        out_dir / "checkpoints" / f"step_{step:07d}.pt",
        model=model,
        optimizer=opt,
        step=step,
        run_config=record.config,
        dataset_key=record.dataset_key,
        scan_ids=record.scan_ids,
    )
    last = out_dir / "checkpoints" / "last.pt"
    tmp = last.with_name(".last.pt.tmp")
    tmp.unlink(missing_ok=True)
    tmp.hardlink_to(path)
    tmp.replace(last)
    return path


def _progress(enabled: bool) -> Progress:
    return stage_progress(CONSOLE) if enabled else Progress(disable=True)


def run_loop(
    cfg: LoopConfig,
    trainee: Trainee,
    run: TrainConfig,
    *,
    info: ddp.DistInfo,
    start: int,
    record: RunRecord,
    out_dir: Path | None,
) -> TrainResult:
    """Run steps ``[start, end)`` of ``trainee`` (end: :meth:`LoopConfig.total_steps`).

    Args:
        cfg: the loop settings of the stage's section (``[train]`` or ``[stage2]``).
        trainee: what is trained (see :class:`Trainee`).
        run: the run-wide ``[train]`` keys: ``seed`` (batch order and item seeds),
            ``num_workers`` (data-loader processes), ``progress`` (the bar on rank 0, on a
            terminal only).
        info: this process in the data-parallel group.
        start: the first step (0, or a resumed checkpoint's step).
        record: what the run folder and the checkpoints record (its config's ``name``
            labels the progress bar).
        out_dir: the run folder (rank 0; None: nothing is written).

    Returns:
        A :class:`TrainResult`.
    """
    model, opt, n = trainee.model, trainee.optimizer, len(trainee.dataset)
    end = cfg.total_steps(n, info.world_size)
    metrics_log = None
    if out_dir is not None:
        write_run_header(out_dir, record.config, record.dataset_key, record.scan_ids)
        metrics_log = MetricsLog(out_dir / "metrics.csv", metric_fields(model.LOSS_KEYS))
        metrics_log.truncate_after(start)
    params = [p for group in opt.param_groups for p in group["params"]]
    net = ddp.wrap(model, info)
    sampler = StepSampler(
        n, cfg.batch_size, cfg.passes_per_epoch, run.seed, start, end, info.rank, info.world_size
    )
    data = trainee.dataset
    loader = DataLoader(data, batch_sampler=sampler, collate_fn=data.collate, num_workers=run.num_workers)
    result = TrainResult(model=model, step=start, run_dir=out_dir, stage=trainee.stage)
    bar = _progress(run.progress and info.is_main and CONSOLE.is_terminal)
    title = f"stage {trainee.stage} ({record.config.get('name', '')})"
    t_window, n_window = time.perf_counter(), 0
    with bar:
        task = bar.add_task(title, total=end, completed=start, rate="-")
        for step, batch in zip(range(start, end), loader):
            if trainee.lr_at is not None:
                for group in opt.param_groups:
                    group["lr"] = trainee.lr_at(step)
            epoch = sampler.epoch_of(step)
            out = trainee.loss_dict(net, batch.to(info.device), epoch)
            loss = out["loss"]
            if ddp.any_across(not bool(torch.isfinite(loss)), info):
                raise StageError(
                    "E713",
                    f"non-finite stage-{trainee.stage} loss at step {step} "
                    f"({ {k: float(v.detach()) for k, v in out.items()} })",
                    f"lower {trainee.section}.lr or resume from an earlier checkpoint",
                )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            opt.step()
            if trainee.after_step is not None:
                trainee.after_step()
            done = step + 1
            n_window += 1
            if done % cfg.log_every == 0 or done == end:
                rate = n_window / max(time.perf_counter() - t_window, 1e-9)
                result.metrics = _log_metrics(out, done, epoch, rate, info, metrics_log)
                bar.update(task, rate=f"{rate:.2f} steps/s, loss {result.metrics['loss']:.4f}")
                log.debug("step %d %s", done, result.metrics)
                t_window, n_window = time.perf_counter(), 0
            bar.update(task, completed=done)
            if out_dir is not None and (done % cfg.checkpoint_every == 0 or done == end):
                result.last_checkpoint = write_checkpoint(out_dir, model, opt, done, record)
            result.step = done
    ddp.barrier(info)
    return result


def _log_metrics(
    out: dict[str, Tensor], step: int, epoch: int, rate: float, info: ddp.DistInfo, metrics_log
) -> dict[str, float]:
    """The loss dict averaged over the ranks; a metrics CSV row (6 significant digits) on rank 0."""
    names = sorted(out)
    vals = ddp.mean_across(torch.stack([out[k].detach().float() for k in names]), info).tolist()
    if metrics_log is not None:
        metrics_log.write(
            {
                "step": step,
                "epoch": epoch,
                "steps_per_s": round(rate, 4),
                **{k: f"{v:.6g}" for k, v in zip(names, vals)},
                "time": round(time.time(), 3),
            }
        )
    return {"step": step, "epoch": epoch, "steps_per_s": rate, **dict(zip(names, vals))}
