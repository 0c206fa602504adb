"""The training loop on its own (no GANHead): a linear model fitted to a fixed target.

Covers what :func:`headprep.train.loop.run_loop` owns: the non-finite check (E713, the
section's hint), global-norm clipping of the optimiser's parameters, the learning-rate
schedule, the after-step hook, the metrics CSV (columns, rows every ``log_every`` steps and
at the end), checkpoints (``step_*.pt`` + ``last.pt``) and an exact resume, and the run-folder
choice. Each test runs a few dozen CPU steps of a 4 x 3 linear layer.
"""

from dataclasses import dataclass

import pytest
import torch
from torch import nn

from headprep.errors import StageError
from headprep.train import ddp
from headprep.train.checkpoint import load_checkpoint, restore
from headprep.train.loop import (
    RunRecord,
    Trainee,
    choose_run_dir,
    lr_at,
    make_optimizer,
    run_loop,
)
from headprep.train.loop_config import LoopConfig
from headprep.train.runlog import MetricsLog
from headprep.train.stage1_config import TrainConfig

N_ITEMS = 4
FIELDS = ("step", "epoch", "steps_per_s", "loss", "err", "time")
INFO = ddp.DistInfo(0, 1, 0, torch.device("cpu"), None)
RECORD = RunRecord({"name": "loop-test"}, "k" * 64, [f"s{i}" for i in range(N_ITEMS)])
RUN = TrainConfig(seed=7, progress=False)


@dataclass
class Batch:
    x: torch.Tensor

    def to(self, device) -> "Batch":
        return Batch(self.x.to(device))


class Items(torch.utils.data.Dataset):
    """Item ``(i, seed)``: a 3-vector drawn from the seed (the loop's sampler gives the keys)."""

    def __len__(self) -> int:
        return N_ITEMS

    def __getitem__(self, key):
        i, seed = key
        return torch.randn(3, generator=torch.Generator().manual_seed(seed % 2**31)) + i

    @staticmethod
    def collate(items) -> Batch:
        return Batch(torch.stack(items))


class Linear(nn.Module):
    LOSS_KEYS = ("loss", "err")

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.lin = nn.Linear(3, 4)

    def forward(self, batch: Batch) -> dict[str, torch.Tensor]:
        err = (self.lin(batch.x) - 1.0).square().mean()
        return {"loss": 100.0 * err, "err": err.detach()}


def cfg(**kw) -> LoopConfig:
    return LoopConfig(**{"lr": 1e-2, "batch_size": 2, "passes_per_epoch": 1, "max_steps": 6, **kw})


def trainee(model: nn.Module, loop: LoopConfig, **kw) -> Trainee:
    return Trainee(
        stage=1,
        model=model,
        optimizer=make_optimizer(loop, model.parameters()),
        dataset=Items(),
        loss_dict=lambda net, batch, epoch: net(batch),
        section="train",
        **kw,
    )


def run(loop: LoopConfig, t: Trainee, out_dir=None, start: int = 0):
    if out_dir is not None:
        out_dir = choose_run_dir(out_dir, None, out_dir.parent)
    return run_loop(loop, t, RUN, info=INFO, start=start, record=RECORD, out_dir=out_dir)


def rows(run_dir):
    import csv

    with (run_dir / "metrics.csv").open() as fh:
        return list(csv.DictReader(fh))


def test_steps_metrics_and_checkpoints(tmp_path):
    loop = cfg(log_every=4, checkpoint_every=4)
    res = run(loop, trainee(Linear(), loop), tmp_path)
    assert res.step == 6 and res.stage == 1 and res.run_dir == tmp_path
    got = rows(tmp_path)
    assert list(got[0]) == list(FIELDS)
    assert [int(r["step"]) for r in got] == [4, 6]  # every log_every steps and the last
    assert float(got[-1]["loss"]) == pytest.approx(res.metrics["loss"], rel=1e-5)
    assert (tmp_path / "config.toml").is_file() and (tmp_path / "dataset.json").is_file()
    ckpts = sorted(p.name for p in (tmp_path / "checkpoints").glob("step_*.pt"))
    assert ckpts == ["step_0000004.pt", "step_0000006.pt"]
    assert res.last_checkpoint.name == "step_0000006.pt"
    last = load_checkpoint(tmp_path / "checkpoints" / "last.pt")
    assert last["step"] == 6 and last["scan_ids"] == RECORD.scan_ids
    assert (tmp_path / "checkpoints" / "last.pt").samefile(res.last_checkpoint)


