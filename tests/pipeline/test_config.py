import pytest

from headprep.errors import ConfigError
from headprep.pipeline.config import PipelineConfig, load_config, parse_override


def test_presets_load():
    for name in ("demo", "faceverse"):
        cfg = load_config(f"pipelines/{name}.toml")
        assert isinstance(cfg, PipelineConfig)


def test_unknown_key_lists_valid_keys(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[render]\nimage_sise = 3\n")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert e.value.code == "E401"
    assert "render.image_sise" in e.value.message
    assert "render.image_size" in e.value.hint


def test_set_override_json_and_string_fallback():
    assert parse_override("run.seed=3") == (["run", "seed"], 3)
    assert parse_override("flame.dir=/x/y") == (["flame", "dir"], "/x/y")
    cfg = load_config(None, ["run.seed=7", "flame.source=files"])
    assert cfg.run.seed == 7 and cfg.flame.source == "files"


def test_bad_value_is_coded():
    with pytest.raises(ConfigError) as e:
        load_config(None, ["run.seed=notanint"])
    assert e.value.code == "E402"


def test_non_semantic_fields_left_out_of_semantic_dict():
    a = load_config(None, ["run.workers=1"]).semantic_dict()
    b = load_config(None, ["run.workers=8"]).semantic_dict()
    assert a == b
    assert load_config(None, ["run.seed=1"]).semantic_dict() != a


def test_the_coordinator_imports_no_heavy_libraries():
    """A run's main process only loads configs, manifests and hands out tasks: importing what it
    needs pulls in neither torch nor igl, dlib or trimesh (each worker pays those itself)."""
    import subprocess
    import sys

    code = (
        "import sys, headprep.cli, headprep.pipeline.config, headprep.pipeline.runner\n"
        "import headprep.pipeline.executors\n"
        "import headprep.report.text, headprep.pipeline.preflight\n"
        "print(sorted(m for m in ('torch', 'igl', 'dlib', 'trimesh', 'pyrender') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout
