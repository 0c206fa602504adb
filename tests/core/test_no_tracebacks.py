"""Issue 15, class 6: every way a user can trip the CLI over the file system, the config or
the command line is a coded error with a next step (exit 2 for usage / config errors, 1
otherwise), never a Python traceback; and a pool worker that dies fails only its own scan.

The commands run as real subprocesses (``python -c`` that may first install fake stages or
a simulated file-system fault from ``fs_faults``), so stderr is what a user sees.
"""

import functools
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import fs_faults
import pytest
import trimesh

from headprep.pipeline.config import PipelineConfig, load_config
from headprep.pipeline.executors import InProcess, LocalPool

HERE = Path(__file__).resolve().parent
LONG = "x" * 300  # one path component longer than any file system's NAME_MAX (255)


def headprep(*args, fake: bool = False, fault: str | None = None, fault_root=None, after_preflight=False):
    """Run ``headprep ARGS`` in a subprocess; ``fake``: the fake stages of fs_faults;
    ``fault``: one of fs_faults' file-system faults, installed under ``fault_root`` (with
    ``after_preflight``: once the up-front checks have passed, as when a disk turns
    read-only or fills up during a run)."""
    code = ["import sys", f"sys.path.insert(0, {str(HERE)!r})", "import fs_faults"]
    if fake:
        code.append("fs_faults.use_fake_stages()")
    if fault and after_preflight:
        code += [
            "import headprep.pipeline.preflight as P",
            "_checks = P.preflight",
            f"P.preflight = lambda *a, **k: (_checks(*a, **k), fs_faults.{fault}({str(fault_root)!r}))[0]",
        ]
    elif fault:
        code.append(f"fs_faults.{fault}({str(fault_root)!r})")
    code += [
        f"sys.argv = ['headprep', *{[str(a) for a in args]!r}]",
        "from headprep.cli import main",
        "main()",
    ]
    env = {**os.environ, "PYOPENGL_PLATFORM": "osmesa"}
    return subprocess.run(
        [sys.executable, "-c", "\n".join(code)], capture_output=True, text=True, env=env, timeout=300
    )


def flat(text) -> str:
    """Without white space: rich wraps long lines (paths) at any character."""
    return re.sub(r"\s+", "", str(text))