def test_resume_is_exact(tmp_path):
    loop = cfg(log_every=1, checkpoint_every=3)
    straight = run(loop, trainee(Linear(), loop), tmp_path / "a")
    half = run(cfg(log_every=1, checkpoint_every=3, max_steps=3), trainee(Linear(), loop), tmp_path / "b")
    model = Linear()
    t = trainee(model, loop)
    start = restore(load_checkpoint(half.last_checkpoint), model, t.optimizer, dataset_key=RECORD.dataset_key)
    resumed = run(loop, t, tmp_path / "b", start=start)
    assert start == 3 and resumed.step == 6
    for a, b in zip(straight.model.parameters(), resumed.model.parameters()):
        assert torch.equal(a, b)
    ra, rb = rows(tmp_path / "a"), rows(tmp_path / "b")
    assert [r["step"] for r in rb] == [str(s) for s in range(1, 7)]  # no row twice
    assert [r["loss"] for r in ra] == [r["loss"] for r in rb]


def test_non_finite_loss_is_E713_with_the_sections_hint():
    class Exploding(Linear):
        def forward(self, batch):
            out = super().forward(batch)
            return {**out, "loss": out["loss"] * float("nan")}

    loop = cfg()
    t = trainee(Exploding(), loop)
    t.section = "stage2"
    before = [p.detach().clone() for p in t.model.parameters()]
    with pytest.raises(StageError, match="E713") as exc:
        run(loop, t)
    assert "stage2.lr" in exc.value.hint and "step 0" in str(exc.value)
    assert all(torch.equal(a, b) for a, b in zip(before, t.model.parameters()))  # no step taken


def test_gradients_are_clipped_to_the_global_norm():
    norms = []

    class Spy(torch.optim.SGD):
        def step(self, closure=None):
            grads = [p.grad for g in self.param_groups for p in g["params"] if p.grad is not None]
            norms.append(float(torch.linalg.vector_norm(torch.stack([g.norm() for g in grads]))))
            return super().step(closure)

    for clip in (0.05, 0.0):
        norms.clear()
        loop = cfg(grad_clip=clip, max_steps=3)
        model = Linear()
        t = trainee(model, loop)
        t.optimizer = Spy(model.parameters(), lr=1e-3)
        run(loop, t)
        if clip:
            assert max(norms) == pytest.approx(clip, rel=1e-4)
        else:
            assert min(norms) > 1.0  # the 100 x MSE's gradient, unclipped


def test_lr_schedule_and_after_step_hook():
    loop = cfg(max_steps=5)
    seen, calls = [], []
    model = Linear()
    t = trainee(
        model,
        loop,
        lr_at=lambda step: lr_at(loop.lr, 0.1, step, 5),
        after_step=lambda: calls.append(t.optimizer.param_groups[0]["lr"]),
    )
    inner = t.loss_dict
    t.loss_dict = lambda net, batch, epoch: (seen.append(epoch), inner(net, batch, epoch))[1]
    run(loop, t)
    assert calls == [lr_at(loop.lr, 0.1, s, 5) for s in range(5)]
    assert calls[0] == loop.lr and calls[-1] == pytest.approx(0.1 * loop.lr)
    assert seen == [0, 0, 1, 1, 2]  # 4 items, 2 per step: an epoch every 2 steps


def test_total_steps_and_run_folder_choice(tmp_path):
    assert cfg(max_steps=None, max_epochs=3).total_steps(N_ITEMS, 1) == 6
    assert cfg(max_steps=None, max_epochs=3).total_steps(N_ITEMS, 2) == 3
    assert choose_run_dir(tmp_path / "given", None, tmp_path / "runs") == tmp_path / "given"
    old = tmp_path / "old"
    old.mkdir()
    assert choose_run_dir(None, old, tmp_path / "runs").parent == tmp_path / "runs"  # no config.toml
    (old / "config.toml").write_text("")
    assert choose_run_dir(None, old, tmp_path / "runs") == old


def test_metrics_log_keeps_an_existing_header(tmp_path):
    log = MetricsLog(tmp_path / "m.csv", ("step", "a"))
    log.write({"step": 1, "a": 1})
    again = MetricsLog(tmp_path / "m.csv", ("step", "a", "b"))
    assert again.fields == ["step", "a"]
