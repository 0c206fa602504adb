"""``headprep demo``: build the demo data set, run every built stage, measure against truth.

The demo scans carry their true FLAME parameters, mesh and landmarks
(``ground_truth/<id>.npz``), so each stage's error is printed next to its summary.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from headprep.cache import Cache
from headprep.geometry.frames import apply
from headprep.pipeline.config import load_config
from headprep.pipeline.executors import make_executor
from headprep.pipeline.outputs import config_keys, find_outputs, load_outputs
from headprep.pipeline.runner import run_pipeline, select_rows
from headprep.report.text import print_summary
from headprep.scan.manifest import read_manifest
from headprep.stages import built_stages

PRESET = Path(__file__).resolve().parents[2] / "pipelines" / "demo.toml"


def run_demo(
    out: Path,
    n_scans: int,
    seed: int,
    workers: int,
    build_only: bool,
    console: Console,
    model: bool = True,
    train_steps: int = 400,
    stage2_steps: int = 100,
    resolution: int = 256,
    fit_steps: int = 300,
    overwrite: bool = False,
) -> int:
    """Build the demo data, run every stage, then (``model``) the GANHead half: stage-1 and
    stage-2 training (tiny config), generate, animate, fit-scan on the held-out scan,
    evaluate and the HTML report. ``resolution`` (marching-cubes cells per axis of generate,
    animate and fit-scan) and ``fit_steps`` (fit-scan Adam steps) shorten it for tests.
    ``out`` must be new, empty or an earlier demo's folder unless ``overwrite`` (E905).
    Returns the exit code."""
    from headprep.demo.build import build_demo

    out = Path(out)
    cfg = load_config(PRESET if PRESET.is_file() else None)
    if not build_only:
        from headprep.pipeline.console import flame_note

        flame_note(cfg.flame)  # the demo uses the stand-in on purpose; it still says so
    console.rule("demo data")
    build_demo(out, n_scans=n_scans, seed=seed, overwrite=overwrite)
    held_out = _hold_out_last(out / "manifest.csv")
    console.print(
        f"wrote {n_scans} scans, manifest and ground truth to {out} "
        + (
            "(the last scan is split 'test')"
            if held_out
            else "(fewer than 3 scans: none is held out, so the model demo skips fit-scan and evaluate)"
        )
    )
    if build_only:
        return 0
    manifest = read_manifest(out / "manifest.csv")
    rows = select_rows(manifest)
    cache_root = out / "cache"
    stages = built_stages()
    with make_executor("local", workers) as ex:
        summaries = run_pipeline(stages, cfg, manifest, cache_root, executor=ex, rows=rows, keep_going=True)
    print_summary(console, summaries)
    errors = measure(cfg, manifest, cache_root, rows, out / "ground_truth", stages)
    print_errors(console, errors)
    (out / "report.txt").write_text(_errors_text(errors))
    code = 0 if all(s.ok for s in summaries) else 1
    if model and "skin-targets" in stages:
        code = max(code, run_model_demo(out, console, (train_steps, stage2_steps), resolution, fit_steps))
    return code


def _hold_out_last(manifest_path: Path) -> bool:
    """Mark the last demo scan as the unseen test scan (trained on: the others) when there
    are at least 3; True when one was held out."""
    import dataclasses

    from headprep.scan.manifest import write_manifest

    m = read_manifest(manifest_path)
    rows = m.sorted_rows()
    held_out = len(rows) >= 3
    if held_out:
        rows[-1] = dataclasses.replace(rows[-1], split="test")
    write_manifest(rows, manifest_path)
    return held_out


def _cli(console: Console, title: str, *args: str) -> bool:
    import subprocess
    import sys

    console.rule(title)
    console.print("headprep " + " ".join(args), style="dim")
    res = subprocess.run([sys.executable, "-m", "headprep", *args])
    if res.returncode != 0:
        console.print(f"[red]{title} failed (exit {res.returncode}); stopping the demo here[/red]")
    return res.returncode == 0


def _newest_run(runs: Path, before: set[Path]) -> Path | None:
    new = [p for p in runs.glob("*") if p.is_dir() and p not in before]
    return max(new, key=lambda p: p.stat().st_mtime) if new else None


def run_model_demo(
    out: Path,
    console: Console,
    steps: tuple[int, int],
    resolution: int = 256,
    fit_steps: int = 300,
) -> int:
    """The GANHead half of the demo, through the same commands a user runs; ``steps``: the
    training steps of stage 1 and of stage 2."""
    train_steps, stage2_steps = steps
    root = Path(__file__).resolve().parents[2]
    tiny = str(root / "pipelines" / "train_tiny.toml")
    runs = out / "runs"
    runs.mkdir(exist_ok=True)
    data = [
        "--manifest",
        str(out / "manifest.csv"),
        "--cache",
        str(out / "cache"),
        "--set",
        "data.source=cache",
        "--set",
        f"data.pipeline={PRESET}",
        "--set",
        f"runs_dir={runs}",
    ]
    before = set(runs.glob("*"))
    if not _cli(
        console, "train stage 1", "train", "--config", tiny, *data, "--set", f"train.max_steps={train_steps}"
    ):
        return 1
    run1 = _newest_run(runs, before)
    before = set(runs.glob("*"))
    if not _cli(
        console,
        "train stage 2",
        "train",
        "--config",
        tiny,
        *data,
        "--set",
        "train.stage=2",
        "--set",
        f"stage2.max_steps={stage2_steps}",
        "--resume",
        str(run1 / "checkpoints" / "last.pt"),
    ):
        return 1
    run2 = _newest_run(runs, before)
    ckpt = str(run2 / "checkpoints" / "last.pt")
    rows = read_manifest(out / "manifest.csv").sorted_rows()
    train_ids = [r.scan_id for r in rows if r.split == "train"]
    has_test = any(r.split == "test" for r in rows)
    m = str(out / "manifest.csv")
    cache = str(out / "cache")
    res = ["--resolution", str(resolution)]
    # fmt: off
    steps = [
        ("generate", "generate", "--checkpoint", ckpt, "--out", str(run2 / "generated"), "--n", "2", *res),
        ("interpolate", "generate", "--checkpoint", ckpt, "--out", str(run2 / "interpolated"),
         "--interpolate", train_ids[0], train_ids[-1], "--steps", "3", *res),
        ("animate", "animate", "--checkpoint", ckpt, "--scan", train_ids[0], "--jaw", "0.25",
         "--out", str(run2 / "animated"), *res),
        ("fit-scan (held-out scan)", "fit-scan", "--checkpoint", ckpt, "--manifest", m, "--cache", cache,
         "--config", str(PRESET), "--split", "test", "--out", str(out / "fit_scan"), *res,
         "--steps", str(fit_steps)),
        ("evaluate", "evaluate", "--config", str(PRESET), "--manifest", m, "--cache", cache,
         "--recon", str(out / "fit_scan")),
        ("report", "report", "--config", str(PRESET), "--manifest", m, "--cache", cache, "--runs", str(runs),
         "--out", str(out / "report.html")),
    ]
    # fmt: on
    skip = set()
    if len(train_ids) < 2:
        skip.add("interpolate")
    if not has_test:
        skip |= {"fit-scan (held-out scan)", "evaluate"}
    if skip:
        console.print(f"skipped (too few demo scans): {', '.join(sorted(skip))}", style="yellow")
    for title, *args in steps:
        if title in skip:
            continue
        if not _cli(console, title, *args):
            return 1
    console.rule("demo done")
    console.print(f"open {out / 'report.html'} for the whole run")
    return 0


def measure(cfg, manifest, cache_root: Path, rows, truth_dir: Path, stages: list[str]) -> dict[str, dict]:
    """Per scan, each built stage's error against the ground truth."""
    cache = Cache(cache_root)
    out: dict[str, dict] = {}
    for row in rows:
        gt = dict(np.load(truth_dir / f"{row.scan_id}.npz"))
        entries = find_outputs(cache, row.scan_id, stages, config_keys(row, stages, cfg, manifest.root))
        loaded = load_outputs({s: e for s, e in entries.items() if e is not None})
        res = {}
        if "landmarks" in loaded:
            lm = loaded["landmarks"]
            res.update(landmark_errors(lm.lmk3d, gt["landmarks3d"], lm.valid))
        if "fit-flame" in loaded:
            res.update(fit_errors(loaded["fit-flame"], gt, cfg))
        out[row.scan_id] = res
    return out


