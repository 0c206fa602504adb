"""Training TOML presets, overrides, error codes and the run folder's config.toml."""

import tomllib
from pathlib import Path

import pytest

from headprep.errors import ConfigError
from headprep.model.config import ModelConfig
from headprep.train.run_config import Stage1RunConfig, dump_toml, load_train_config
from headprep.train.stage1_config import TrainConfig

PIPELINES = Path(__file__).resolve().parents[2] / "pipelines"


def test_presets_load_to_the_python_presets():
    assert load_train_config(PIPELINES / "train_tiny.toml") == Stage1RunConfig.tiny()
    ref = load_train_config(PIPELINES / "train_reference.toml")
    assert ref.model == ModelConfig() and ref.flame.source == "files"
    assert ref.train == TrainConfig(num_workers=4)
    assert (ref.train.batch_size, ref.train.points_near, ref.train.points_uniform) == (32, 2000, 250)
    assert ref.model.deformer.max_steps == 50 and ref.train.grad_clip == 0.1 and ref.train.lr == 1e-3


def test_small_preset_sits_between_tiny_and_reference():
    tiny, small = Stage1RunConfig.tiny(), load_train_config(PIPELINES / "train_small.toml")
    ref = load_train_config(PIPELINES / "train_reference.toml")
    assert small.name == "small" and small.data.source == "cache"
    for get in (lambda c: c.model.geometry.width, lambda c: c.model.dim_shape, lambda c: c.train.points_near):
        assert get(tiny) < get(small) < get(ref)


def test_overrides_and_errors():
    cfg = load_train_config(
        PIPELINES / "train_tiny.toml",
        ["train.lr=5e-4", "model.deformer.max_steps=7", "train.flame_targets=precomputed_first_epoch"],
    )
    assert cfg.train.lr == 5e-4 and cfg.model.deformer.max_steps == 7
    assert cfg.train.flame_targets == "precomputed_first_epoch"
    with pytest.raises(ConfigError, match="E401"):
        load_train_config(None, ["train.learning_rate=1"])
    with pytest.raises(ConfigError, match="E402"):
        load_train_config(None, ["train.precision=fp8"])
    with pytest.raises(ConfigError, match="E402"):
        load_train_config(PIPELINES / "missing.toml")


def test_dump_toml_round_trips():
    for cfg in (Stage1RunConfig.tiny(), load_train_config(PIPELINES / "train_reference.toml")):
        text = dump_toml(cfg.model_dump(mode="json"))
        assert Stage1RunConfig.model_validate(tomllib.loads(text)) == cfg
