"""The process group's timeout is ``train.ddp_timeout_min`` (issue 17 item 3): long by default,
so that the barrier after the stage-2 precompute outlasts NCCL's 10-minute default."""

from datetime import timedelta

import torch.distributed as dist

from headprep.train import ddp
from headprep.train.run_config import load_train_config
from headprep.train.stage1_config import TrainConfig


def test_init_distributed_passes_the_timeout(monkeypatch):
    seen = {}
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("LOCAL_RANK", "0")
    monkeypatch.setattr(dist, "is_initialized", lambda: False)
    monkeypatch.setattr(dist, "init_process_group", lambda **kw: seen.update(kw))
    monkeypatch.setattr(dist, "get_rank", lambda: 0)
    monkeypatch.setattr(dist, "get_world_size", lambda: 2)
    monkeypatch.setattr(dist, "get_backend", lambda: "gloo")
    info = ddp.init_distributed("cpu", TrainConfig().ddp_timeout_min)
    assert info.world_size == 2 and seen["backend"] == "gloo"
    assert seen["timeout"] == timedelta(hours=6)
    cfg = load_train_config(None, ["train.ddp_timeout_min=720"])
    ddp.init_distributed("cpu", cfg.train.ddp_timeout_min)
    assert seen["timeout"] == timedelta(hours=12)
    seen.clear()
    ddp.init_distributed("cpu")  # None: torch's default
    assert "timeout" not in seen


def test_timeout_is_not_part_of_what_the_run_computes():
    assert "ddp_timeout_min" not in TrainConfig().semantic_dict()
