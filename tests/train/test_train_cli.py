"""``python -m headprep.train``: config file + overrides -> a run folder."""

from pathlib import Path

import headprep.flame.source as source
from headprep.train.__main__ import main

PIPELINES = Path(__file__).resolve().parents[2] / "pipelines"


def test_module_entry_point_trains_a_tiny_run(rflame, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(source, "get_flame", lambda cfg: rflame)  # the small model instead of the stand-in
    args = [
        "--config",
        str(PIPELINES / "train_tiny.toml"),
        "--set",
        "train.max_steps=3",
        "--set",
        f"runs_dir={tmp_path}",
        "--set",
        "data.n_scans=1",
        "--set",
        "data.n_near=300",
        "--set",
        "data.n_uniform=200",
        "--set",
        "train.log_every=1",
        "--set",
        "train.progress=false",
    ]
    assert main(args) == 0
    (run,) = tmp_path.iterdir()
    assert sorted(p.name for p in run.iterdir()) == [
        "checkpoints",
        "config.toml",
        "dataset.json",
        "metrics.csv",
    ]
    assert len((run / "metrics.csv").read_text().splitlines()) == 4  # header + 3 steps
    assert "stage 1 done: 3 steps" in capsys.readouterr().out
    # a bad key is a coded error and exit code 1
    assert main(["--set", "train.nope=1"]) == 1
    assert "E401" in capsys.readouterr().err
