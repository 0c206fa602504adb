"""The stage-1 training loop (geometry network + deformation module).

One code path for one CPU process, one GPU and ``torchrun`` DDP (see :mod:`headprep.train.ddp`).
Each step: a batch of scans (``train.batch_size`` per process) with ``points_near +
points_uniform`` posed occupancy points each, the stage-1 losses
(:func:`headprep.model.losses.stage1_loss_dict`, with ``train.objective``'s switches),
backward, global-norm clipping and an Adam step. The bone losses (and, with
``flame_targets = "precomputed_first_epoch"``, the precomputed FLAME targets) are on while
``epoch < pretrain_epochs``, one epoch being ``passes_per_epoch`` visits of every scan.
Rank 0 writes the run folder, the metrics CSV, the checkpoints and the progress bar.

Errors: E713 a non-finite loss; E714 the run cannot start (no scans, bf16 without CUDA,
precomputed targets missing).
"""

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from headprep.errors import StageError
from headprep.flame.model import FlameModel
from headprep.model.ganhead import GANHead
from headprep.pipeline.console import CONSOLE
from headprep.train import ddp
from headprep.train.checkpoint import load_checkpoint, restore, save_checkpoint
from headprep.train.dataset import Stage1Dataset, StepSampler, collate
from headprep.train.run_config import Stage1RunConfig
from headprep.train.runlog import MetricsLog, make_run_dir, train_progress, write_run_header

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
        stage: 1, or 2 for :func:`headprep.train.stage2.train_stage2` (model: GANHeadFull).
    """

    model: GANHead
    step: int
    run_dir: Path | None
    metrics: dict[str, float] = field(default_factory=dict)
    last_checkpoint: Path | None = None
    stage: int = 1


def total_steps(cfg: Stage1RunConfig, n_scans: int, world_size: int) -> int:
    """``max_steps`` if set, else ``ceil(max_epochs * steps_per_epoch)``."""
    tc = cfg.train
    if tc.max_steps is not None:
        return tc.max_steps
    return math.ceil(tc.max_epochs * n_scans * tc.passes_per_epoch / (tc.batch_size * world_size))


def train_stage1(
    cfg: Stage1RunConfig,
    dataset: Stage1Dataset,
    flame: FlameModel,
    *,
    resume: str | Path | None = None,
    run_dir: str | Path | None = None,
    write_run: bool = True,
) -> TrainResult:
    """Train (or resume) stage 1.

    Args:
        cfg: the resolved run config.
        dataset: the scans (latent-code row i = dataset scan i).
        flame: the FLAME-format model the scans were fitted with (FLAME frame).
        resume: a checkpoint to continue from (exactly: model, optimiser, RNG, step).
        run_dir: where to write; default a new ``<runs_dir>/<timestamp>/``, or the resumed
            checkpoint's run folder.
        write_run: False skips the run folder, CSV and checkpoints (benchmarks).

    Returns:
        A :class:`TrainResult`.
    """
    tc = cfg.train
    if len(dataset) == 0:
        raise StageError("E714", "no scans to train on", "check the manifest and run 'headprep sample'")
    if tc.flame_targets == "precomputed_first_epoch" and not dataset.with_nn:
        raise StageError(
            "E714",
            "train.flame_targets = 'precomputed_first_epoch' but the dataset has no precomputed targets",
            "build it with with_nn=True (run 'headprep skin-targets')",
        )
    info = ddp.init_distributed(tc.device, tc.ddp_timeout_min)
    log.info("stage-1 objective %r: %s", tc.objective, tc.switches())
    if tc.precision == "bf16" and info.device.type != "cuda":
        raise StageError(
            "E714", "train.precision = 'bf16' needs a CUDA device", "use precision = 'fp32' on CPU"
        )
    torch.manual_seed(tc.seed)  # initialisation (identical on every rank; DDP also broadcasts rank 0's)
    model = GANHead(cfg.model, flame, len(dataset), tc).to(info.device)
    opt = torch.optim.Adam(model.parameters(), lr=tc.lr, betas=tuple(tc.adam_betas))
    run_cfg = cfg.model_dump(mode="json")
    key = dataset.key()
    start = 0
    if resume is not None:
        start = restore(load_checkpoint(resume, info.device), model, opt, dataset_key=key)
    end = total_steps(cfg, len(dataset), info.world_size)
    out_dir = None
    metrics_log = None
    if write_run and info.is_main:
        if run_dir is not None:
            out_dir = Path(run_dir)
            out_dir.mkdir(parents=True, exist_ok=True)
        elif resume is not None and (Path(resume).parent.parent / "config.toml").is_file():
            out_dir = Path(resume).parent.parent
        else:
            out_dir = make_run_dir(cfg.runs_dir)
        write_run_header(out_dir, run_cfg, key, dataset.scan_ids)
        metrics_log = MetricsLog(out_dir / "metrics.csv")
        metrics_log.truncate_after(start)
    net = ddp.wrap(model, info)
    sampler = StepSampler(
        len(dataset), tc.batch_size, tc.passes_per_epoch, tc.seed, start, end, info.rank, info.world_size
    )
    loader = DataLoader(dataset, batch_sampler=sampler, collate_fn=collate, num_workers=tc.num_workers)
    result = TrainResult(model=model, step=start, run_dir=out_dir)
    progress = train_progress(CONSOLE, tc.progress and info.is_main and CONSOLE.is_terminal)
    t_window, n_window = time.perf_counter(), 0
    with progress:
        task = progress.add_task(f"stage 1 ({cfg.name})", total=end, completed=start, rate="-", loss="-")
        for step, batch in zip(range(start, end), loader):
            for group in opt.param_groups:  # a function of the step alone: resumes exactly
                group["lr"] = lr_at(tc.lr, tc.lr_final_frac, step, end, tc.lr_decay_start)
            pretrain = sampler.epoch_of(step) < tc.pretrain_epochs
            out = net(
                batch.to(info.device),
                pretrain=pretrain,
                precomputed_targets=pretrain and tc.flame_targets == "precomputed_first_epoch",
            )
            loss = out["loss"]
            if ddp.any_across(not bool(torch.isfinite(loss)), info):
                raise StageError(
                    "E713",
                    f"non-finite stage-1 loss at step {step} ({ {k: float(v) for k, v in out.items()} })",
                    "lower train.lr or resume from an earlier checkpoint",
                )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if tc.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
            opt.step()
            done = step + 1
            n_window += 1
            if done % tc.log_every == 0 or done == end:
                rate = n_window / max(time.perf_counter() - t_window, 1e-9)
                names = sorted(out)
                vals = ddp.mean_across(torch.stack([out[k].detach().float() for k in names]), info).tolist()
                result.metrics = {
                    "step": done,
                    "epoch": sampler.epoch_of(step),
                    "steps_per_s": rate,
                    **dict(zip(names, vals)),
                }
                if metrics_log is not None:
                    metrics_log.write(
                        {
                            "step": done,
                            "epoch": sampler.epoch_of(step),
                            "steps_per_s": round(rate, 4),
                            **{k: f"{v:.6g}" for k, v in zip(names, vals)},
                            "time": round(time.time(), 3),
                        }
                    )
                progress.update(task, rate=f"{rate:.2f}", loss=f"{result.metrics['loss']:.4f}")
                log.debug("step %d %s", done, result.metrics)
                t_window, n_window = time.perf_counter(), 0
            progress.update(task, completed=done)
            if out_dir is not None and (done % tc.checkpoint_every == 0 or done == end):
                result.last_checkpoint = _checkpoint(
                    out_dir, model, opt, done, run_cfg, key, dataset.scan_ids
                )
            result.step = done
    ddp.barrier(info)
    return result


def lr_at(lr: float, final_frac: float, step: int, total: int, start: float = 0.0) -> float:
    """``lr`` for the first ``start`` fraction of the run, then a cosine decay to
    ``lr * final_frac`` at the last step."""
    first = start * (total - 1)
    if final_frac >= 1.0 or total <= 1 or step <= first:
        return lr
    t = min((step - first) / (total - 1 - first), 1.0)
    return lr * (final_frac + (1.0 - final_frac) * 0.5 * (1.0 + math.cos(math.pi * t)))


def _checkpoint(out_dir: Path, model, opt, step: int, run_cfg: dict, key: str, scan_ids: list[str]) -> Path:
    path = save_checkpoint(
        out_dir / "checkpoints" / f"step_{step:07d}.pt",
        model=model,
        optimizer=opt,
        step=step,
        run_config=run_cfg,
        dataset_key=key,
        scan_ids=scan_ids,
    )
    last = out_dir / "checkpoints" / "last.pt"
    tmp = last.with_name(".last.pt.tmp")
    tmp.unlink(missing_ok=True)
    tmp.hardlink_to(path)
    tmp.replace(last)
    return path
