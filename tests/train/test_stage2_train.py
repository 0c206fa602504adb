"""Stage-2 training: the losses fall, only the stage-2 parts change, resume is exact, and
``headprep train --set train.stage=2 --resume <stage-1 checkpoint>`` runs."""

import csv
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

import headprep.flame.source as source
from headprep.cli import app
from headprep.errors import StageError
from headprep.model.ganhead_full import GANHeadFull
from headprep.train.checkpoint import load_checkpoint
from headprep.train.data_sources import build_dataset
from headprep.train.run_config import load_train_config
from headprep.train.runlog import metric_fields
from headprep.train.stage2 import train_stage2

PIPELINES = Path(__file__).resolve().parents[2] / "pipelines"
DROP = 0.5  # every image / surface term ends below half its first logged value


def _rows(run_dir):
    with (run_dir / "metrics.csv").open() as fh:
        return list(csv.DictReader(fh))


def test_losses_fall_and_only_stage2_parts_train(trained):
    rows = _rows(trained.run2)
    assert list(rows[0]) == list(metric_fields(GANHeadFull.LOSS_KEYS))
    first, last = rows[0], rows[-1]
    for term in ("loss", "rgb_2d", "normal_2d", "color_3d", "normal_3d"):
        assert float(last[term]) < DROP * float(first[term]), (term, first[term], last[term])
    assert float(last["cos_3d"]) > 0.9 and float(last["frac_root"]) > 0.95
    print({k: (first[k], last[k]) for k in ("loss", "rgb_2d", "normal_2d", "color_3d", "normal_3d")})
    s1 = load_checkpoint(trained.ckpt1)["model"]
    s2 = load_checkpoint(trained.ckpt2)["model"]
    for k, v in s1.items():  # the frozen stage-1 model is bit-identical
        assert torch.equal(s2[f"coarse.{k}"], v), k
    assert bool(s2["fine_trained"]) and s2["z_detail.weight"].abs().sum() > 0
    betas = torch.stack([torch.as_tensor(trained.data2.scan(i).flame["betas"]) for i in range(2)]).float()
    assert torch.equal(s2["train_betas"], betas)
    assert (trained.run2 / "init.json").is_file() and (trained.run2 / "config.toml").is_file()


def _cfg(trained, runs, steps):
    return load_train_config(
        PIPELINES / "train_tiny.toml",
        [
            *trained.overrides,
            f"runs_dir={runs}",
            "train.stage=2",
            f"stage2.max_steps={steps}",
            "stage2.log_every=1",
            "stage2.batch_size=1",
            "stage2.pixels_per_view=64",
            "stage2.surface_points=64",
            f"stage2.precompute_dir={trained.run1 / 'precompute'}",
        ],
    )


def test_stage2_resume_is_exact(trained, tmp_path):
    n = 4
    straight = train_stage2(
        _cfg(trained, tmp_path / "a", n), trained.data2, trained.flame, checkpoint=trained.ckpt1
    )
    half = train_stage2(
        _cfg(trained, tmp_path / "b", n // 2), trained.data2, trained.flame, checkpoint=trained.ckpt1
    )
    torch.manual_seed(999)
    resumed = train_stage2(
        _cfg(trained, tmp_path / "b", n), trained.data2, trained.flame, checkpoint=half.last_checkpoint
    )
    assert resumed.step == straight.step == n and resumed.run_dir == half.run_dir
    a, b = straight.model.state_dict(), resumed.model.state_dict()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    strip = lambda rows: [{k: v for k, v in r.items() if k not in ("time", "steps_per_s")} for r in rows]  # noqa: E731
    assert strip(_rows(straight.run_dir)) == strip(_rows(resumed.run_dir))


def test_stage2_refuses_bad_starts(trained, tmp_path):
    cfg = _cfg(trained, tmp_path, 1)
    with pytest.raises(StageError, match="E717"):
        train_stage2(cfg, trained.data2, trained.flame, checkpoint=None)
    fewer = load_train_config(
        PIPELINES / "train_tiny.toml", [*trained.overrides, "train.stage=2", "data.n_scans=1"]
    )
    with pytest.raises(StageError, match="E717"):  # the checkpoint's code rows are other scans
        train_stage2(cfg, build_dataset(fewer, trained.flame), trained.flame, checkpoint=trained.ckpt1)


def test_cli_runs_stage2_from_a_stage1_checkpoint(trained, tmp_path, monkeypatch):
    monkeypatch.setattr(source, "get_flame", lambda cfg: trained.flame)
    args = ["train", "--config", str(PIPELINES / "train_tiny.toml")]
    for o in [*trained.overrides, f"runs_dir={tmp_path}", "train.stage=2", "stage2.max_steps=3"]:
        args += ["--set", o]
    res = CliRunner().invoke(app, [*args, "--resume", str(trained.ckpt1)])
    assert res.exit_code == 0, res.output
    assert "stage 2 done: 3 steps" in res.output
    (run,) = tmp_path.iterdir()
    assert {"checkpoints", "config.toml", "dataset.json", "init.json", "metrics.csv"} <= {
        p.name for p in run.iterdir()
    }
    # the precompute cache of the stage-1 run was reused (two scans, one entry each)
    assert len(list((trained.run1 / "precompute").glob("*/*/meta.json"))) == 2
    res = CliRunner().invoke(app, args)  # no --resume: a coded error
    assert res.exit_code == 1 and "[E717]" in res.output
