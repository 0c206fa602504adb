"""Issue 15: the cache verifies what it holds (sizes + sha256 in meta.json), moves bad entries
aside with an E202 warning and recomputes them; --force replaces; ``headprep cache verify`` /
``headprep cache prune``; a seeded property test on a real cached demo scan."""

import hashlib
import json
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from headprep.cache import Cache, check_entry, load_output
from headprep.cli import app
from headprep.errors import CacheError

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "pipeline"))
from robust_helpers import cache_files, run_args, run_cli  # noqa: E402

RUNNER = CliRunner()
KEY = "ab" * 32
OTHER = "cd" * 32
FILES = {
    "artifact.npz": bytes(range(256)) * 40,
    "output.json": b'{"a": 1}\n',
    "views/v0.png": b"\x89PNG" + b"\x01" * 300,
}


def _fill(files):
    def fill(d):
        for rel, data in files.items():
            p = d / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(data)

    return fill


def _entry(cache, key=KEY, files=FILES, sid="s1", stage="render"):
    return cache.write(stage, sid, key, _fill(files), {"warnings": ["w1"], "inputs": {}})


def _hidden(cache, prefix, stage="render", sid="s1"):
    d = cache.scan_dir(stage, sid)
    return sorted(p for p in d.iterdir() if p.name.startswith(prefix)) if d.is_dir() else []


# ---------------------------------------------------------------------------- meta.json