def assert_coded(res, code: str, exit_code: int, *texts) -> None:
    out = res.stdout + res.stderr
    assert "Traceback" not in res.stderr, res.stderr
    assert res.returncode == exit_code, (res.returncode, out)
    assert f"[{code}]" in out, out
    assert "hint" in out, out
    for t in texts:
        assert flat(t) in flat(out), (t, out)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Two small scans (icospheres, metres, axes known) and their manifest."""
    root = tmp_path_factory.mktemp("data")
    rows = ["scan_id,mesh,unit,up,forward"]
    for i in range(2):
        trimesh.creation.icosphere(2, radius=0.1).apply_translation([i, 0, 0]).export(root / f"s{i}.obj")
        rows.append(f"s{i},s{i}.obj,m,+y,+z")
    (root / "manifest.csv").write_text("\n".join(rows) + "\n")
    return root


def run_args(data: Path, cache: Path, *extra, manifest=None) -> list:
    """``run`` of both fake stages on a manifest (default: the data's)."""
    m = manifest or data / "manifest.csv"
    return ["run", "--manifest", m, "--cache", cache, "--until", "landmarks", *extra]


def last_summary(cache: Path) -> dict:
    summary = json.loads(sorted((cache / "runs").glob("*.json"))[-1].read_text())
    return {s["stage"]: s for s in summary["stages"]}


# ---------------------------------------------------------------------------- usage / config: exit 2


@pytest.mark.parametrize(
    "extra, code, text",
    [
        (["--workers", "0"], "E902", "--workers 0"),
        (["--workers", "-1"], "E902", "--workers -1"),
        (["--executor", "bogus"], "E902", "--executor 'bogus'"),
        (["--set", "run.seed=-1"], "E402", "run.seed"),
        (["--set", "run.seed=99999999999999999999"], "E402", "0 to 4294967295"),
        (["--set", "run.workers=0"], "E402", "1 to 1024"),
        (["--set", "render.probe_size=100000"], "E402", "64 to 4096"),
        (["--set", "sample.view_size=100000"], "E402", "8 to 2048"),
        (["--set", "sample.n_uniform=1000000000"], "E402", "0 to 10000000"),
        (["--set", "render.nope=1"], "E401", "render.nope"),
    ],
)
def test_usage_and_config_errors_exit_2(data, tmp_path, extra, code, text):
    res = headprep(*run_args(data, tmp_path / "cache", *extra), fake=True)
    assert_coded(res, code, 2, text)
    assert not (tmp_path / "cache").exists()  # refused before anything was written


def test_non_utf8_config_is_e402(data, tmp_path):
    cfg = tmp_path / "latin1.toml"
    cfg.write_bytes('name = "caf\xe9"\n'.encode("latin-1"))
    assert_coded(headprep("config", "show", "--config", cfg), "E402", 2, "not UTF-8")
    res = headprep(*run_args(data, tmp_path / "cache", "--config", cfg), fake=True)
    assert_coded(res, "E402", 2, "not UTF-8", "offset 11")


def test_every_count_and_size_of_the_pipeline_config_has_an_upper_bound():
    """Every int field (and every int item of a tuple) is bounded on both sides and every
    variable-length tuple of numbers has a maximum length: no value can ask for unbounded
    memory or time."""
    from headprep.config_base import StageConfig

    def bounded(metadata, *attrs):
        return any(getattr(m, a, None) is not None for m in metadata for a in attrs)

    unbounded = []

    def walk(cls, prefix):
        for name, f in cls.model_fields.items():
            ann, key = f.annotation, prefix + name
            if isinstance(ann, type) and issubclass(ann, StageConfig):
                walk(ann, key + ".")
            elif ann is int and not (bounded(f.metadata, "ge", "gt") and bounded(f.metadata, "le", "lt")):
                unbounded.append(key)
            elif getattr(ann, "__origin__", None) is tuple:
                items = ann.__args__
                numbers = items[0] in (int, float)  # views, angles (names are not sizes)
                if items[-1] is Ellipsis and numbers and not bounded(f.metadata, "max_length"):
                    unbounded.append(key + " (length)")
                if int in items:  # a bare int item (bounded ones are Annotated[int, Field(...)])
                    unbounded.append(key + " (items)")

    walk(PipelineConfig, "")
    assert unbounded == []
    cfg = load_config(None)
    assert (cfg.render.probe_size, cfg.sample.view_size, cfg.fit_flame.iterations) == (
        256,
        256,
        (8, 10, 25, 10),
    )


# ---------------------------------------------------------------------------- paths


def test_cache_that_is_a_file_is_e203(data, tmp_path):
    f = tmp_path / "cachefile"
    f.write_text("not a folder")
    assert_coded(headprep(*run_args(data, f), fake=True), "E203", 1, "is a file, not a folder")
    assert f.read_text() == "not a folder"


@pytest.mark.parametrize(
    "argv",
    [
        ["generate", "--checkpoint", "none.pt", "--out", "{file}"],
        ["animate", "--checkpoint", "none.pt", "--scan", "s0", "--out", "{file}"],
        ["fit-scan", "--checkpoint", "none.pt", "--scan", "s0", "--out", "{file}"],
        ["evaluate", "--manifest", "{manifest}", "--cache", "{tmp}", "--out", "{file}"],
        ["report", "--manifest", "{manifest}", "--cache", "{tmp}", "--out", "{file}/report.html"],
        ["manifest", "glob", "{tmp}", "*.obj", "--out", "{file}/m.csv"],
    ],
)
def test_out_that_is_a_file_is_e906(data, tmp_path, argv):
    f = tmp_path / "a_file"
    f.write_text("keep me")
    fill = {"file": f, "manifest": data / "manifest.csv", "tmp": tmp_path}
    res = headprep(*(a.format(**fill) for a in argv))
    assert_coded(res, "E906", 1, str(f))
    assert f.read_text() == "keep me"


def test_report_out_that_is_a_folder_is_e906(data, tmp_path):
    res = headprep("report", "--manifest", data / "manifest.csv", "--cache", tmp_path, "--out", tmp_path)
    assert_coded(res, "E906", 1, "is a folder, not a file")


def test_names_longer_than_the_file_system_allows_are_coded(data, tmp_path):
    assert_coded(headprep(*run_args(data, tmp_path / LONG), fake=True), "E203", 1, "bytes")
    res = headprep("generate", "--checkpoint", "none.pt", "--out", tmp_path / LONG)
    assert_coded(res, "E906", 1, "bytes")
    assert_coded(headprep("status", "--manifest", tmp_path / f"{LONG}.csv"), "E112", 1, "File name too long")
    # a mesh path in the manifest: that scan fails coded, the other one is computed
    m = tmp_path / "long.csv"
    m.write_text(f"scan_id,mesh,unit,up,forward\ns0,s0.obj,m,+y,+z\nlong,{LONG}.obj,m,+y,+z\n")
    res = headprep(*run_args(data, tmp_path / "cache", "--keep-going", "--root", data, manifest=m), fake=True)
    assert_coded(res, "E103", 1, "File name too long")
    render = last_summary(tmp_path / "cache")["render"]
    assert render["computed"] == 1 and [(f["scan_id"], f["code"]) for f in render["failed"]] == [
        ("long", "E103")
    ]
    res = headprep("status", "--manifest", m, "--root", data, "--cache", tmp_path / "cache")
    assert res.returncode == 0 and "Traceback" not in res.stderr, res.stderr


# ---------------------------------------------------------------------------- inputs


def test_non_utf8_manifest_is_e112(data, tmp_path):
    m = tmp_path / "latin1.csv"
    m.write_bytes("scan_id,mesh,unit\ns0,s\xe9.obj,m\n".encode("latin-1"))
    for argv in (["status", "--manifest", m], run_args(data, tmp_path / "cache", manifest=m)):
        assert_coded(headprep(*argv, fake=True), "E112", 1, "not UTF-8", "0xe9")


def test_coordinates_that_overflow_float32_are_e104(tmp_path):
    (tmp_path / "huge.obj").write_text("v 0 0 0\nv 1e300 0 0\nv 0 1 0\nf 1 2 3\n")
    (tmp_path / "m.csv").write_text("scan_id,mesh,unit,up,forward\nhuge,huge.obj,mm,+y,+z\n")
    res = headprep(*run_args(tmp_path, tmp_path / "cache", manifest=tmp_path / "m.csv"), fake=True)
    assert_coded(res, "E104", 1, "beyond 1e6 m")
    assert "RuntimeWarning" not in res.stderr  # refused before any arithmetic overflowed


# ---------------------------------------------------------------------------- a cache that cannot be written


def test_read_only_cache_fully_cached_prints_the_summary_and_warns(data, tmp_path):
    cache = tmp_path / "cache"
    assert headprep(*run_args(data, cache), fake=True).returncode == 0
    n_runs = len(list((cache / "runs").glob("*.json")))
    res = headprep(*run_args(data, cache), fake=True, fault="read_only", fault_root=cache)
    assert "Traceback" not in res.stderr, res.stderr
    assert res.returncode == 0, res.stdout + res.stderr
    assert flat("render: computed 0, cached 2, failed 0") in flat(res.stdout)
    assert flat("landmarks: computed 0, cached 2, failed 0") in flat(res.stdout)
    assert "run summary not written" in res.stderr and "Read-only file system" in res.stderr
    assert len(list((cache / "runs").glob("*.json"))) == n_runs


def test_read_only_cache_with_work_to_do_is_e203_up_front(data, tmp_path):
    cache = tmp_path / "cache"
    cache.mkdir()
    res = headprep(*run_args(data, cache, "--keep-going"), fake=True, fault="read_only", fault_root=cache)
    assert_coded(res, "E203", 1, "cannot be written", "Read-only file system", str(cache), "outputs to write")
    assert "render:" not in res.stdout  # refused by the preflight checks, before any scan ran
    assert list(cache.iterdir()) == []


def test_cache_turning_read_only_during_the_run_is_e203_per_scan(data, tmp_path):
    cache = tmp_path / "cache"
    cache.mkdir()
    res = headprep(
        *run_args(data, cache, "--keep-going"),
        fake=True,
        fault="read_only",
        fault_root=cache,
        after_preflight=True,
    )
    assert_coded(res, "E203", 1, "cannot write to the cache", "Read-only file system", str(cache))
    assert res.stdout.count("[E203]") == 2  # both scans, each named
    assert list(cache.iterdir()) == []


def test_disk_full_while_committing_is_e696_with_the_path(data, tmp_path):
    cache = tmp_path / "cache"
    res = headprep(*run_args(data, cache), fake=True, fault="disk_full", fault_root=cache)
    assert_coded(res, "E696", 1, "no space left on device", str(cache / "render" / "s0"))
    assert "E699" not in res.stdout
    assert not any(p.name == "meta.json" for p in cache.rglob("*"))  # nothing half-committed


# ---------------------------------------------------------------------------- executors


def test_a_killed_pool_worker_fails_only_its_own_scan(tmp_path, monkeypatch):
    """2 workers, 4 scans: s1's worker is killed before it starts (its render was cached
    before the run), s2's right after it committed render. Only s1 and s2 fail (E698, at
    landmarks); s0 and s3 finish; s1's render counts as cached, s2's as computed."""
    import headprep.pipeline.runner as runner
    from headprep.scan.manifest import read_manifest

    root = tmp_path / "data"
    root.mkdir()
    rows = ["scan_id,mesh,unit,up,forward"]
    for i in range(4):
        trimesh.creation.icosphere(1).apply_translation([i, 0, 0]).export(root / f"s{i}.obj")
        rows.append(f"s{i},s{i}.obj,m,+y,+z")
    (root / "manifest.csv").write_text("\n".join(rows) + "\n")
    m = read_manifest(root / "manifest.csv")
    cache = tmp_path / "cache"
    monkeypatch.setattr(runner, "get_spec", fs_faults.fake_specs().get)
    cfg = load_config(None)
    all_rows = runner.select_rows(m)
    runner.run_pipeline(["render"], cfg, m, cache, executor=InProcess(), rows=[all_rows[1]])

    chaos = functools.partial(fs_faults.chaos_chain, die_before=("s1",), die_after_first=("s2",))

    class ChaosPool(LocalPool):
        def map(self, fn, tasks):
            assert fn is runner.execute_chain
            return super().map(chaos, tasks)

    with ChaosPool(2) as pool:
        s_render, s_lmk = runner.run_pipeline(
            ["render", "landmarks"], cfg, m, cache, executor=pool, rows=all_rows, keep_going=True
        )
        replaced = pool.replaced
    assert (s_render.computed, s_render.cached, s_render.failed) == (3, 1, [])
    assert s_lmk.computed == 2 and s_lmk.blocked == [] and s_lmk.not_run == []
    assert [(f["scan_id"], f["code"]) for f in s_lmk.failed] == [("s1", "E698"), ("s2", "E698")]
    assert all("killed by SIGKILL" in f["message"] for f in s_lmk.failed)
    assert replaced == 2
    for sid in ("s0", "s3"):  # the healthy scans' results are in the cache
        assert any((cache / "landmarks" / sid).glob("*/meta.json"))


def test_local_pool_keeps_order_and_cancel_drops_unstarted_tasks():
    got = []
    with LocalPool(1) as pool:
        for i, r in enumerate(pool.map(fs_faults.echo, list(range(6)))):
            got.append(r)
            if i == 1:
                pool.cancel()
        again = list(pool.map(fs_faults.echo, ["a", "b"]))
    assert got[:2] == [0, 1] and got[-1] is None and len(got) == 6
    assert all(r is None for r in got[got.index(None) :])
    assert again == ["a", "b"]  # a cancelled map leaves the pool usable


def test_in_process_tasks_run_pinned_and_the_process_is_restored(monkeypatch):
    """InProcess pins each task like the pool workers (BLAS loaded before the executor is
    limited too), then gives the process its own settings back."""
    from threadpoolctl import threadpool_info, threadpool_limits

    from headprep.pipeline.executors import THREAD_VARS

    for var in THREAD_VARS:
        monkeypatch.delenv(var, raising=False)

    def probe(_):
        libs = {i["filepath"]: i["num_threads"] for i in threadpool_info()}
        torch = sys.modules.get("torch")
        return libs, torch.get_num_threads() if torch else None, {v: os.environ.get(v) for v in THREAD_VARS}

    import numpy  # noqa: F401  (its OpenBLAS is loaded before the executor exists)

    with threadpool_limits(limits=2):
        before = probe(None)
        libs, torch_threads, env = next(InProcess().map(probe, [None]))
        after = probe(None)
    assert libs and set(libs.values()) == {1}
    assert torch_threads in (None, 1)
    assert env == dict.fromkeys(THREAD_VARS, "1")
    assert after == before and all(v is None for v in after[2].values())
