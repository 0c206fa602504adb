"""Issue 7, bad input: animate parameter vectors of the wrong length / not finite, and generate
with a checkpoint whose weights come from another config, both through the CLI.

The checkpoints are untrained tiny GANHead models on the FLAME stand-in, written with
``save_checkpoint`` exactly as stage 1 / stage 2 write them (no training: every error
here is raised before a network is evaluated). A "foreign" checkpoint keeps a model's
weights but stores another config (edited sizes, or the reference preset), which is what
``load_model`` sees when a run folder's weights and config come from different runs.
"""

from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from headprep.artifacts import save_npz
from headprep.cli import app
from headprep.errors import StageError
from headprep.flame.source import get_flame
from headprep.infer.animate import check_frame, load_sequence
from headprep.infer.avatars import load_model
from headprep.model.ganhead_full import GANHeadFull
from headprep.train.checkpoint import save_checkpoint
from headprep.train.run_config import load_train_config

PIPELINES = Path(__file__).resolve().parents[2] / "pipelines"
SCANS = ["scan_a", "scan_b"]


def _write(path: Path, model_cfg, weights_cfg, stage: int) -> Path:
    """A checkpoint whose run config is ``model_cfg`` and whose weights are a model of ``weights_cfg``."""
    torch.manual_seed(0)
    flame = get_flame(weights_cfg.flame)
    full = GANHeadFull(weights_cfg.model, flame, len(SCANS), weights_cfg.train)
    module = full if stage == 2 else full.coarse
    run_cfg = model_cfg.model_dump(mode="json")
    run_cfg["train"]["stage"] = stage
    opt = torch.optim.Adam(module.parameters())
    return save_checkpoint(
        path, model=module, optimizer=opt, step=0, run_config=run_cfg, dataset_key="k", scan_ids=SCANS
    )


@pytest.fixture(scope="module")
def tiny_cfg():
    return load_train_config(PIPELINES / "train_tiny.toml", [])


@pytest.fixture(scope="module")
def ckpt(tiny_cfg, tmp_path_factory) -> Path:
    return _write(tmp_path_factory.mktemp("ck") / "tiny.pt", tiny_cfg, tiny_cfg, stage=1)


def _run(*args: str):
    res = CliRunner().invoke(app, list(args))
    return res.exit_code, " ".join(res.output.split())  # rich wraps long lines


@pytest.mark.parametrize(
    ("option", "value", "says"),
    [
        ("--expression", "50:1.0", "component 50 outside 0..49"),
        ("--expression", "3", "is not index:value"),
        ("--jaw", "1,2", "expected 3 comma-separated values"),
        ("--neck", "0.1", "expected 3 comma-separated values"),
        ("--jaw", "a,b,c", "not numbers"),
        ("--jaw", "nan", "jaw_pose is not finite at component(s) [0]"),
    ],
)
def test_animate_rejects_malformed_options(ckpt, tmp_path, option, value, says):
    code, out = _run("animate", "-k", str(ckpt), "--scan", SCANS[0], option, value, "--out", str(tmp_path))
    assert code == 1 and "[E718]" in out and says in out, out
    assert not list(tmp_path.glob("frame_*"))


@pytest.mark.parametrize(
    ("arrays", "says"),
    [
        ({"expression": np.zeros(3)}, "expression has shape (3,), expected (50,)"),
        ({"jaw_pose": np.zeros((4, 2))}, "jaw_pose has shape (2,), expected (3,)"),
        ({"jaw_pose": np.array([0.1, np.nan, 0.0])}, "jaw_pose is not finite at component(s) [1]"),
        ({"expression": np.full((2, 50), np.inf)}, "frame 0: expression is not finite"),
        ({"betas": np.zeros(100)}, "holds none of"),
    ],
)
def test_animate_rejects_malformed_sequences(ckpt, tmp_path, arrays, says):
    seq = tmp_path / "seq.npz"
    save_npz(seq, arrays)
    with pytest.raises(StageError, match="E718") as err:
        load_sequence(seq)
    assert says in str(err.value)
    code, out = _run(
        "animate", "-k", str(ckpt), "--scan", SCANS[0], "--sequence", str(seq), "--out", str(tmp_path)
    )
    assert code == 1 and "[E718]" in out and says in out, out


def test_json_sequence_with_short_expression(tmp_path):
    seq = tmp_path / "seq.json"
    seq.write_text('{"frames": [{"jaw_pose": [0.2, 0, 0]}, {"expression": [1.0, 2.0, 3.0]}]}')
    with pytest.raises(StageError, match=r"E718.*frame 1: expression has shape \(3,\), expected \(50,\)"):
        load_sequence(seq)


def test_check_frame_accepts_well_formed_values():
    check_frame({"expression": np.zeros(50), "jaw_pose": np.array([0.2, 0, 0]), "betas": np.zeros(7)})


def test_generate_names_the_differing_config_keys(tiny_cfg, ckpt, tmp_path):
    edited = tiny_cfg.model_copy(
        update={
            "model": tiny_cfg.model.model_copy(
                update={
                    "dim_shape": 24,
                    "geometry": tiny_cfg.model.geometry.model_copy(update={"width": 48}),
                }
            )
        }
    )
    bad = _write(tmp_path / "edited.pt", edited, tiny_cfg, stage=1)
    code, out = _run("generate", "-k", str(bad), "--n", "1", "--out", str(tmp_path / "g"))
    assert code == 1 and "[E718]" in out, out
    assert "model.dim_shape: weights 16, config 24" in out
    assert "model.geometry.width: weights 64, config 48" in out
    assert "model.skinning" not in out and "model.generator" not in out  # only what differs
    assert not (tmp_path / "g").exists()
    load_model(ckpt, device="cpu")  # the matching checkpoint loads


def test_generate_reference_config_on_tiny_weights(tiny_cfg, tmp_path):
    ref = load_train_config(PIPELINES / "train_reference.toml", ["flame.source=standin"])  # FLAME: as tiny
    bad = _write(tmp_path / "ref.pt", ref, tiny_cfg, stage=2)
    with pytest.raises(StageError, match="E718") as err:
        load_model(bad, device="cpu")
    msg = str(err.value)
    for key in ("model.dim_shape", "model.dim_detail", "model.geometry.width", "model.generator.channels"):
        want = f"{key}: weights {_get(tiny_cfg, key)}, config {_get(ref, key)}"
        assert want.replace("[", "(").replace("]", ")") in msg, msg


def _get(cfg, dotted: str):
    v = cfg
    for part in dotted.split("."):
        v = getattr(v, part)
    return tuple(v) if isinstance(v, list | tuple) else v
