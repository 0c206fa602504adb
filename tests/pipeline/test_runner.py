"""Runner semantics with a tiny fake stage (in-process executor)."""

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import trimesh

import headprep.pipeline.runner as runner
from headprep.artifacts import load_npz, save_npz
from headprep.pipeline.config import load_config
from headprep.pipeline.executors import InProcess
from headprep.scan.manifest import read_manifest
from headprep.stages.base import StageSpec

CALLS = []


@dataclass(frozen=True)
class FakeOutput:
    centroid: np.ndarray

    def save(self, d: Path) -> None:
        save_npz(d / "artifact.npz", {"centroid": self.centroid})

    @classmethod
    def load(cls, d: Path):
        return cls(load_npz(d / "artifact.npz")["centroid"])


def fake_run(cfg, inputs, scan, *, rng, flame):
    CALLS.append(scan.scan_id)
    return FakeOutput(scan.vertices.mean(0))


def fake_down(cfg, inputs, scan, *, rng, flame):
    CALLS.append("down:" + scan.scan_id)
    return FakeOutput(inputs["render"].centroid * 2)


SPECS = {
    "render": StageSpec("render", "render", 1, (), False, FakeOutput, fake_run),
    "landmarks": StageSpec("landmarks", "landmarks", 1, ("render",), False, FakeOutput, fake_down),
}


@pytest.fixture
def data(tmp_path, monkeypatch):
    monkeypatch.setattr(runner, "get_spec", SPECS.get)
    CALLS.clear()
    root = tmp_path / "data"
    root.mkdir()
    rows = ["scan_id,mesh,unit"]
    for i in range(4):
        trimesh.creation.icosphere(2).apply_translation([i, 0, 0]).export(root / f"s{i}.obj")
        rows.append(f"s{i},s{i}.obj,m")
    (root / "bad.obj").write_text("v 0 0 0\nv 1 0\n")
    rows.append("s_bad,bad.obj,m")
    (root / "empty.obj").write_bytes(b"")
    rows.append("s_empty,empty.obj,m")
    (root / "nan.obj").write_text("v 0 0 0\nv 1 0 nan\nv 0 1 0\nf 1 2 3\n")
    rows.append("s_nan,nan.obj,m")
    rows.append("s_missing,nothere.obj,m")
    rows.append("s_escape,../x.obj,m")
    (root / "manifest.csv").write_text("\n".join(rows) + "\n")
    return read_manifest(root / "manifest.csv")


def _run(m, cache, cfg=None, **kw):
    cfg = cfg or load_config(None)
    return runner.run_pipeline(
        ["render", "landmarks"],
        cfg,
        m,
        cache,
        executor=InProcess(),
        rows=runner.select_rows(m),
        keep_going=True,
        **kw,
    )


def test_bad_scans_fail_coded_and_batch_goes_on(data, tmp_cache):
    s_render, s_lmk = _run(data, tmp_cache)
    assert s_render.computed == 4
    codes = {f["scan_id"]: f["code"] for f in s_render.failed}
    assert codes == {
        "s_bad": "E103",
        "s_missing": "E101",
        "s_escape": "E111",
        "s_empty": "E102",
        "s_nan": "E104",
    }
    for f in s_render.failed:
        assert f["scan_id"] in f["message"]
    assert s_lmk.computed == 4 and sorted(s_lmk.blocked) == [
        "s_bad",
        "s_empty",
        "s_escape",
        "s_missing",
        "s_nan",
    ]
    assert not (tmp_cache / "render" / "s_bad").exists() or not any(
        p.name[0] != "." and p.is_dir() for p in (tmp_cache / "render" / "s_bad").iterdir()
    )


def test_second_run_computes_nothing(data, tmp_cache):
    _run(data, tmp_cache)
    CALLS.clear()
    s_render, s_lmk = _run(data, tmp_cache)
    assert CALLS == []
    assert (s_render.computed, s_render.cached, s_lmk.cached) == (0, 4, 4)


def test_semantic_change_invalidates_downstream_only_as_needed(data, tmp_cache):
    _run(data, tmp_cache)
    CALLS.clear()
    # A change of the seed changes every key: everything reruns.
    _run(data, tmp_cache, cfg=load_config(None, ["run.seed=5"]))
    assert sorted(c for c in CALLS if not c.startswith("down:")) == ["s0", "s1", "s2", "s3"]
    CALLS.clear()
    # A non-semantic change (workers) reruns nothing.
    _run(data, tmp_cache, cfg=load_config(None, ["run.seed=5", "run.workers=3"]))
    assert CALLS == []


def test_scan_change_invalidates_that_scan_and_downstream(data, tmp_cache):
    _run(data, tmp_cache)
    CALLS.clear()
    trimesh.creation.icosphere(3).export(data.root / "s2.obj")
    _run(data, tmp_cache)
    assert CALLS == ["s2", "down:s2"]


def test_shards_partition_the_manifest(data):
    all_ids = {r.scan_id for r in runner.select_rows(data)}
    parts = [{r.scan_id for r in runner.select_rows(data, (i, 3))} for i in range(3)]
    assert set().union(*parts) == all_ids
    assert sum(len(p) for p in parts) == len(all_ids)


def test_summary_and_status(data, tmp_cache):
    _run(data, tmp_cache)
    runs = sorted((tmp_cache / "runs").glob("*.json"))
    summary = json.loads(runs[-1].read_text())
    assert [s["stage"] for s in summary["stages"]] == ["render", "landmarks"]
    st = runner.scan_status(
        load_config(None), data, tmp_cache, runner.select_rows(data), ["render", "landmarks"]
    )
    assert st["render"]["s0"] == "cached"
    assert st["render"]["s_bad"].startswith("failed:E103")
    assert st["render"]["s_missing"] == "error:E101"
    st2 = runner.scan_status(
        load_config(None, ["run.seed=9"]), data, tmp_cache, runner.select_rows(data), ["render"]
    )
    assert st2["render"]["s0"] == "stale"


def test_chain_parses_each_scan_once(data, tmp_cache, monkeypatch):
    """One chain per scan: both stages run on one parsed scan (arrays read-only), in order."""
    loads = []
    orig = runner._load_row

    def counting(row, root):
        loads.append(row.scan_id)
        return orig(row, root)

    monkeypatch.setattr(runner, "_load_row", counting)
    s_render, s_lmk = _run(data, tmp_cache)
    good = ["s0", "s1", "s2", "s3"]
    assert sorted(loads) == sorted(good + ["s_bad", "s_empty", "s_nan"])  # missing/escape fail before
    for sid in good:
        assert CALLS.index(sid) + 1 == CALLS.index("down:" + sid)  # render then landmarks, same worker
    loads.clear()
    _run(data, tmp_cache)  # everything cached: no scan is parsed at all
    assert sorted(loads) == ["s_bad", "s_empty", "s_nan"]


def test_scan_arrays_are_read_only_inside_a_chain(data, tmp_cache, monkeypatch):
    def writes(cfg, inputs, scan, *, rng, flame):
        scan.vertices[0] = 0.0
        return FakeOutput(scan.vertices.mean(0))

    monkeypatch.setitem(SPECS, "render", StageSpec("render", "render", 1, (), False, FakeOutput, writes))
    (s_render, _) = _run(data, tmp_cache)
    assert s_render.computed == 0
    assert {f["code"] for f in s_render.failed if f["scan_id"] == "s0"} == {"E699"}


def test_without_keep_going_unstarted_scans_are_not_run(data, tmp_cache):
    cfg = load_config(None)
    s_render, s_lmk = runner.run_pipeline(
        ["render", "landmarks"], cfg, data, tmp_cache, executor=InProcess(), rows=runner.select_rows(data)
    )
    # rows in id order: s0..s3 run both stages, s_bad fails, the rest are cancelled
    assert (s_render.computed, s_lmk.computed) == (4, 4)
    assert [f["scan_id"] for f in s_render.failed] == ["s_bad"] and s_lmk.blocked == ["s_bad"]
    rest = ["s_empty", "s_escape", "s_missing", "s_nan"]
    assert s_render.not_run == rest and s_lmk.not_run == rest
    assert not s_render.ok
    assert not (tmp_cache / "render" / "s_nan").exists()


def test_a_dead_worker_fails_its_scan_at_the_first_uncached_stage(data, tmp_cache):
    """A chain whose process died: stages already in the cache count (as cached: they were
    there before the run), the next fails E698."""
    from headprep.pipeline.executors import Died

    good = [r for r in runner.select_rows(data) if r.scan_id in ("s0", "s1")]
    cfg = load_config(None)
    runner.run_pipeline(["render"], cfg, data, tmp_cache, executor=InProcess(), rows=good[:1])

    class Dies(InProcess):
        def map(self, fn, tasks):
            for _ in tasks:
                yield Died("worker process died: killed")

    s_render, s_lmk = runner.run_pipeline(
        ["render", "landmarks"], cfg, data, tmp_cache, executor=Dies(), rows=good, keep_going=True
    )
    assert (s_render.computed, s_render.cached) == (0, 1)
    assert [f["scan_id"] for f in s_render.failed] == ["s1"]
    assert [(f["scan_id"], f["code"]) for f in s_lmk.failed] == [("s0", "E698")]
    assert s_lmk.blocked == ["s1"] and "killed" in s_lmk.failed[0]["message"]
