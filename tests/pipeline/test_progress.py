"""Issue 12, item 5 (part B): outside a terminal a run prints one plain line per finished
scan-stage and a heartbeat while scans run (on stdout, flushed); on a terminal the rich bars
stay and no plain line is printed. Fake ``render`` -> ``fit-flame`` stages keep it cheap."""

import io
import json
import re
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import trimesh
from rich.console import Console
from rich.progress import Progress
from typer.testing import CliRunner

import headprep.pipeline.progress as plain
import headprep.pipeline.runner as runner
import headprep.stages as stages
from headprep.artifacts import load_npz, save_npz, write_json
from headprep.cli import app
from headprep.pipeline.config import load_config
from headprep.pipeline.console import stage_progress
from headprep.pipeline.executors import InProcess
from headprep.pipeline.progress import PlainProgress
from headprep.scan.manifest import read_manifest
from headprep.stages.base import StageSpec

SLEEP_S = 0.0  # the fake render's duration (raised by the heartbeat test)
FLAGS = {"s1": (False, ("lmk_rms_high",))}


@dataclass(frozen=True)
class FakeRender:
    centroid: np.ndarray

    def save(self, d: Path) -> None:
        save_npz(d / "artifact.npz", {"centroid": self.centroid})

    @classmethod
    def load(cls, d: Path):
        return cls(load_npz(d / "artifact.npz")["centroid"])


@dataclass(frozen=True)
class FakeFit:
    plausible: bool
    flags: tuple[str, ...]

    def save(self, d: Path) -> None:
        write_json(Path(d) / "output.json", {"plausible": self.plausible, "flags": list(self.flags)})

    @classmethod
    def load(cls, d: Path):
        meta = json.loads((Path(d) / "output.json").read_text())
        return cls(meta["plausible"], tuple(meta["flags"]))


def _render(cfg, inputs, scan, *, rng, flame):
    time.sleep(SLEEP_S)
    return FakeRender(scan.vertices.mean(0))


def _fit(cfg, inputs, scan, *, rng, flame):
    return FakeFit(*FLAGS.get(scan.scan_id, (True, ())))


SPECS = {
    "render": StageSpec("render", "render", 1, (), False, FakeRender, _render),
    "fit-flame": StageSpec("fit-flame", "fit_flame", 1, ("render",), False, FakeFit, _fit),
}
LINE = re.compile(
    r"^(?P<stage>[\w-]+) (?P<scan>[\w.-]+) (?P<s>\d+\.\d)s (?P<status>\S+)(?: flagged:(?P<f>\S+))?$"
)


@pytest.fixture
def data(tmp_path, monkeypatch):
    root = tmp_path / "data"
    root.mkdir()
    rows = ["scan_id,mesh,unit"]
    for i in range(2):
        trimesh.creation.icosphere(1, radius=0.1).apply_translation([i, 0, 0]).export(root / f"s{i}.obj")
        rows.append(f"s{i},s{i}.obj,m")
    (root / "bad.obj").write_text("v 0 0 0\nv 1 0\n")  # truncated: E103 at load
    rows.append("s_bad,bad.obj,m")
    (root / "manifest.csv").write_text("\n".join(rows) + "\n")
    monkeypatch.setattr(runner, "get_spec", SPECS.get)
    monkeypatch.setattr(stages, "get_spec", SPECS.get)
    monkeypatch.setattr(stages, "STAGE_ORDER", ("render", "fit-flame"))
    return root


def _run_cli(root: Path, cache: Path, *extra: str):
    args = ["run", "--manifest", str(root / "manifest.csv"), "--cache", str(cache), "--workers", "1"]
    return CliRunner().invoke(app, [*args, "--keep-going", *extra])


def _lines(text: str) -> dict[tuple[str, str], re.Match]:
    found = {}
    for ln in text.splitlines():
        if m := LINE.match(ln):
            assert (m["stage"], m["scan"]) not in found, f"two lines for {m['stage']} {m['scan']}"
            found[m["stage"], m["scan"]] = m
    return found


