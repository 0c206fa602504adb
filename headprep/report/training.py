"""The training part of the run report: run folder, checkpoints, metric curves, pictures.

A run folder (``headprep.train.runlog``) holds ``config.toml``, ``dataset.json``,
``metrics.csv`` and ``checkpoints/``; generate / animate write their pictures below it.
"""

from __future__ import annotations

import csv
from pathlib import Path

from headprep.artifacts import read_json
from headprep.report.html import Images, esc, num, training_curves

CURVE_SKIP = ("step", "epoch", "time")
MAX_RUN_GROUPS = 12  # picture folders of a run shown (generate/sample_000, animate/..., ...)
PER_GROUP = 4  # pictures per folder, evenly spaced (turntable frames)


def _read(path: Path) -> dict | None:
    try:
        return read_json(path)
    except (OSError, ValueError):
        return None


def find_run_dir(runs: Path | None) -> tuple[Path | None, list[Path]]:
    """The run folder to show (``runs`` itself when it holds ``metrics.csv``, else its newest
    sub-folder that does) and all run folders found."""
    if runs is None or not Path(runs).is_dir():
        return None, []
    runs = Path(runs)
    if (runs / "metrics.csv").is_file() or (runs / "config.toml").is_file():
        return runs, [runs]
    found = sorted(
        d
        for d in runs.iterdir()
        if d.is_dir() and ((d / "metrics.csv").is_file() or (d / "config.toml").is_file())
    )
    return (found[-1] if found else None), found


def training_section(runs: Path | None, images: Images) -> str:
    """The training section's HTML for the newest run under ``runs`` (or ``runs`` itself)."""
    run, all_runs = find_run_dir(runs)
    if run is None:
        where = f"under <code>{esc(runs)}</code>" if runs else "(pass <code>--runs DIR</code>)"
        return f"<h2>Training</h2><p>No training run folder {where}.</p>"
    parts = [
        f"<h2>Training</h2><p class=meta>run folder <code>{esc(run)}</code> ({len(all_runs)} runs found)</p>"
    ]
    cfg_text = (run / "config.toml").read_text() if (run / "config.toml").is_file() else ""
    name = next((ln.split("=", 1)[1].strip() for ln in cfg_text.splitlines() if ln.startswith("name")), "?")
    name = name.strip("'\"")
    ds = _read(run / "dataset.json") or {}
    ckpts = sorted((run / "checkpoints").glob("*.pt")) if (run / "checkpoints").is_dir() else []
    ck = ", ".join(f"{esc(p.name)} ({p.stat().st_size / 1e6:.1f} MB)" for p in ckpts[-5:]) or "none"
    parts.append(
        f"<p>config <b>{esc(name)}</b>; dataset {esc(str(ds.get('dataset_key', ''))[:16])} with "
        f"{len(ds.get('scan_ids', []))} scans; checkpoints: {ck}</p>"
    )
    rows = []
    if (run / "metrics.csv").is_file():
        with (run / "metrics.csv").open() as fh:
            rows = list(csv.DictReader(fh))
    if rows:
        fields = [f for f in rows[0] if f not in CURVE_SKIP]
        parts.append(
            f"<p>{len(rows)} logged steps, last step {esc(rows[-1].get('step'))}, "
            f"loss {num(rows[-1].get('loss'), 4)}</p>"
        )
        parts.append(training_curves(rows, fields))
    else:
        parts.append('<p class="err">metrics.csv is missing or empty: the run has not logged a step.</p>')
    groups: dict[Path, list[Path]] = {}
    for p in sorted(run.rglob("*.png")):
        groups.setdefault(p.parent, []).append(p)
    if groups:
        parts.append("<h3>Generated / animated samples</h3>")
        for folder, pics in list(groups.items())[:MAX_RUN_GROUPS]:
            shown = [pics[round(k * len(pics) / PER_GROUP)] for k in range(min(PER_GROUP, len(pics)))]
            rel = folder.relative_to(run)
            figs = [images.tag(p, p.name, f"run_{rel}_{p.name}", "small", show_path=False) for p in shown]
            more = "" if len(pics) == len(shown) else f", {len(shown)} shown"
            head = f"<p><code>{esc(rel)}/</code>: {len(pics)} pictures{more}</p>"
            parts.append(head + "<div class=grid>" + "".join(figs) + "</div>")
        if len(groups) > MAX_RUN_GROUPS:
            parts.append(f"<p>... and {len(groups) - MAX_RUN_GROUPS} more folders with pictures.</p>")
    else:
        parts.append("<p>No generated or animated pictures in the run folder yet.</p>")
    return "".join(parts)