def landmark_errors(pred: np.ndarray, true: np.ndarray, valid: np.ndarray | None = None) -> dict:
    """Medians over the landmarks marked ``valid`` (an invalid one is stored as 0: counting
    it would be an error of the whole head's size); NaN where none is valid."""
    iod = float(np.linalg.norm(true[36] - true[45]))
    err = np.linalg.norm(pred - true, axis=1) / iod * 100
    if valid is not None:
        err = np.where(np.asarray(valid, dtype=bool), err, np.nan)

    def med(x: np.ndarray) -> float:
        return float(np.nanmedian(x)) if np.isfinite(x).any() else float("nan")

    return {
        "lmk_inner51_median_pct_iod": med(err[17:]),
        "lmk_jaw_median_pct_iod": med(err[:17]),
        "lmk_jaw_valid": int(np.isfinite(err[:17]).sum()),
    }


def fit_errors(fit, gt: dict, cfg) -> dict:
    from headprep.flame.source import get_flame

    flame = get_flame(cfg.flame)
    T_flame_to_scan = np.linalg.inv(fit.T_scan_to_flame)
    pred = apply(T_flame_to_scan, np.asarray(fit.vertices))
    face = flame.region_vertices("face")
    face = face if len(face) else np.arange(len(pred))
    unit_mm = 1000.0 * float(np.linalg.norm(gt["T_flame_to_scan"][:3, 0])) ** -1  # scan units -> mm
    err = np.linalg.norm(pred[face] - gt["flame_vertices"][face], axis=1) * unit_mm
    return {
        "fit_face_median_mm": float(np.median(err)),
        "fit_face_p95_mm": float(np.percentile(err, 95)),
        "fit_lmk_rms_mm": float(fit.lmk_rms_mm),
        "fit_s2m_median_mm": float(fit.s2m_median_mm),
    }


def print_errors(console: Console, errors: dict[str, dict]) -> None:
    cols = sorted({k for v in errors.values() for k in v})
    if not cols:
        return
    console.rule("errors against the ground truth")
    t = Table("scan", *cols)
    for sid, v in errors.items():
        t.add_row(sid, *(_fmt(v[c]) if c in v else "-" for c in cols))
    console.print(t)


def _fmt(x) -> str:
    return str(x) if isinstance(x, int) else f"{x:.3f}"


def _errors_text(errors: dict[str, dict]) -> str:
    lines = []
    for sid, v in errors.items():
        lines.append(sid + ": " + ", ".join(f"{k}={_fmt(x)}" for k, x in sorted(v.items())))
    return "\n".join(lines) + "\n"