def test_one_plain_line_per_scan_stage_outside_a_terminal(data, tmp_path):
    cache = tmp_path / "cache"
    res = _run_cli(data, cache)
    assert res.exit_code == 1, res.output  # s_bad failed
    got = _lines(res.stdout)
    assert {k: m["status"] for k, m in got.items()} == {
        ("render", "s0"): "computed",
        ("fit-flame", "s0"): "computed",
        ("render", "s1"): "computed",
        ("fit-flame", "s1"): "computed",
        ("render", "s_bad"): "failed:E103",  # its fit-flame is blocked: not run, no line
    }
    assert got["fit-flame", "s1"]["f"] == "implausible,lmk_rms_high"
    assert all(m["f"] is None for k, m in got.items() if k != ("fit-flame", "s1"))
    assert not _lines(res.stderr)  # stdout only
    # in the order the runner receives them (manifest order, each scan's stages in order)
    order = [(m["stage"], m["scan"]) for m in map(LINE.match, res.stdout.splitlines()) if m]
    assert order == [("render", "s0"), ("fit-flame", "s0"), ("render", "s1"), ("fit-flame", "s1"),
                     ("render", "s_bad")]  # fmt: skip
    # the lines come before the run summary
    assert res.stdout.index("render s_bad") < res.stdout.index("render: computed 2")

    again = _run_cli(data, cache)
    got = _lines(again.stdout)
    assert got["render", "s0"]["status"] == "cached" and got["fit-flame", "s1"]["status"] == "cached"
    assert got["fit-flame", "s1"]["f"] == "implausible,lmk_rms_high"  # read back from the cache


def test_heartbeat_while_a_stage_runs(data, tmp_path, monkeypatch):
    monkeypatch.setattr(plain, "HEARTBEAT_S", 0.01)
    monkeypatch.setitem(globals(), "SLEEP_S", 0.3)
    res = _run_cli(data, tmp_path / "cache")
    beats = [ln for ln in res.stdout.splitlines() if ln.startswith("... ")]
    assert beats, res.stdout
    pat = re.compile(r"^\.\.\. render (\d)/3, fit-flame (\d)/3 done, 1 scan running, \d+ s elapsed$")
    assert all(pat.match(b) for b in beats), beats
    # counts only grow, and the first beat comes while s0's render still runs
    counts = [tuple(int(x) for x in pat.match(b).groups()) for b in beats]
    assert counts == sorted(counts) and counts[0] == (0, 0)
    assert not any(ln.startswith("... ") for ln in res.stderr.splitlines())


def test_terminal_keeps_the_bars_and_prints_no_plain_line(data, tmp_path):
    buf = io.StringIO()
    progress = stage_progress(Console(file=buf, force_terminal=True, width=120))
    assert isinstance(progress, Progress)
    m = read_manifest(data / "manifest.csv")
    with progress:
        runner.run_pipeline(["render", "fit-flame"], load_config(None), m, tmp_path / "cache",
                            executor=InProcess(), rows=runner.select_rows(m), keep_going=True,
                            progress=progress)  # fmt: skip
    text = buf.getvalue()
    assert "render" in text and "3/3" in text  # the bars drew
    assert "s0" not in text and "computed" not in text and not text.lstrip().startswith("...")
    assert isinstance(stage_progress(Console(file=io.StringIO())), PlainProgress)  # not a terminal


def test_heartbeat_line_without_worker_slots():
    out = io.StringIO()
    p = PlainProgress(lambda: out)
    t = p.add_task("render", total=4, rate="", slots=None, left=4)
    assert p.heartbeat() == "... render 0/4 done, 0 s elapsed"  # no running count known (Ray)
    p.update(t, advance=1, left=0)
    assert p.heartbeat() is None and out.getvalue() == "... render 0/4 done, 0 s elapsed\n"
    q = PlainProgress(lambda: out)
    t = q.add_task("render", total=4, rate="", slots=2, left=4)
    assert q.heartbeat() == "... render 0/4 done, 2 scans running, 0 s elapsed"
    q.update(t, left=1)  # the last scan: fewer running than the pool's workers
    assert q.heartbeat() == "... render 0/4 done, 1 scan running, 0 s elapsed"