def test_meta_records_every_file_with_size_and_sha256(tmp_cache):
    c = Cache(tmp_cache)
    e = _entry(c)
    meta = json.loads((e.path / "meta.json").read_text())
    assert set(meta["files"]) == set(FILES)  # subfolder included, meta.json itself not
    for rel, data in FILES.items():
        assert meta["files"][rel] == {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    assert meta["key"] == KEY and meta["warnings"] == ["w1"]
    assert check_entry(e.path, "render", "s1", KEY) is None
    assert c.lookup("render", "s1", KEY) == e
    assert c.take_corrupt() == []


# ---------------------------------------------------------------------------- corruption kinds


def _flip(p: Path, offset: int = 10) -> None:
    b = bytearray(p.read_bytes())
    b[offset] ^= 0x01
    p.write_bytes(bytes(b))


def _corrupt(kind: str, d: Path, other: Path) -> None:
    meta_path = d / "meta.json"
    meta = json.loads(meta_path.read_text())
    if kind == "flip":
        _flip(d / "artifact.npz", 1000)
    elif kind == "flip_nested":
        _flip(d / "views/v0.png", 5)
    elif kind == "truncate":
        p = d / "artifact.npz"
        p.write_bytes(p.read_bytes()[:-1])
    elif kind == "swap_from_other_entry":  # same name and size, other content
        shutil.copyfile(other / "artifact.npz", d / "artifact.npz")
    elif kind == "delete_file":
        (d / "output.json").unlink()
    elif kind == "extra_file":
        (d / "views" / "stray.png").write_bytes(b"x")
    elif kind == "meta_truncated":
        meta_path.write_text(meta_path.read_text()[:40])
    elif kind == "meta_deleted":
        meta_path.unlink()
    elif kind == "meta_not_object":
        meta_path.write_text("[1, 2]\n")
    elif kind == "meta_value_changed":  # still valid JSON, same layout
        meta_path.write_text(meta_path.read_text().replace('"w1"', '"w2"'))
    elif kind == "meta_whitespace":  # same content, other bytes
        meta_path.write_text(meta_path.read_text().replace('\n  "key"', '\n   "key"'))
    elif kind == "meta_files_edited":  # someone "fixes" a size by hand: checksum of meta catches it
        meta["files"]["artifact.npz"]["size"] += 1
        meta_path.write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    elif kind == "meta_from_other_entry":  # a valid meta.json of another key
        shutil.copyfile(other / "meta.json", meta_path)
    elif kind == "old_format":  # what headprep wrote before checksums
        old = {k: v for k, v in meta.items() if k not in ("files", "meta_sha256")}
        meta_path.write_text(json.dumps(old, indent=2, sort_keys=True) + "\n")
    else:
        raise AssertionError(kind)


KINDS = [
    "flip",
    "flip_nested",
    "truncate",
    "swap_from_other_entry",
    "delete_file",
    "extra_file",
    "meta_truncated",
    "meta_deleted",
    "meta_not_object",
    "meta_value_changed",
    "meta_whitespace",
    "meta_files_edited",
    "meta_from_other_entry",
    "old_format",
]


@pytest.mark.parametrize("kind", KINDS)
def test_bad_entry_is_detected_moved_aside_and_recomputed(tmp_cache, kind):
    c = Cache(tmp_cache, log_corrupt=False)
    e = _entry(c)
    other_files = {**FILES, "artifact.npz": bytes(reversed(FILES["artifact.npz"]))}
    other = _entry(c, OTHER, other_files)
    _corrupt(kind, e.path, other.path)
    assert check_entry(e.path, "render", "s1", KEY) is not None

    assert c.lookup("render", "s1", KEY) is None
    (bad,) = c.take_corrupt()
    assert not e.path.exists()
    (moved,) = _hidden(c, f".corrupt-{KEY[:16]}-")
    assert bad.moved_to == moved and bad.key16 == KEY[:16] and bad.stage == "render"
    w = bad.warning()
    assert w.startswith(f"[E202] corrupt cache entry: moved to {moved}, recomputing")
    if kind == "old_format":
        assert "older headprep" in bad.reason
    # hidden: neither lookup nor latest takes it; the other entry is untouched
    assert c.latest("render", "s1").key == OTHER
    assert c.take_corrupt() == []
    # the stage recomputes: a fresh write takes the key's place
    e2 = _entry(c)
    assert c.lookup("render", "s1", KEY) == e2
    assert {rel: (e2.path / rel).read_bytes() for rel in FILES} == FILES
    assert c.take_corrupt() == []


def test_each_reason_names_the_problem(tmp_cache):
    c = Cache(tmp_cache, log_corrupt=False)
    e = _entry(c)
    _flip(e.path / "artifact.npz")
    assert check_entry(e.path, "render", "s1", KEY) == "artifact.npz: sha256 differs from meta.json"
    assert check_entry(e.path, "render", "s2", KEY).startswith("meta.json names stage")
    assert check_entry(e.path, "render", "s1", OTHER).startswith("key mismatch")
    (e.path / "artifact.npz").write_bytes(b"short")
    assert check_entry(e.path, "render", "s1", KEY) == (
        f"artifact.npz: 5 bytes, meta.json records {len(FILES['artifact.npz'])}"
    )
    (e.path / "artifact.npz").unlink()
    assert check_entry(e.path, "render", "s1", KEY) == "artifact.npz missing"


def test_entry_under_the_wrong_folder_is_bad(tmp_cache):
    """A whole valid entry copied under another key's folder (or scan) is not taken."""
    c = Cache(tmp_cache, log_corrupt=False)
    e = _entry(c)
    shutil.copytree(e.path, c.entry_dir("render", "s1", OTHER))
    shutil.copytree(e.path, c.entry_dir("render", "s2", KEY))
    assert c.lookup("render", "s1", OTHER) is None
    assert c.lookup("render", "s2", KEY) is None
    assert [b.reason.split(" (")[0] for b in c.take_corrupt()] == [
        "key mismatch",
        "meta.json names stage 'render', scan 's1'",
    ]
    assert c.lookup("render", "s1", KEY) == e


def test_latest_verifies_and_moves_corrupt_entries_aside(tmp_cache):
    c = Cache(tmp_cache, log_corrupt=False)
    old = _entry(c, OTHER)
    time.sleep(0.01)
    new = _entry(c, KEY)
    os.utime(new.path / "meta.json", ns=(time.time_ns() + 10**9,) * 2)  # certainly the newest
    assert c.latest("render", "s1") == new
    _flip(new.path / "output.json", 2)
    assert c.latest("render", "s1") == old
    (bad,) = c.take_corrupt()
    assert bad.key16 == KEY[:16] and bad.moved_to.exists() and not new.path.exists()
    _corrupt("old_format", old.path, old.path)
    assert c.latest("render", "s1") is None
    assert len(c.take_corrupt()) == 1


def test_require_reports_E202_for_a_corrupt_entry_and_E201_for_none(tmp_cache):
    c = Cache(tmp_cache, log_corrupt=False)
    e = _entry(c)
    _flip(e.path / "artifact.npz")
    with pytest.raises(CacheError) as info:
        c.require("render", "s1", KEY)
    assert info.value.code == "E202" and "sha256" in info.value.message
    with pytest.raises(CacheError) as info:
        c.require("render", "s1", KEY)
    assert info.value.code == "E201"


def test_corrupt_entry_is_logged_by_default(tmp_cache, caplog):
    c = Cache(tmp_cache)
    e = _entry(c)
    _flip(e.path / "artifact.npz")
    with caplog.at_level("WARNING", logger="headprep"):
        assert c.lookup("render", "s1", KEY) is None
    assert "[E202] corrupt cache entry: moved to" in caplog.text


def test_move_aside_puts_back_an_entry_that_turns_out_good(tmp_cache):
    """What a reader does when a concurrent --force write swapped a good entry in while it read."""
    c = Cache(tmp_cache, log_corrupt=False)
    e = _entry(c)
    assert c.move_aside(e.path, "render", "s1", "read half-way", KEY) is False
    assert c.lookup("render", "s1", KEY) == e
    assert c.take_corrupt() == [] and _hidden(c, ".corrupt-") == []


def test_load_output_failure_is_a_coded_error(tmp_cache):
    c = Cache(tmp_cache, log_corrupt=False)
    e = _entry(c)

    class Broken:
        @classmethod
        def load(cls, d):
            return json.loads((d / "artifact.npz").read_bytes()[:3])

    with pytest.raises(CacheError) as info:
        load_output(e, Broken)
    assert info.value.code == "E202" and "render" in info.value.message


# ---------------------------------------------------------------------------- write / --force


def test_write_keeps_an_existing_valid_entry_without_replace(tmp_cache):
    c = Cache(tmp_cache, log_corrupt=False)
    e = _entry(c)
    _entry(c, KEY, {"artifact.npz": b"different"})
    assert (e.path / "artifact.npz").read_bytes() == FILES["artifact.npz"]
    assert _hidden(c, ".") == []


@pytest.mark.parametrize("bad", [False, True])
def test_replace_puts_the_fresh_result_in_the_keys_place(tmp_cache, bad):
    c = Cache(tmp_cache, log_corrupt=False)
    e = _entry(c)
    if bad:
        _flip(e.path / "artifact.npz")
    fresh = {"artifact.npz": b"fresh", "views/v0.png": b"png"}
    e2 = c.write("render", "s1", KEY, _fill(fresh), {}, replace=True)
    assert e2.path == e.path
    assert c.lookup("render", "s1", KEY) == e2
    assert sorted(json.loads((e2.path / "meta.json").read_text())["files"]) == sorted(fresh)
    assert not (e2.path / "output.json").exists()  # nothing of the old entry is left in it
    assert _hidden(c, ".") == [] and c.take_corrupt() == []


def test_replace_that_fails_keeps_the_old_entry(tmp_cache):
    c = Cache(tmp_cache, log_corrupt=False)
    e = _entry(c)

    def fill(d):
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        c.write("render", "s1", KEY, fill, {}, replace=True)
    assert c.lookup("render", "s1", KEY) == e
    assert _hidden(c, ".") == []


# ---------------------------------------------------------------------------- headprep cache verify


def test_cache_verify_cli(tmp_cache):
    c = Cache(tmp_cache, log_corrupt=False)
    good = _entry(c, OTHER)
    bad = _entry(c, KEY, sid="s2", stage="sample")
    res = RUNNER.invoke(app, ["cache", "verify", "--cache", str(tmp_cache)])
    assert res.exit_code == 0, res.output
    assert "checked 2 entries" in res.output and "0 bad" in res.output

    _flip(bad.path / "artifact.npz")
    res = RUNNER.invoke(app, ["cache", "verify", "--cache", str(tmp_cache)])
    assert res.exit_code == 1
    assert f"bad entry {bad.path}: artifact.npz: sha256 differs" in res.output
    assert str(good.path) not in res.output
    assert bad.path.exists()  # without --fix nothing moves

    res = RUNNER.invoke(app, ["cache", "verify", "--cache", str(tmp_cache), "--fix"])
    assert res.exit_code == 1 and "moved to" in res.output
    assert not bad.path.exists() and len(_hidden(c, ".corrupt-", "sample", "s2")) == 1
    res = RUNNER.invoke(app, ["cache", "verify", "--cache", str(tmp_cache)])
    assert res.exit_code == 0 and "checked 1 entries" in res.output
    assert c.lookup("render", "s1", OTHER) == good


def test_cache_verify_without_a_cache_is_a_usage_error(tmp_path):
    res = RUNNER.invoke(app, ["cache", "verify", "--cache", str(tmp_path / "nope")])
    assert res.exit_code == 2


# ---------------------------------------------------------------------------- headprep cache prune


@pytest.fixture
def tiny_manifest(tmp_path):
    from headprep.scan.manifest import glob_manifest, write_manifest

    data = tmp_path / "data"
    data.mkdir()
    trimesh.creation.icosphere(subdivisions=1).export(data / "a.obj")
    m = glob_manifest(data, "*.obj", "m", False, "", "")
    write_manifest(m.rows, tmp_path / "m.csv", data)
    return tmp_path / "m.csv"


def test_cache_prune_cli(tmp_cache, tiny_manifest):
    from headprep.pipeline.config import load_config
    from headprep.pipeline.runner import stage_keys
    from headprep.scan.manifest import read_manifest
    from headprep.stages import built_stages

    m = read_manifest(tiny_manifest)
    keys = {}
    for s in built_stages():
        keys.update(stage_keys(s, m.rows[0], load_config(None), m.root))
    c = Cache(tmp_cache, log_corrupt=False)
    kept = [_entry(c, k, sid="a", stage=s) for s, k in keys.items()]
    stale = _entry(c, OTHER, sid="a", stage="render")  # an old key of a manifest scan
    gone = _entry(c, KEY, sid="zz", stage="sample")  # a scan the manifest no longer has
    scan_dir = c.scan_dir("render", "a")
    old_tmp, new_tmp, old_corrupt = (
        scan_dir / ".tmp-x-1-aa",
        scan_dir / ".tmp-y-1-bb",
        scan_dir / ".corrupt-z-cc",
    )
    for d in (old_tmp, new_tmp, old_corrupt):
        d.mkdir()
        (d / "artifact.npz").write_bytes(b"123")
    for p in (old_tmp, old_tmp / "artifact.npz", old_corrupt, old_corrupt / "artifact.npz"):
        t = time.time() - 48 * 3600
        os.utime(p, (t, t))
    before = cache_files(tmp_cache)

    args = ["cache", "prune", "--cache", str(tmp_cache), "--manifest", str(tiny_manifest)]
    res = RUNNER.invoke(app, args)
    assert res.exit_code == 0, res.output
    for p in (stale.path, gone.path, old_tmp, old_corrupt):
        assert str(p) in res.output
    assert str(new_tmp) not in res.output and all(str(e.path) not in res.output for e in kept)
    stale_bytes = sum(
        len(v) for k, v in before.items() if k.startswith((f"render/a/{OTHER[:16]}/", "sample/zz/"))
    )
    assert f"unreferenced entries: 2 ({stale_bytes / 1e6:.1f} MB)" in res.output
    assert "older than 24 h: 2" in res.output and "dry run" in res.output
    assert cache_files(tmp_cache) == before and old_tmp.exists()  # a dry run removes nothing

    res = RUNNER.invoke(app, [*args, "--apply"])
    assert res.exit_code == 0, res.output
    assert "removed" in res.output
    assert not stale.path.exists() and not gone.path.exists() and not gone.path.parent.exists()
    assert not old_tmp.exists() and not old_corrupt.exists() and new_tmp.exists()
    assert all(c.lookup(e.stage, "a", e.key) == e for e in kept)
    assert [p.name for p in _hidden(c, ".", "render", "a")] == [new_tmp.name]  # no .trash-* left

    res = RUNNER.invoke(app, [*args, "--tmp-age", "0", "--apply"])
    assert res.exit_code == 0 and not new_tmp.exists()


def test_cache_prune_usage_errors(tmp_cache, tiny_manifest):
    c = Cache(tmp_cache, log_corrupt=False)
    e = _entry(c, OTHER, sid="a")
    args = ["cache", "prune", "--cache", str(tmp_cache), "--manifest", str(tiny_manifest)]
    assert RUNNER.invoke(app, [*args, "--tmp-age", "-1"]).exit_code == 2
    assert RUNNER.invoke(app, ["cache", "prune", "--cache", str(tmp_cache)]).exit_code == 2  # no --manifest
    # nothing referenced at all (wrong --config?): listed, but --apply refuses
    res = RUNNER.invoke(app, [*args, "--apply"])
    assert res.exit_code == 2 and "E902" in res.output and e.path.exists()
    res = RUNNER.invoke(app, [*args, "--manifest", str(tiny_manifest.parent / "nope.csv")])
    assert res.exit_code == 1 and "E112" in res.output


# ---------------------------------------------------------------------------- a real cached demo scan


@pytest.fixture(scope="module")
def demo_cache(tmp_path_factory):
    """One demo scan and the cache of an uninterrupted run of every stage on it."""
    from headprep.demo.build import build_demo

    demo = tmp_path_factory.mktemp("integrity_demo")
    build_demo(demo, n_scans=1, seed=3)
    cache = tmp_path_factory.mktemp("integrity_cache")
    res = run_cli(*run_args(demo, cache))
    assert res.returncode == 0, res.stdout + res.stderr
    return demo, cache, cache_files(cache)


def _copy(cache: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "cache"
    shutil.copytree(cache, dst)
    return dst


STAGES = ("clean", "render", "landmarks", "fit-flame", "sample", "skin-targets")


def _cases(clean: dict[str, bytes], n_per_stage: int = 2, seed: int = 15):
    """Seeded: per stage, ``n_per_stage`` of its committed files (meta.json included), each
    with a single-byte flip (xor with 1..255) at a random offset or a truncation to a random
    shorter length."""
    rng = np.random.default_rng(seed)
    cases = []
    for stage in STAGES:
        files = sorted(k for k in clean if k.split("/")[0] == stage)
        for rel in rng.choice(files, size=n_per_stage, replace=False):
            size = len(clean[rel])
            if rng.random() < 0.5:
                cases.append((str(rel), "flip", int(rng.integers(0, size)), int(rng.integers(1, 256))))
            else:
                cases.append((str(rel), "truncate", int(rng.integers(0, size)), 0))
    return cases


def _apply(cache: Path, rel: str, op: str, pos: int, xor: int) -> None:
    p = cache / rel
    b = bytearray(p.read_bytes())
    if op == "flip":
        b[pos] ^= xor
    else:
        del b[pos:]
    p.write_bytes(bytes(b))


def test_cases_are_seeded_and_cover_every_stage():
    clean = {f"{s}/x/k/{n}": b"0123456789" for s in STAGES for n in ("a", "b", "meta.json")}
    assert _cases(clean) == _cases(clean)
    assert {c[0].split("/")[0] for c in _cases(clean)} == set(STAGES)
    assert len(_cases(clean)) == 2 * len(STAGES)


@pytest.mark.slow
def test_property_a_corrupted_cache_never_passes_as_clean(demo_cache, tmp_path):
    """For a seeded selection of committed files over all stages of a real cached scan, a
    single-byte flip or a truncation, then ``headprep run``: exit 0 with every committed byte
    equal to the clean run's, or a non-zero exit naming E202; never exit 0 with other bytes.
    Here every case is recoverable, so each must also exit 0 and report the E202 warning."""
    demo, cache, clean = demo_cache
    results = []
    for i, (rel, op, pos, xor) in enumerate(_cases(clean)):
        work = _copy(cache, tmp_path / str(i))
        _apply(work, rel, op, pos, xor)
        assert cache_files(work) != clean
        res = run_cli(*run_args(demo, work))
        out = res.stdout + res.stderr
        same = cache_files(work) == clean
        assert (res.returncode == 0 and same) or (res.returncode != 0 and "E202" in out), (rel, op, out)
        assert "[E202] corrupt cache entry: moved to" in out, (rel, op, out)
        results.append((rel, op, res.returncode, same))
        shutil.rmtree(work)
    assert all(rc == 0 and same for _, _, rc, same in results), results


@pytest.mark.slow
def test_force_replaces_a_bad_last_stage_entry(demo_cache, tmp_path):
    demo, cache, clean = demo_cache
    work = _copy(cache, tmp_path)
    (entry,) = [p for p in (work / "skin-targets").glob("*/*") if not p.name.startswith(".")]
    _flip(entry / "artifact.npz", 4000)
    args = run_args(demo, work)
    args[args.index("--until") : args.index("--until") + 2] = []
    args[0] = "skin-targets"
    res = run_cli(*args, "--force")
    assert res.returncode == 0, res.stdout + res.stderr
    assert "skin-targets: computed 1" in res.stdout
    assert cache_files(work) == clean
    assert [p.name for p in entry.parent.iterdir() if p.name.startswith(".")] == []


@pytest.mark.slow
def test_export_of_a_corrupt_entry_is_a_coded_error(demo_cache, tmp_path):
    """The issue's case: a truncated cached output.json made 'export ganhead' print a traceback."""
    demo, cache, _ = demo_cache
    work = _copy(cache, tmp_path)
    (out_json,) = [p for p in (work / "sample").glob("*/*/output.json") if not p.parent.name.startswith(".")]
    out_json.write_text(out_json.read_text()[:20])
    args = ["--manifest", str(demo / "manifest.csv"), "--cache", str(work), "--config", "pipelines/demo.toml"]
    res = run_cli("export", "ganhead", *args, "--allow-standin", "--out", str(tmp_path / "export"))
    out = res.stdout + res.stderr
    assert res.returncode == 1, out
    assert "[E202]" in out and "Traceback" not in out
    assert not out_json.parent.exists()  # moved aside: the next run recomputes it
