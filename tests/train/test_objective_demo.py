"""Both objectives train the tiny preset on the demo, and their loss terms differ only where
the switch table says (issue 17 item 1).

A 2-scan demo set (:func:`headprep.demo.build.build_demo`) goes through the pipeline to
``skin-targets`` (``pipelines/demo.toml``). Then, with ``pipelines/train_tiny.toml`` on the
cache: stage 1 for 20 steps (the first 10 are the bone-loss epoch) under ``paper`` and under
``reference-code``; stage 2 for 4 steps under both objectives from the *paper* stage-1
checkpoint (so that the first step sees the same weights and batch), and under
``reference-code`` from its own stage-1 checkpoint (the whole reference-code recipe).

Every step's loss dict is recorded. At the first step of each pair (same initialisation,
same batch) the terms that no switch touches are bitwise equal, and the ones that differ
are all named by the table; every recorded value is finite. The first- and last-step terms
are printed (``-s``) for the record (benchmarks/RESULTS.md, "Objectives on the demo").
"""

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from headprep.demo.build import build_demo
from headprep.model.ganhead import GANHead
from headprep.model.ganhead_full import GANHeadFull
from headprep.train.data_sources import run_from_config
from headprep.train.run_config import load_train_config

REPO = Path(__file__).resolve().parents[2]
# the loss-dict keys each stage's switches may move (the table's rows), plus the total
STAGE1_MOVED = {"loss", "occ", "flame", "bone_occ", "bone_w", "frac_flame"}  # frac_flame: the FLAME near mask
STAGE2_MOVED = {"loss", "rgb_2d", "normal_2d", "color_3d", "normal_3d"}
STAGE1_STEPS, STAGE2_STEPS = 20, 4


@pytest.fixture(scope="module")
def demo_cache(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo2")
    manifest = build_demo(out, n_scans=2, seed=0)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYOPENGL_PLATFORM": "osmesa"}
    cmd = [sys.executable, "-m", "headprep", "run", "--manifest", str(manifest)]
    cmd += ["--cache", str(out / "cache"), "--config", "pipelines/demo.toml", "--until", "skin-targets"]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return manifest, out / "cache"


def _cfg(demo_cache, runs: Path, objective: str, stage: int):
    manifest, cache = demo_cache
    return load_train_config(
        REPO / "pipelines" / "train_tiny.toml",
        [
            "data.source=cache",
            f"data.manifest={manifest}",
            f"data.cache_dir={cache}",
            f"data.pipeline={REPO / 'pipelines' / 'demo.toml'}",
            f"runs_dir={runs}",
            f"train.objective={objective}",
            f"stage2.objective={objective}",
            f"train.stage={stage}",
            f"train.max_steps={STAGE1_STEPS}",
            f"stage2.max_steps={STAGE2_STEPS}",
            "train.progress=false",
            "train.log_every=1",
            "stage2.log_every=1",
        ],
    )


def _recorded(monkeypatch, cls: type):
    """Record every loss dict ``cls.get_loss_dict`` returns (as floats)."""
    rows = []
    inner = cls.get_loss_dict

    def wrapper(*a, **k):
        out = inner(*a, **k)
        rows.append({key: float(v.detach()) for key, v in out.items()})
        return out

    monkeypatch.setattr(cls, "get_loss_dict", wrapper)
    return rows


def _compare(a: dict, b: dict, moved: set[str]) -> set[str]:
    assert a.keys() == b.keys()
    differ = {k for k in a if a[k] != b[k]}
    assert differ <= moved, f"terms no switch touches differ: {differ - moved}"
    return differ


def _print(title: str, rows: dict[str, list[dict]]) -> None:
    print(f"\n{title}")
    for obj, rs in rows.items():
        for label, r in (("first", rs[0]), ("last", rs[-1])):
            print(f"  {obj:28s} {label:5s} " + "  ".join(f"{k} {r[k]:.6g}" for k in sorted(r)))


@pytest.mark.slow
def test_both_objectives_train_on_the_demo(demo_cache, tmp_path, monkeypatch):
    rec1 = _recorded(monkeypatch, GANHead)
    rec2 = _recorded(monkeypatch, GANHeadFull)
    s1, ckpt = {}, {}
    for obj in ("paper", "reference-code"):
        n0 = len(rec1)
        res = run_from_config(_cfg(demo_cache, tmp_path / obj, obj, 1))
        assert res.step == STAGE1_STEPS
        s1[obj], ckpt[obj] = rec1[n0:], res.last_checkpoint
    s2 = {}
    runs2 = (
        ("paper", "paper"),
        ("reference-code", "paper"),
        ("reference-code, own stage 1", "reference-code"),
    )
    for obj, start in runs2:
        n0 = len(rec2)
        objective = obj.split(",")[0]
        res = run_from_config(_cfg(demo_cache, tmp_path / f"s2-{obj}", objective, 2), resume=ckpt[start])
        assert res.step == STAGE2_STEPS and res.stage == 2
        s2[obj] = rec2[n0:]
    for rows in (*s1.values(), *s2.values()):
        assert all(math.isfinite(v) for r in rows for v in r.values())
    _print("stage 1 (tiny, 2 demo scans)", s1)
    _print("stage 2 (tiny, 2 demo scans)", s2)
    d1 = _compare(s1["paper"][0], s1["reference-code"][0], STAGE1_MOVED)
    d2 = _compare(s2["paper"][0], s2["reference-code"][0], STAGE2_MOVED)
    print(f"first step, paper vs reference-code: stage 1 differs in {sorted(d1)}, stage 2 in {sorted(d2)}")
    for k in sorted(d1):
        print(f"  stage 1 {k}: {s1['paper'][0][k]:.6g} vs {s1['reference-code'][0][k]:.6g}")
    for k in sorted(d2):
        print(f"  stage 2 {k}: {s2['paper'][0][k]:.6g} vs {s2['reference-code'][0][k]:.6g}")
    # At initialisation D is the identity and C's weights are uniform, so the bone terms (and,
    # with every root converged, the occupancy term) agree at the first step; the unit tests
    # (test_train_objective.py) exercise each rule on a perturbed model. The image terms always
    # move (the view covers less than the whole image), and the runs drift apart afterwards.
    assert "loss" in d1 and {"rgb_2d", "normal_2d", "loss"} <= d2
    assert s1["paper"][-1]["loss"] != s1["reference-code"][-1]["loss"]
