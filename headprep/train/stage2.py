"""The stage-2 training loop (normal + texture networks; the stage-1 parts frozen).

Start: ``headprep train --config ... --set train.stage=2 --resume CKPT``. With a **stage-1**
checkpoint, stage 2 starts at step 0 in a new run folder: the stage-1 weights are loaded
into :attr:`GANHeadFull.coarse` and frozen, the correspondences of every scan's training
views are precomputed (:mod:`headprep.train.precompute`; cached under
``<stage-1 run>/precompute/`` unless ``stage2.precompute_dir`` says otherwise; keyed by the
stage-1 weights, so every stage-2 run from the same checkpoint shares them), and only
z_detail, z_color, N and T train. With a **stage-2** checkpoint the run resumes exactly
(model, optimiser, RNG, step) in that checkpoint's run folder.

This module sets up what stage 2 trains (a :class:`GANHeadFull` built with the ``[stage2]``
loss settings, its parameter groups, the after-step hook that marks the fine fields trained,
the precomputed correspondences) and hands it to :func:`headprep.train.loop.run_loop`. Run
folder (as stage 1): ``config.toml``, ``dataset.json``, ``metrics.csv``,
``checkpoints/step_*.pt`` + ``last.pt``, plus ``init.json`` (the stage-1 checkpoint, its
weights' hash and the precompute folder). Each step: ``stage2.batch_size`` scans per
process, their surface samples and one random view each, the stage-2 losses
(:meth:`GANHeadFull.get_loss_dict <headprep.model.ganhead_full.GANHeadFull.get_loss_dict>`),
backward, clipping, Adam on the stage-2 parameters. DDP as in stage 1; each rank precomputes
its share of the scans, then all read the cache.

Errors: E713 a non-finite loss; E717 stage 2 cannot start (no or wrong checkpoint, scans
without views, scan list differs from the checkpoint's).
"""

import logging
import time
from functools import partial
from pathlib import Path

import torch

from headprep.artifacts import read_json, write_json
from headprep.errors import StageError
from headprep.flame.model import FlameModel
from headprep.model.ganhead_full import GANHeadFull, coarse_state_hash
from headprep.train import ddp
from headprep.train.checkpoint import load_checkpoint, restore
from headprep.train.dataset import Stage1Dataset
from headprep.train.loop import RunRecord, Trainee, TrainResult, choose_run_dir, make_optimizer, run_loop
from headprep.train.precompute import cached_correspondences
from headprep.train.run_config import Stage1RunConfig
from headprep.train.stage2_data import Stage2Dataset

log = logging.getLogger("headprep")


def checkpoint_stage(state: dict) -> int:
    """1 or 2: the training stage a loaded checkpoint was written by."""
    return int(state.get("run_config", {}).get("train", {}).get("stage", 1))


def _precompute_dir(cfg: Stage1RunConfig, init_path: Path, run_dir: Path | None) -> Path:
    if cfg.stage2.precompute_dir:
        return Path(cfg.stage2.precompute_dir)
    stage1_run = init_path.resolve().parent.parent
    if (stage1_run / "config.toml").is_file():
        return stage1_run / "precompute"
    return (run_dir or Path(cfg.runs_dir)) / "precompute"


def _start_error(msg: str, hint: str) -> StageError:
    return StageError("E717", msg, hint)


