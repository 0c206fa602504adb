"""Stage 1: set up the geometry network + deformation module for the training loop.

One code path for one CPU process, one GPU and ``torchrun`` DDP (see :mod:`headprep.train.ddp`).
This module builds what stage 1 trains (a :class:`~headprep.model.ganhead.GANHead` with the
``[train]`` loss settings, Adam over all its parameters, the learning-rate schedule, the
resumed state) and hands it to :func:`headprep.train.loop.run_loop`, which runs the steps,
the non-finite check, clipping, metrics, checkpoints and the run folder. Each step: a batch of
scans (``train.batch_size`` per process) with ``points_near + points_uniform`` posed
occupancy points each and the stage-1 losses (:meth:`GANHead.get_loss_dict
<headprep.model.ganhead.GANHead.get_loss_dict>`, with ``train.objective``'s switches). The
bone losses (and, with ``flame_targets = "precomputed_first_epoch"``, the precomputed FLAME
targets) are on while ``epoch < pretrain_epochs``, one epoch being ``passes_per_epoch`` visits
of every scan.

Errors: E713 a non-finite loss; E714 the run cannot start (no scans, bf16 without CUDA,
precomputed targets missing).
"""

import logging
from pathlib import Path

import torch

from headprep.errors import StageError
from headprep.flame.model import FlameModel
from headprep.model.ganhead import GANHead
from headprep.train import ddp
from headprep.train.checkpoint import load_checkpoint, restore
from headprep.train.dataset import Stage1Dataset
from headprep.train.loop import (
    RunRecord,
    Trainee,
    TrainResult,
    choose_run_dir,
    lr_at,
    make_optimizer,
    run_loop,
)
from headprep.train.run_config import Stage1RunConfig

log = logging.getLogger("headprep")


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
    opt = make_optimizer(tc, model.parameters())
    record = RunRecord(cfg.model_dump(mode="json"), dataset.key(), dataset.scan_ids)
    start = 0
    if resume is not None:
        start = restore(load_checkpoint(resume, info.device), model, opt, dataset_key=record.dataset_key)
    end = tc.total_steps(len(dataset), info.world_size)
    out_dir = None
    if write_run and info.is_main:
        resumed_dir = Path(resume).parent.parent if resume is not None else None
        out_dir = choose_run_dir(run_dir, resumed_dir, cfg.runs_dir)
    precomputed = tc.flame_targets == "precomputed_first_epoch"

    def loss_dict(net, batch, epoch: int) -> dict:
        pretrain = epoch < tc.pretrain_epochs
        return net(batch, pretrain=pretrain, precomputed_targets=pretrain and precomputed)

    trainee = Trainee(
        stage=1,
        model=model,
        optimizer=opt,
        dataset=dataset,
        loss_dict=loss_dict,
        section="train",
        lr_at=lambda step: lr_at(tc.lr, tc.lr_final_frac, step, end, tc.lr_decay_start),
    )
    return run_loop(tc, trainee, tc, info=info, start=start, record=record, out_dir=out_dir)
