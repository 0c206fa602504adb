"""Issue 12, item 3: the checks made before any scan is processed (headprep.pipeline.preflight), the
FLAME files refused before render starts, ``status --check`` and a glob that matches nothing."""

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import trimesh
from typer.testing import CliRunner

from headprep.cli import app

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "core"))  # fs_faults, also when run alone
import fs_faults  # noqa: E402

from headprep.errors import HeadprepError
from headprep.pipeline import preflight as pf
from headprep.pipeline.config import load_config
from headprep.pipeline.executors import InProcess
from headprep.pipeline.runner import run_pipeline, select_rows
from headprep.scan.manifest import read_manifest

RUNNER = CliRunner()


@pytest.fixture
def data(tmp_path):
    """Two small scans (icospheres, metres, axes known) and their manifest."""
    root = tmp_path / "data"
    root.mkdir()
    rows = ["scan_id,mesh,unit,up,forward"]
    for i in range(2):
        trimesh.creation.icosphere(2, radius=0.1).apply_translation([i, 0, 0]).export(root / f"s{i}.obj")
        rows.append(f"s{i},s{i}.obj,m,+y,+z")
    (root / "manifest.csv").write_text("\n".join(rows) + "\n")
    return root


def _check(root: Path, cache: Path, stages=("render", "landmarks"), sets=(), manifest="manifest.csv", **kw):
    cfg = load_config(None, list(sets))
    m = read_manifest(root / manifest)
    return pf.preflight(cfg, m, select_rows(m), list(stages), cache, **kw)


def _code(excinfo) -> str:
    return excinfo.value.code


def test_a_good_set_passes_and_creates_nothing(data, tmp_path):
    res = _check(data, tmp_path / "cache")
    assert res.warnings == [] and res.flame is None  # render + landmarks use no FLAME
    assert 0 < res.bytes_needed < res.bytes_free
    assert not (tmp_path / "cache").exists()


def test_missing_and_unreadable_meshes_are_one_coded_error(data, tmp_path):
    (data / "m.csv").write_text("scan_id,mesh,unit\ns0,s0.obj,m\ngone,nothere.obj,m\nout,../x.obj,m\n")
    with pytest.raises(HeadprepError) as e:
        _check(data, tmp_path / "cache", manifest="m.csv")
    assert _code(e) == "E101"  # the first problem's code, every problem named
    msg = e.value.message
    assert "2 of 3 scans cannot be read" in msg and "'gone'" in msg and "nothere.obj" in msg
    assert "[E111]" in msg and "'out'" in msg and "--keep-going" in e.value.hint
    res = _check(data, tmp_path / "cache", manifest="m.csv", keep_going=True)  # a warning instead
    assert len(res.warnings) == 1 and "2 of 3 scans" in res.warnings[0] and "[E101]" in res.warnings[0]


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads files without read permission")
def test_a_mesh_without_read_permission_is_e103(data, tmp_path):
    (data / "s1.obj").chmod(0)
    try:
        with pytest.raises(HeadprepError) as e:
            _check(data, tmp_path / "cache")
    finally:
        (data / "s1.obj").chmod(0o644)
    assert _code(e) == "E103" and "Permission denied" in e.value.message


def test_flame_files_are_loaded_when_a_stage_needs_them(data, tmp_path):
    flame_dir = tmp_path / "flame"
    flame_dir.mkdir()
    sets = ["flame.source=files", f"flame.dir={flame_dir}"]
    with pytest.raises(HeadprepError) as e:  # render + landmarks need no FLAME: no check
        _check(data, tmp_path / "cache", stages=("render", "landmarks", "fit-flame"), sets=sets)
    assert _code(e) == "E501" and "generic_model.pkl" in e.value.message
    assert _check(data, tmp_path / "cache", sets=sets).flame is None
    (flame_dir / "generic_model.pkl").write_bytes(b"not a pickle" * 8)
    (flame_dir / "flame_static_embedding_68.pkl").write_bytes(b"x")
    with pytest.raises(HeadprepError) as e:
        _check(data, tmp_path / "cache", stages=("fit-flame",), sets=sets)
    assert _code(e) == "E503"
    res = _check(data, tmp_path / "cache", stages=("fit-flame",))  # the default: the stand-in
    assert res.flame == {"source": "standin", "name": "standin-seed0"}


def test_render_backend_pyrender_without_gl_is_e610(data, tmp_path, monkeypatch):
    from headprep.imaging import backends as render_backends

    monkeypatch.setattr(render_backends, "gl_available", lambda: False)
    with pytest.raises(HeadprepError) as e:
        _check(data, tmp_path / "cache", stages=("render",), sets=["render.backend=pyrender"])
    assert _code(e) == "E610" and "render.backend=embree" in e.value.hint
    _check(data, tmp_path / "cache", stages=("render",))  # auto falls back to embree: no error
    _check(data, tmp_path / "cache", stages=("landmarks",), sets=["render.backend=pyrender"])