def train_stage2(
    cfg: Stage1RunConfig,
    dataset: Stage1Dataset,
    flame: FlameModel,
    *,
    checkpoint: str | Path | None,
    run_dir: str | Path | None = None,
    write_run: bool = True,
) -> TrainResult:
    """Train stage 2 from a stage-1 checkpoint, or resume it from a stage-2 checkpoint.

    Args:
        cfg: the resolved run config (``cfg.stage2`` holds the stage-2 settings).
        dataset: the scans of the stage-1 run, in the same order, with training views.
        flame: the FLAME-format model (FLAME frame).
        checkpoint: a stage-1 checkpoint (start) or a stage-2 checkpoint (resume).
        run_dir: where to write (default: a new run folder, or the resumed one).
        write_run: False skips the run folder, CSV and checkpoints (benchmarks).

    Returns:
        A :class:`~headprep.train.loop.TrainResult` (``stage`` 2; ``model`` the
        :class:`GANHeadFull`).
    """
    cfg = cfg.resolved()  # model.texture.global_orient from stage2.objective when unset
    s2, tc = cfg.stage2, cfg.train
    if checkpoint is None:
        raise _start_error(
            "stage 2 needs the stage-1 model", "pass --resume runs/<stage-1 run>/checkpoints/last.pt"
        )
    if len(dataset) == 0:
        raise StageError("E714", "no scans to train on", "check the manifest and run 'headprep sample'")
    if not dataset.scan(0).has_views:  # the others are checked by the precompute (E716)
        raise _start_error(
            f"scan {dataset.scan_ids[0]!r} has no training views",
            "stage 2 needs the sample stage's views (or data.n_views > 0 for synthetic data)",
        )
    info = ddp.init_distributed(tc.device, tc.ddp_timeout_min)
    log.info("stage-2 objective %r: %s", s2.objective, s2.switches(cfg.model.texture.global_orient))
    state = load_checkpoint(checkpoint, info.device)
    stage = checkpoint_stage(state)
    if state["scan_ids"] != dataset.scan_ids:
        raise _start_error(
            f"checkpoint {checkpoint} was trained on other scans ({len(state['scan_ids'])} rows) "
            f"than this run's {len(dataset)}",
            "use the stage-1 run's data settings (its config.toml)",
        )
    torch.manual_seed(tc.seed)
    model = GANHeadFull(cfg.model, flame, len(dataset), tc, s2).to(info.device)
    key = dataset.key()
    start = 0
    init_info = {}
    resumed_dir = Path(checkpoint).parent.parent
    if stage == 1:
        if state["dataset_key"] != key:
            log.debug("stage-1 dataset key differs (views added, skin targets dropped, or data changed)")
        restore(state, model.coarse, rng=False)
        with torch.no_grad():
            for i in range(len(dataset)):
                model.train_betas[i] = torch.tensor(dataset.scan(i).flame["betas"], dtype=torch.float32)
        init_info = {"stage1_checkpoint": str(Path(checkpoint).resolve())}
    model.freeze_coarse()
    model.coarse.deformer.cfg = model.coarse.deformer.cfg.model_copy(update={"max_steps": s2.broyden_steps})
    opt = make_optimizer(s2, model.fine_parameters())
    if stage == 2:
        start = restore(state, model, opt, dataset_key=key)
        init_file = resumed_dir / "init.json"
        init_info = read_json(init_file) if init_file.is_file() else {}
    model_hash = coarse_state_hash(model.coarse)
    out_dir = None
    if write_run and info.is_main:
        out_dir = choose_run_dir(run_dir, resumed_dir if stage == 2 else None, cfg.runs_dir)
    init_path = Path(init_info.get("stage1_checkpoint", checkpoint))
    pre_dir = Path(init_info["precompute_dir"]) if "precompute_dir" in init_info else None
    if pre_dir is None or cfg.stage2.precompute_dir:
        pre_dir = _precompute_dir(cfg, init_path, out_dir)
    init_info |= {"coarse_hash": model_hash, "precompute_dir": str(pre_dir)}
    # precompute: each rank its share, then everyone reads the cache lazily (the barrier
    # waits up to train.ddp_timeout_min for the slowest rank)
    t0 = time.perf_counter()
    for i in range(info.rank, len(dataset), info.world_size):
        cached_correspondences(model.coarse, i, dataset.scan(i), s2.precompute, pre_dir, model_hash)
    ddp.barrier(info)
    log.info("precompute: %d scans in %.1fs (%s)", len(dataset), time.perf_counter() - t0, pre_dir)
    loaders = [
        partial(_load_corr, dataset, i, s2.precompute, pre_dir, model_hash) for i in range(len(dataset))
    ]
    data2 = Stage2Dataset(dataset, loaders, s2.surface_points, s2.pixels_per_view)
    if out_dir is not None:
        write_json(out_dir / "init.json", init_info)
    model.train()
    trainee = Trainee(
        stage=2,
        model=model,
        optimizer=opt,
        dataset=data2,
        loss_dict=lambda net, batch, epoch: net(batch),
        section="stage2",
        after_step=lambda: model.fine_trained.fill_(True),
    )
    record = RunRecord(cfg.model_dump(mode="json"), key, dataset.scan_ids)
    return run_loop(s2, trainee, tc, info=info, start=start, record=record, out_dir=out_dir)


def _load_corr(dataset: Stage1Dataset, i: int, cfg, pre_dir: Path, model_hash: str):
    """Read scan i's correspondences from the cache (they were computed before training)."""
    corr = cached_correspondences(None, i, dataset.scan(i), cfg, pre_dir, model_hash, compute=False)
    if corr is None:
        raise StageError(
            "E716",
            f"precomputed correspondences of scan {dataset.scan_ids[i]!r} vanished from {pre_dir}",
            "do not delete the precompute folder during training; restart the run",
        )
    return corr
