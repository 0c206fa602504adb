import os
import signal
import subprocess
import sys
import textwrap

import pytest

from headprep.cache import Cache, stage_key


def test_key_ignores_dict_order():
    a = stage_key("render", 1, {"a": 1, "b": {"x": 1, "y": 2}}, {"scan": "s", "upstream": {}})
    b = stage_key("render", 1, {"b": {"y": 2, "x": 1}, "a": 1}, {"upstream": {}, "scan": "s"})
    assert a == b


@pytest.mark.parametrize("change", ["stage", "version", "config", "upstream", "scan"])
def test_key_changes_with_every_input(change):
    base = dict(stage="render", version=1, config={"a": 1}, inputs={"scan": "s", "upstream": {"x": "k"}})
    ref = stage_key(**base)
    mod = {k: (dict(v) if isinstance(v, dict) else v) for k, v in base.items()}
    if change == "stage":
        mod["stage"] = "landmarks"
    elif change == "version":
        mod["version"] = 2
    elif change == "config":
        mod["config"] = {"a": 2}
    elif change == "upstream":
        mod["inputs"] = {"scan": "s", "upstream": {"x": "k2"}}
    else:
        mod["inputs"] = {"scan": "t", "upstream": {"x": "k"}}
    assert stage_key(**mod) != ref


def test_write_then_lookup(tmp_cache):
    c = Cache(tmp_cache)
    key = "ab" * 32
    assert c.lookup("render", "s1", key) is None
    e = c.write("render", "s1", key, lambda d: (d / "artifact.npz").write_bytes(b"x"), {})
    assert c.lookup("render", "s1", key) == e
    assert (e.path / "artifact.npz").read_bytes() == b"x"
    assert c.lookup("render", "s1", "cd" * 32) is None


def test_failed_fill_leaves_nothing(tmp_cache):
    c = Cache(tmp_cache)
    key = "ef" * 32

    def fill(d):
        (d / "part.npz").write_bytes(b"half")
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        c.write("render", "s1", key, fill, {})
    assert c.lookup("render", "s1", key) is None
    assert list(c.scan_dir("render", "s1").iterdir()) == []


@pytest.mark.parametrize("point", ["after_partial_file", "after_meta"])
def test_sigkill_mid_write_leaves_no_valid_artifact(tmp_cache, point):
    """A process killed while writing leaves no artifact a later run takes as valid."""
    key = "12" * 32
    script = textwrap.dedent(f"""
        import os, signal
        from pathlib import Path
        import headprep.cache as hc
        from headprep.cache import Cache
        point = {point!r}
        if point == "after_meta":
            real = hc.write_json
            def killing_write_json(path, obj):
                real(path, obj)
                os.kill(os.getpid(), signal.SIGKILL)
            hc.write_json = killing_write_json
        def fill(d):
            (d / "artifact.npz").write_bytes(b"half")
            if point == "after_partial_file":
                os.kill(os.getpid(), signal.SIGKILL)
        Cache({str(tmp_cache)!r}).write("render", "s1", {key!r}, fill, {{}})
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True)
    assert proc.returncode == -signal.SIGKILL
    c = Cache(tmp_cache)
    assert c.lookup("render", "s1", key) is None  # leftovers are .tmp-* folders only
    assert all(p.name.startswith(".tmp-") for p in c.scan_dir("render", "s1").iterdir())
    e = c.write("render", "s1", key, lambda d: (d / "artifact.npz").write_bytes(b"full"), {})
    assert (c.lookup("render", "s1", key).path / "artifact.npz").read_bytes() == b"full"
    assert e.path.name == key[:16]
    assert os.path.isdir(e.path)


def test_invalid_leftover_under_key_is_replaced(tmp_cache):
    c = Cache(tmp_cache)
    key = "34" * 32
    d = c.entry_dir("render", "s1", key)
    d.mkdir(parents=True)
    (d / "meta.json").write_text("{not json")
    assert c.lookup("render", "s1", key) is None
    c.write("render", "s1", key, lambda p: (p / "a").write_text("ok"), {})
    assert (c.lookup("render", "s1", key).path / "a").read_text() == "ok"
