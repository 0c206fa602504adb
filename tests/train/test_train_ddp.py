"""torchrun-style data parallelism on CPU: 2 gloo processes stay in sync.

Each process gets a different scan each step (the sampler's rank slice), DDP averages the
gradients, and after a few steps every parameter is bitwise equal across the replicas and
differs from the initialisation.
"""

import os
import socket

import pytest
import torch
import torch.multiprocessing as mp

from headprep.flame.toy import random_flame_model
from headprep.model.ganhead import GANHead
from headprep.train.dataset import Stage1Dataset, StepSampler
from headprep.train.run_config import Stage1RunConfig
from headprep.train.synthetic import synthetic_scans

WORLD = 2
STEPS = 3


def _cfg(runs_dir: str) -> Stage1RunConfig:
    cfg = Stage1RunConfig.tiny()
    tc = cfg.train.model_copy(
        update={
            "max_steps": STEPS,
            "batch_size": 1,
            "points_near": 48,
            "points_uniform": 16,
            "progress": False,
            "log_every": 1,
            "device": "cpu",
        }
    )
    return cfg.model_copy(update={"train": tc, "runs_dir": runs_dir})


def _data():
    flame = random_flame_model(3)
    scans = synthetic_scans(flame, 2, seed=2, n_near=300, n_uniform=200, with_nn=False)
    return flame, Stage1Dataset.from_scans(scans, 48, 16)


def _worker(rank: int, port: int, out_dir: str) -> None:
    os.environ.update(
        {
            "MASTER_ADDR": "127.0.0.1",
            "MASTER_PORT": str(port),
            "RANK": str(rank),
            "WORLD_SIZE": str(WORLD),
            "LOCAL_RANK": str(rank),
        }
    )
    torch.set_num_threads(1)
    from headprep.train import ddp
    from headprep.train.stage1 import train_stage1

    flame, ds = _data()
    res = train_stage1(_cfg(out_dir), ds, flame)
    flat = torch.cat([p.detach().reshape(-1) for p in res.model.parameters()])
    torch.save(
        {"params": flat, "metrics": res.metrics, "run_dir": str(res.run_dir)}, f"{out_dir}/rank{rank}.pt"
    )
    ddp.shutdown(ddp.init_distributed("cpu"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_sampler_gives_ranks_disjoint_scans():
    a = StepSampler(2, 1, 10, 42, 0, 10, rank=0, world_size=2)
    b = StepSampler(2, 1, 10, 42, 0, 10, rank=1, world_size=2)
    for step in range(10):
        assert a.batch(step)[0][1] != b.batch(step)[0][1]  # different point-draw seeds
    # every scan is visited passes_per_epoch times per epoch across the ranks
    visits = [a.batch(s)[0][0] for s in range(10)] + [b.batch(s)[0][0] for s in range(10)]
    assert sorted(visits) == [0] * 10 + [1] * 10


@pytest.mark.slow
def test_ddp_two_cpu_processes_stay_in_sync(tmp_path):
    mp.spawn(_worker, args=(_free_port(), str(tmp_path)), nprocs=WORLD, join=True)
    r0, r1 = (torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in range(WORLD))
    assert torch.equal(r0["params"], r1["params"])
    flame, ds = _data()
    cfg = _cfg(str(tmp_path))
    torch.manual_seed(cfg.train.seed)
    init = torch.cat(
        [p.detach().reshape(-1) for p in GANHead(cfg.model, flame, len(ds), cfg.train).parameters()]
    )
    assert not torch.equal(init, r0["params"])
    assert r0["metrics"]["step"] == STEPS
    # only rank 0 wrote a run folder
    assert r0["run_dir"] != "None" and r1["run_dir"] == "None"
