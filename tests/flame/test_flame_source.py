"""get_flame / flame_files_hash: config -> FLAME model, memoised, with content-based hashes."""

import importlib.util
import re
import shutil

import pytest

from headprep.errors import FlameFileError
from headprep.flame import source
from headprep.flame.config import FlameConfig
from headprep.flame.source import flame_cache_dir, flame_files_hash, get_flame

STANDIN_MISSING = importlib.util.find_spec("headprep.flame.standin") is None


@pytest.fixture(autouse=True)
def no_disk_cache(monkeypatch):
    monkeypatch.setenv("HEADPREP_FLAME_CACHE_DIR", "off")
    monkeypatch.delenv("HEADPREP_FLAME_DIR", raising=False)


def test_files_source_loads_and_memoises(tmp_path, write_small_flame):
    write_small_flame(tmp_path)
    cfg = FlameConfig(source="files", dir=str(tmp_path))
    a = get_flame(cfg)
    assert a.n_vertices == 60 and sorted(a.masks) == ["face", "scalp"]
    assert get_flame(cfg) is a


def test_env_dir_is_used_when_config_has_none(tmp_path, write_small_flame, monkeypatch):
    write_small_flame(tmp_path)
    monkeypatch.setenv("HEADPREP_FLAME_DIR", str(tmp_path))
    assert get_flame(FlameConfig(source="files")).n_vertices == 60


def test_files_source_without_dir_is_e501():
    with pytest.raises(FlameFileError) as err:
        get_flame(FlameConfig(source="files"))
    assert err.value.code == "E501" and "HEADPREP_FLAME_DIR" in err.value.hint
    with pytest.raises(FlameFileError):
        flame_files_hash(FlameConfig(source="files"))


def test_files_hash_follows_content_not_location(tmp_path, write_small_flame):
    write_small_flame(tmp_path / "a")
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    ha = flame_files_hash(FlameConfig(source="files", dir=str(tmp_path / "a")))
    assert re.fullmatch(r"[0-9a-f]{64}", ha)
    assert flame_files_hash(FlameConfig(source="files", dir=str(tmp_path / "b"))) == ha
    write_small_flame(tmp_path / "b", seed=2)  # other arrays in every file
    hb = flame_files_hash(FlameConfig(source="files", dir=str(tmp_path / "b")))
    assert hb != ha
    (tmp_path / "b" / "FLAME_masks.pkl").unlink()
    assert flame_files_hash(FlameConfig(source="files", dir=str(tmp_path / "b"))) not in (ha, hb)
    (tmp_path / "b" / "generic_model.pkl").unlink()
    with pytest.raises(FlameFileError) as err:
        flame_files_hash(FlameConfig(source="files", dir=str(tmp_path / "b")))
    assert err.value.code == "E501"


def test_get_flame_sees_a_replaced_file(tmp_path, write_small_flame):
    write_small_flame(tmp_path, seed=1)
    cfg = FlameConfig(source="files", dir=str(tmp_path))
    a = get_flame(cfg)
    write_small_flame(tmp_path, seed=3, masks=lambda k: {"face": k["face"][:5]})
    b = get_flame(cfg)
    assert b is not a and b.content_hash() != a.content_hash() and b.masks["face"].size == 5


def test_cache_dir_setting(monkeypatch, tmp_path):
    monkeypatch.setenv("HEADPREP_FLAME_CACHE_DIR", str(tmp_path))
    assert flame_cache_dir() == tmp_path
    monkeypatch.setenv("HEADPREP_FLAME_CACHE_DIR", "off")
    assert flame_cache_dir() is None
    monkeypatch.delenv("HEADPREP_FLAME_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert flame_cache_dir() == tmp_path / "xdg" / "headprep" / "flame"


@pytest.mark.skipif(
    STANDIN_MISSING, reason="headprep/flame/standin.py (the stand-in helper's module) does not exist yet"
)
def test_standin_source_is_memoised_and_hashed():
    cfg = FlameConfig(source="standin", standin_seed=0)
    m = get_flame(cfg)
    assert get_flame(cfg) is m
    assert flame_files_hash(cfg) == f"standin-0-{m.content_hash()}"
    other = FlameConfig(source="standin", standin_seed=1)
    assert flame_files_hash(other) != flame_files_hash(cfg)
    assert source._STANDIN_MEMO[0] is m


def test_absolute_model_file_with_other_files_in_dir(tmp_path, write_small_flame):
    write_small_flame(tmp_path / "d")
    (tmp_path / "models").mkdir()
    (tmp_path / "d" / "generic_model.pkl").rename(tmp_path / "models" / "flame2023.pkl")
    cfg = FlameConfig(
        source="files", dir=str(tmp_path / "d"), model_file=str(tmp_path / "models" / "flame2023.pkl")
    )
    model = get_flame(cfg)
    assert model.name.startswith("FLAME flame2023.pkl") and sorted(model.masks) == ["face", "scalp"]


def test_flame_info_and_the_standin_notice(tmp_path, write_small_flame):
    assert source.flame_info(FlameConfig(standin_seed=3)) == {"source": "standin", "name": "standin-seed3"}
    write_small_flame(tmp_path)
    cfg = FlameConfig(source="files", dir=str(tmp_path))
    info = source.flame_info(cfg)
    assert info["source"] == "files" and info["name"] == get_flame(cfg).name
    with pytest.raises(FlameFileError) as e:
        source.flame_info(FlameConfig(source="files", dir=str(tmp_path / "none")))
    assert e.value.code == "E501"
    text = source.standin_notice(FlameConfig(model_file="flame2023.pkl", masks_file=""))
    assert "\n" not in text and "'standin-seed0'" in text and "flame2023.pkl" in text
    assert "flame_static_embedding_68.pkl" in text and "FLAME_masks.pkl" not in text
    assert 'flame.source = "files"' in text and "HEADPREP_FLAME_DIR" in text
