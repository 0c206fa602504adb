"""Checkpoints resume exactly: N steps straight == N/2, checkpoint, fresh process state, N/2."""

import pytest
import torch

from headprep.errors import StageError
from headprep.train.checkpoint import load_checkpoint
from headprep.train.dataset import Stage1Dataset
from headprep.train.run_config import Stage1RunConfig, load_train_config
from headprep.train.stage1 import train_stage1
from headprep.train.synthetic import synthetic_scans

N_STEPS = 6


def _cfg(runs_dir, max_steps):
    cfg = Stage1RunConfig.tiny()
    tc = cfg.train.model_copy(
        update={
            "max_steps": max_steps,
            "batch_size": 1,
            "points_near": 48,
            "points_uniform": 16,
            "passes_per_epoch": 1,
            "log_every": 1,
            "checkpoint_every": 100,
            "progress": False,
            "flame_targets": "precomputed_first_epoch",
        }
    )
    return cfg.model_copy(update={"train": tc, "runs_dir": str(runs_dir)})


def _strip(csv_text):
    rows = [r.split(",") for r in csv_text.splitlines()]
    keep = [i for i, h in enumerate(rows[0]) if h not in ("time", "steps_per_s")]
    return [[r[i] for i in keep] for r in rows]


def test_resume_is_exact(rflame, tmp_path):
    scans = synthetic_scans(rflame, 2, seed=1, n_near=500, n_uniform=300)
    ds = lambda: Stage1Dataset.from_scans(scans, 48, 16, with_nn=True)  # noqa: E731
    straight = train_stage1(_cfg(tmp_path / "a", N_STEPS), ds(), rflame)
    half = train_stage1(_cfg(tmp_path / "b", N_STEPS // 2), ds(), rflame)
    torch.manual_seed(12345)  # disturb the global RNG: the checkpoint must restore it
    resumed = train_stage1(_cfg(tmp_path / "b", N_STEPS), ds(), rflame, resume=half.last_checkpoint)
    assert resumed.step == straight.step == N_STEPS
    assert resumed.run_dir == half.run_dir
    a, b = straight.model.state_dict(), resumed.model.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    sa = load_checkpoint(straight.last_checkpoint)["optimizer"]["state"]
    sb = load_checkpoint(resumed.last_checkpoint)["optimizer"]["state"]
    for k in sa:
        for name in ("exp_avg", "exp_avg_sq", "step"):
            assert torch.equal(sa[k][name], sb[k][name])
    # the metrics log of the resumed run equals the straight one row for row
    assert _strip((straight.run_dir / "metrics.csv").read_text()) == _strip(
        (resumed.run_dir / "metrics.csv").read_text()
    )
    # bone losses only in the first epoch (2 steps: 2 scans, 1 pass, batch 1)
    rows = _strip((straight.run_dir / "metrics.csv").read_text())
    col = rows[0].index("bone_occ")
    assert [r[col] != "" for r in rows[1:]] == [True, True, False, False, False, False]
    # and the models did train
    init = train_stage1(_cfg(tmp_path / "c", 0), ds(), rflame, write_run=False).model.state_dict()
    assert not torch.equal(init["occupancy.mlp.layers.0.bias"], a["occupancy.mlp.layers.0.bias"])
    # the run folder's config.toml reads back to the same config
    assert load_train_config(resumed.run_dir / "config.toml") == _cfg(tmp_path / "b", N_STEPS)


def test_resume_refuses_a_mismatched_model(rflame, tmp_path):
    scans = synthetic_scans(rflame, 1, seed=1, n_near=200, n_uniform=100)
    ds = Stage1Dataset.from_scans(scans, 48, 16, with_nn=True)
    run = train_stage1(_cfg(tmp_path, 1), ds, rflame)
    cfg = _cfg(tmp_path, 2)
    wider = cfg.model_copy(update={"model": cfg.model.model_copy(update={"dim_shape": 8})})
    with pytest.raises(StageError, match="E712"):
        train_stage1(wider, ds, rflame, resume=run.last_checkpoint)
    other = synthetic_scans(rflame, 1, seed=2, n_near=200, n_uniform=100)
    with pytest.raises(StageError, match="E712"):  # another dataset
        train_stage1(
            cfg, Stage1Dataset.from_scans(other, 48, 16, with_nn=True), rflame, resume=run.last_checkpoint
        )
