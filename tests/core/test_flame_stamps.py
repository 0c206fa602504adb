"""Issue 12, items 1 and 4 in the runner and the CLI: the FLAME model is named in every
FLAME-using cache entry, the run summary and a one-line notice; flagged fits are counted and
listed in the run summary and in ``status``."""

import io
import json
from dataclasses import dataclass
from pathlib import Path

import pytest
import trimesh
from rich.console import Console
from typer.testing import CliRunner

import headprep.pipeline.runner as runner
import headprep.stages as stages
from headprep.artifacts import write_json
from headprep.cli import app
from headprep.pipeline.config import load_config
from headprep.pipeline.executors import InProcess
from headprep.report.text import print_status, print_summary
from headprep.scan.manifest import read_manifest
from headprep.stages.base import StageSpec

FLAGS = {"s1": (False, ("lmk_rms_high", "betas_extreme")), "s2": (True, ("scale_estimated",))}


@dataclass(frozen=True)
class FakeFit:
    """A fit-flame stand-in with the fields the runner reads (plausible, flags)."""

    plausible: bool
    flags: tuple[str, ...]

    def save(self, d) -> None:
        write_json(Path(d) / "output.json", {"plausible": self.plausible, "flags": list(self.flags)})

    @classmethod
    def load(cls, d):
        meta = json.loads((Path(d) / "output.json").read_text())
        return cls(meta["plausible"], tuple(meta["flags"]))


def _fit(cfg, inputs, scan, *, rng, flame):
    assert flame is not None and flame.name == "standin-seed0"
    plausible, flags = FLAGS.get(scan.scan_id, (True, ()))
    return FakeFit(plausible, flags)


SPECS = {"fit-flame": StageSpec("fit-flame", "fit_flame", 1, (), True, FakeFit, _fit)}


@pytest.fixture
def data(tmp_path, monkeypatch):
    root = tmp_path / "data"
    root.mkdir()
    rows = ["scan_id,mesh,unit,up,forward"]
    for i in range(3):
        trimesh.creation.icosphere(1, radius=0.1).apply_translation([i, 0, 0]).export(root / f"s{i}.obj")
        rows.append(f"s{i},s{i}.obj,m,+y,+z")
    (root / "manifest.csv").write_text("\n".join(rows) + "\n")
    monkeypatch.setattr(runner, "get_spec", SPECS.get)
    monkeypatch.setattr(stages, "get_spec", SPECS.get)
    monkeypatch.setattr(stages, "STAGE_ORDER", ("fit-flame",))
    return root


def _run(root: Path, cache: Path):
    m = read_manifest(root / "manifest.csv")
    cfg = load_config(None)
    return runner.run_pipeline(["fit-flame"], cfg, m, cache, executor=InProcess(), rows=runner.select_rows(m))


def _text(fn, *args, **kw) -> str:
    buf = io.StringIO()
    fn(Console(file=buf, width=200), *args, **kw)
    return buf.getvalue()


def test_meta_summary_and_console_name_the_model_and_list_flagged_fits(data, tmp_path):
    cache = tmp_path / "cache"
    (summ,) = _run(data, cache)
    stamp = {"source": "standin", "name": "standin-seed0"}
    assert summ.computed == 3 and summ.flame == stamp
    assert summ.flagged == {"s1": ["implausible", "lmk_rms_high", "betas_extreme"], "s2": ["scale_estimated"]}
    for sid in ("s0", "s1", "s2"):
        (meta,) = [json.loads(p.read_text()) for p in (cache / "fit-flame" / sid).glob("*/meta.json")]
        assert meta["flame"] == stamp
    saved = json.loads(sorted((cache / "runs").glob("*.json"))[-1].read_text())
    assert saved["flame"] == stamp and saved["stages"][0]["flagged"] == summ.flagged
    text = _text(print_summary, [summ])
    assert "fit-flame: computed 3, cached 0, failed 0, blocked 0, flagged 2" in text
    assert "flagged 2: s1 (implausible, lmk_rms_high, betas_extreme), s2 (scale_estimated)" in text
    assert "FLAME model: standin-seed0 (the seeded stand-in, not FLAME)" in text
    # a second run finds them in the cache and still lists them (read from output.json)
    (again,) = _run(data, cache)
    assert again.cached == 3 and again.flagged == summ.flagged


def test_status_lists_the_flagged_fits(data, tmp_path):
    cache = tmp_path / "cache"
    _run(data, cache)
    m = read_manifest(data / "manifest.csv")
    flagged: dict = {}
    table = runner.scan_status(load_config(None), m, cache, runner.select_rows(m), ["fit-flame"], flagged)
    assert table["fit-flame"] == {"s0": "cached", "s1": "cached", "s2": "cached"}
    assert flagged == {"s1": ["implausible", "lmk_rms_high", "betas_extreme"], "s2": ["scale_estimated"]}
    text = _text(print_status, table, per_scan=True, flagged=flagged)
    assert "flagged 2" in text and "flagged: implausible, lmk_rms_high, betas_extreme" in text
    res = CliRunner().invoke(app, ["status", "--manifest", str(data / "manifest.csv"), "--cache", str(cache),
                                   "--scans", "--check"])  # fmt: skip
    assert res.exit_code == 0 and "flagged: scale_estimated" in res.output  # flagged is not failed


def test_commands_using_the_standin_say_so_once(data, tmp_path, monkeypatch):
    calls = []

    def no_run(stages_, cfg, *a, **kw):
        calls.append(list(stages_))
        return []

    monkeypatch.setattr(runner, "run_pipeline", no_run)
    base = ["--manifest", str(data / "manifest.csv"), "--cache", str(tmp_path / "cache")]
    res = CliRunner().invoke(app, ["fit-flame", *base])
    assert res.exit_code == 0 and calls == [["fit-flame"]], res.output
    lines = [ln for ln in res.output.splitlines() if "stand-in" in ln]
    assert len(lines) == 1 and "'standin-seed0'" in lines[0]
    assert "flame.dir" in lines[0] and "HEADPREP_FLAME_DIR" in lines[0] and "generic_model.pkl" in lines[0]
    # the real files asked for and missing: refused before the stages, no notice
    res = CliRunner().invoke(app, ["fit-flame", *base, "--set", "flame.source=files",
                                   "--set", f"flame.dir={tmp_path / 'none'}"])  # fmt: skip
    assert res.exit_code == 1 and "[E501]" in res.output and "stand-in" not in res.output
    assert calls == [["fit-flame"]]


def test_output_flags_of_fit_outputs():
    assert runner.output_flags("fit-flame", {"plausible": True, "flags": []}) == []
    assert runner.output_flags("fit-flame", {"plausible": False, "flags": ["s2m_p90_high"]}) == [
        "implausible",
        "s2m_p90_high",
    ]
    assert runner.output_flags("sample", {"plausible": False, "flags": ["x"]}) == []
    assert runner.output_flags("fit-flame", {"flags": [1]}) == ["1"]  # plausible missing: true