def test_missing_dlib_model_is_e619(data, tmp_path, monkeypatch):
    import headprep.imaging.face2d as face2d

    monkeypatch.setattr(face2d, "predictor_path", lambda: str(tmp_path / "shape_predictor_68.dat"))
    with pytest.raises(HeadprepError) as e:
        _check(data, tmp_path / "cache", stages=("render", "landmarks"))
    assert _code(e) == "E619" and "face-recognition-models" in e.value.hint
    _check(data, tmp_path / "cache", stages=("render",))  # render alone needs no dlib


def test_not_enough_space_is_e204_and_cached_scans_need_none(data, tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    cache.mkdir()
    monkeypatch.setattr(pf.shutil, "disk_usage", lambda p: _Usage(2e6))
    with pytest.raises(HeadprepError) as e:
        _check(data, cache)
    assert _code(e) == "E204"
    render_mb = 2 * pf.BYTES_PER_SCAN["render"] / 1e6
    assert "MB needed" in e.value.message and f"render {render_mb:.1f} MB (2 scans)" in e.value.message
    assert "--shard" in e.value.hint
    for stage in ("render", "landmarks"):  # both scans have folders: taken as cached
        for sid in ("s0", "s1"):
            (cache / stage / sid).mkdir(parents=True)
    assert _check(data, cache).bytes_needed == 0
    with pytest.raises(HeadprepError) as e:  # --force recomputes everything
        _check(data, cache, force=True)
    assert _code(e) == "E204"


class _Usage:
    def __init__(self, free: float) -> None:
        self.total, self.used, self.free = int(10 * free), int(9 * free), int(free)


def test_the_estimate_scales_with_the_render_pixels():
    small = pf.estimate_bytes(load_config(None), ["render", "sample"], {"render": 10, "sample": 10})
    big = pf.estimate_bytes(load_config(None, ["render.image_size=1024"]), ["render", "sample"],
                            {"render": 10, "sample": 10})  # fmt: skip
    assert small["render"] == pytest.approx(10 * pf.BYTES_PER_SCAN["render"])
    assert big["render"] == pytest.approx(4 * small["render"]) and big["sample"] == small["sample"]


def test_run_with_flame_files_asked_for_but_missing_stops_before_any_stage(data, tmp_path):
    """The issue's 'Must show': exit 1 with E501 at once, nothing computed, no cache entry."""
    cache = tmp_path / "cache"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYOPENGL_PLATFORM": "osmesa"}
    env.pop("HEADPREP_FLAME_DIR", None)
    args = ["run", "--manifest", str(data / "manifest.csv"), "--cache", str(cache), "--config",
            "pipelines/faceverse.toml", "--set", f"flame.dir={tmp_path / 'no_flame'}"]  # fmt: skip
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "headprep", *args], capture_output=True, text=True, env=env,
                         timeout=120)  # fmt: skip
    wall = time.perf_counter() - t0
    print(f"run with missing FLAME files: exit {res.returncode} after {wall:.1f} s")
    assert res.returncode == 1, res.stdout + res.stderr
    assert "[E501]" in res.stderr and "no_flame" in res.stderr and "HEADPREP_FLAME_DIR" in res.stderr
    assert "Traceback" not in res.stderr
    assert "render:" not in res.stdout and "computed" not in res.stdout  # no stage ran
    assert not cache.exists()  # no cache entry, not even the folder


# ---------------------------------------------------------------------------- status --check, glob


def test_status_check_exits_1_on_failed_or_stale(data, tmp_path, monkeypatch):
    import headprep.pipeline.runner as runner
    import headprep.stages as stages

    specs = fs_faults.fake_specs()
    monkeypatch.setattr(runner, "get_spec", specs.get)
    monkeypatch.setattr(stages, "get_spec", specs.get)
    monkeypatch.setattr(stages, "STAGE_ORDER", ("render", "landmarks"))
    cache = tmp_path / "cache"
    m = read_manifest(data / "manifest.csv")
    run_pipeline(
        ["render", "landmarks"], load_config(None), m, cache, executor=InProcess(), rows=select_rows(m)
    )
    base = ["status", "--manifest", str(data / "manifest.csv"), "--cache", str(cache)]
    res = RUNNER.invoke(app, [*base, "--check"])
    assert res.exit_code == 0, res.output
    assert "status: cached 4, stale 0, failed 0, missing 0, error 0" in res.output
    stale = [*base, "--set", "run.seed=1"]
    res = RUNNER.invoke(app, stale)
    assert res.exit_code == 0 and "stale 4" in res.output  # without --check: the counts, exit 0
    assert RUNNER.invoke(app, [*stale, "--check"]).exit_code == 1
    (data / "s1.obj").unlink()  # its key cannot be computed: error:E101
    res = RUNNER.invoke(app, [*base, "--check"])
    assert res.exit_code == 1 and "error 2" in res.output


def test_manifest_glob_with_no_match_is_coded(tmp_path):
    (tmp_path / "a.ply").write_text("x")
    out = tmp_path / "m.csv"
    res = RUNNER.invoke(app, ["manifest", "glob", str(tmp_path), "**/*.obj", "--out", str(out)])
    assert res.exit_code == 1 and "[E114]" in res.output and "'**/*.obj'" in res.output
    assert "hint" in res.output and not out.exists()


def test_environment_checks_run_in_a_worker_and_the_coordinator_stays_light(data, tmp_path):
    """With a process pool, FLAME / dlib are loaded by the worker that will process the scans;
    the coordinator imports neither torch nor dlib (and gets the model's name back)."""
    code = (
        "import sys\n"
        "from headprep.pipeline.config import load_config\n"
        "from headprep.pipeline.executors import LocalPool\n"
        "from headprep.scan.manifest import read_manifest\n"
        "from headprep.pipeline.preflight import preflight\n"
        "from headprep.pipeline.runner import select_rows\n"
        f"m = read_manifest({str(data / 'manifest.csv')!r})\n"
        "with LocalPool(1) as pool:\n"
        "    res = preflight(load_config(None), m, select_rows(m), ['landmarks', 'fit-flame'],\n"
        f"                    {str(tmp_path / 'cache')!r}, executor=pool)\n"
        "print(res.flame['name'], sorted(k for k in ('torch', 'dlib') if k in sys.modules))\n"
    )
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYOPENGL_PLATFORM": "osmesa"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[-2] == "standin-seed0 []", out.stdout


def test_the_environment_check_warms_every_pool_worker_the_run_will_use(data, tmp_path):
    """One copy of the check per worker the run will use (``min(workers, rows, CPUs)``), so
    the workers load torch / FLAME / dlib side by side during the preflight; never more
    workers than rows, one for the in-process executor."""
    code = (
        "import os, sys\n"
        "from headprep.pipeline.config import load_config\n"
        "from headprep.pipeline.executors import LocalPool, InProcess\n"
        "from headprep.scan.manifest import read_manifest\n"
        "from headprep.pipeline.preflight import preflight, warm_workers\n"
        "from headprep.pipeline.runner import select_rows\n"
        f"m = read_manifest({str(data / 'manifest.csv')!r})\n"
        "rows = select_rows(m)\n"
        "for n_rows in (1, 2):\n"
        "    with LocalPool(3) as pool:\n"
        "        res = preflight(load_config(None), m, rows[:n_rows], ['fit-flame'],\n"
        f"                        {str(tmp_path / 'cache')!r}, executor=pool)\n"
        "        print(n_rows, len(pool._idle), res.flame['name'])\n"
        "print('cpu', os.cpu_count(), warm_workers(InProcess(), 5), warm_workers(None, 5))\n"
    )
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().split("\n")[-3:]
    cpus = int(lines[2].split()[1])
    assert lines[0] == "1 1 standin-seed0"
    assert lines[1] == f"2 {min(2, cpus)} standin-seed0"
    assert lines[2].split()[2:] == ["1", "1"]


def test_a_pool_run_keeps_torch_and_dlib_out_of_the_coordinator(data, tmp_path):
    """The whole ``headprep run --workers 2`` through a FLAME stage: the coordinator prints the
    stand-in notice and the summaries without importing torch, dlib, igl or pyrender (the
    notice once pulled torch in through ``flame.source``: 2-3 s of CPU and ~180 MiB in the
    main process, competing with the workers for the cores)."""
    code = (
        "import sys, atexit\n"
        "atexit.register(lambda: print('HEAVY', sorted(m for m in ('torch', 'dlib', 'igl', 'pyrender',"
        " 'trimesh') if m in sys.modules)))\n"
        "from headprep.cli import main\n"
        f"sys.argv = ['headprep', 'run', '--manifest', {str(data / 'manifest.csv')!r}, '--cache',"
        f" {str(tmp_path / 'cache')!r}, '--until', 'fit-flame', '--workers', '2', '--keep-going']\n"
        "main()\n"
    )
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYOPENGL_PLATFORM": "osmesa"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600)
    assert "standin-seed0" in out.stderr, out.stderr[-2000:]  # the notice was printed
    assert "HEAVY []" in out.stdout, out.stdout[-2000:] + out.stderr[-2000:]
