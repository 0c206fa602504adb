"""``headprep report``: one self-contained HTML page for a run, for people doing data work.

The page, top to bottom:

0. **FLAME notice**: when the seeded stand-in model made the fits (the config's
   ``flame.source``, or the ``flame`` record of a fit's ``meta.json``), a banner says so.
1. **Scans** (the first screen): one row per scan, sortable (:mod:`headprep.report.scans`):
   id, unit and its source, landmarks valid, fit errors, errors against the ground truth
   where it is known (demo scans: ``<manifest folder>/ground_truth/<id>.npz``), flags and
   status; flagged and failed rows are marked.
2. **Problems**: every failed stage of every scan (code, message, hint, traceback folded)
   and every fit that is implausible or flagged, linked to the scan's section.
3. **Scan details**: per scan its stage chips, failures, notes, and the labelled QA
   pictures (landmark sheet with its colour legend, fit panel, sample preview; a scan whose
   landmarks did not come out shows its render sheet), then its fit numbers and evaluation
   rows. Scans with problems come first; ``max_scans`` caps the sections (the table lists all).
4. **Training**: the newest run folder under ``--runs`` (or that folder itself): config
   name, dataset, checkpoints, the ``metrics.csv`` curves (inline SVG) and any PNGs under
   the folder (generated / animated samples).
5. **Evaluation**: Table 2 of ``headprep evaluate`` (``<cache>/evaluation/evaluation.json``
   by default) with its units.
6. **Run details**: per stage how many scans are ok / flagged / failed / blocked / stale /
   missing, and the newest ``<cache>/runs/*.json`` summary.

Outputs are found with the config's exact cache keys (as ``headprep status``), or with
``latest=True`` each scan's newest output of any key. Pictures are embedded (JPEG,
base64) or, with ``images="copy"``, copied to ``<page>_files/`` next to the page. The page
needs no external asset (the table sort is a small inline script).

Error code: E761 the cache folder does not exist.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

from headprep.cache import Cache
from headprep.errors import HeadprepError
from headprep.report.collect import (  # noqa: F401 (re-exported: the report's data model)
    FIT_BOUNDS,
    TRUTH_DIR,
    ScanInfo,
    add_truth_errors,
    chip_state,
    collect_scan,
    fit_cell_bad,
)
from headprep.report.collect import read_or_none as _read
from headprep.report.html import CSS, SORT_JS, Images, esc, num, table
from headprep.report.scans import coded, scan_section, scan_table
from headprep.report.training import training_section

LOG = logging.getLogger("headprep")


# ---------------------------------------------------------------------------- sections


def _flame_notice(cfg, scans: list[ScanInfo]) -> str:
    """A banner when the seeded stand-in FLAME made (or, by the config, makes) the fits."""
    names = sorted({s.flame.get("name") for s in scans if s.flame and s.flame.get("source") == "standin"})
    if cfg.flame.source != "standin" and not names:
        return ""
    from headprep.flame.config import standin_notice

    name = ", ".join(str(n) for n in names) or f"standin-seed{cfg.flame.standin_seed}"
    text = standin_notice(cfg.flame, name).removeprefix("note: ")
    return f'<p class="notice" id="flame-notice"><b>Stand-in FLAME.</b> {esc(text)}</p>'


def _problems_section(scans: list[ScanInfo]) -> str:
    rows, classes = [], []
    for s in scans:
        for stage, f in s.failures.items():
            tb = f.get("traceback")
            tb_html = f"<details><summary>traceback</summary><pre>{esc(tb)}</pre></details>" if tb else ""
            link = f'<a href="#scan-{esc(s.scan_id)}">{esc(s.scan_id)}</a>'
            msg = f'<span class="err">{esc(f.get("message"))}</span>{tb_html}'
            rows.append(
                [
                    link,
                    esc(stage),
                    f"<b>{esc(f.get('code'))}</b>",
                    msg,
                    f'<span class="hint">{esc(f.get("hint"))}</span>',
                ]
            )
            classes.append("bad")
        fit = s.outputs.get("fit-flame") or {}
        if s.problems or fit.get("flags"):
            text = "; ".join(s.problems + [f"flag: {x}" for x in fit.get("flags", [])])
            link = f'<a href="#scan-{esc(s.scan_id)}">{esc(s.scan_id)}</a>'
            rows.append([link, "fit-flame", "quality", esc(text), "check the scan's QA pictures below"])
            classes.append("bad" if s.level == "bad" else "warn")
    if not rows:
        return "<h2>Problems</h2><p>None: every scan passed every stage that ran, no fit is flagged.</p>"
    return "<h2>Problems</h2>" + table(["scan", "stage", "code", "what happened", "next step"], rows, classes)


def _status_section(scans: list[ScanInfo], stages: list[str]) -> str:
    kinds = ("ok", "flagged", "failed", "blocked", "stale", "missing")
    rows, classes = [], []
    for st in stages:
        counts = {k: sum(chip_state(s, st) == k for s in scans) for k in kinds}
        rows.append([esc(st), *(f'<td class="num">{counts[k]}</td>' for k in kinds)])
        classes.append(
            "bad"
            if counts["failed"]
            else ("warn" if counts["blocked"] or counts["stale"] or counts["flagged"] else "")
        )
    return f"<h2>Stage status ({len(scans)} scans)</h2>" + table(["stage", *kinds], rows, classes)


def _run_summary_section(cache_root: Path) -> str:
    runs = sorted((cache_root / "runs").glob("*.json"), key=lambda p: p.stat().st_mtime)
    if not runs:
        return "<h2>Latest run</h2><p>No run summary in <code>runs/</code> yet.</p>"
    data = _read(runs[-1]) or {}
    rows, classes, fails = [], [], []
    for s in data.get("stages", []):
        rows.append(
            [
                esc(s.get("stage")),
                *(
                    f'<td class="num">{v}</td>'
                    for v in (
                        s.get("computed"),
                        s.get("cached"),
                        len(s.get("failed", [])),
                        len(s.get("blocked", [])),
                        len(s.get("flagged", {})),
                    )
                ),
                f'<td class="num">{num(s.get("wall_s"), 1)}</td>',
            ]
        )
        classes.append("bad" if s.get("failed") else ("warn" if s.get("blocked") or s.get("flagged") else ""))
        fails += [
            f"<li>{esc(s.get('stage'))} / {esc(f.get('scan_id'))}: {coded(f)}</li>"
            for f in s.get("failed", [])
        ]
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(runs[-1].stat().st_mtime))
    head = (
        f"<h2>Latest run</h2><p class=meta><code>{esc(runs[-1])}</code>, config "
        f"{esc(data.get('config'))}, {when} ({len(runs)} run summaries)</p>"
    )
    body = table(["stage", "computed", "cached", "failed", "blocked", "flagged", "wall s"], rows, classes)
    return head + body + (f"<ul>{''.join(fails)}</ul>" if fails else "")


def _evaluation_section(eval_json: Path | None, hint_cmd: str) -> str:
    data = _read(eval_json) if eval_json else None
    if not data:
        return f"<h2>Evaluation</h2><p>Not run yet: <code>{esc(hint_cmd)}</code></p>"
    rows = data.get("paper_rows", [])
    body = table(
        ["Region", "Method", "Ch. (x10^-2)", "F-Score %", "Color"], [[esc(c) for c in r] for r in rows]
    )
    units = "".join(f"<li><b>{esc(k)}</b>: {esc(v)}</li>" for k, v in data.get("units", {}).items())
    n = ", ".join(f"{esc(k)}: {v} scans" for k, v in data.get("n_scans", {}).items())
    notes = "".join(f"<li>{esc(x)}</li>" for x in data.get("notes", []))
    notes += "".join(
        f"<li>skipped {esc(s['scan_id'])} ({esc(s['method'])}): {esc(s['reason'])}</li>"
        for s in data.get("skipped", [])
    )
    head = f"<h2>Evaluation (paper Table 2)</h2><p class=meta><code>{esc(eval_json)}</code>; {n}</p>"
    return f"{head}{body}<ul>{units}{notes}</ul>"


def build_report(
    cfg,
    manifest,
    cache_root: Path,
    rows,
    out_html: Path,
    *,
    runs_dir: Path | None = None,
    eval_json: Path | None = None,
    images: str = "embed",
    latest: bool = False,
    max_scans: int = 200,
    truth_dir: Path | None = None,
) -> dict:
    """Write the report page; returns counts (scans, problems, images, bytes).

    ``truth_dir`` holds ``<scan_id>.npz`` ground truth (default: ``ground_truth/`` beside
    the manifest, where ``headprep demo`` writes it); scans with one get truth columns."""
    from headprep.stages import built_stages

    cache_root, out_html = Path(cache_root), Path(out_html)
    if not cache_root.is_dir():
        raise HeadprepError(
            "E761", f"cache folder {cache_root} does not exist", "run 'headprep run' first or pass --cache"
        )
    stages = built_stages()
    cache = Cache(cache_root)
    scans = [collect_scan(cfg, manifest, cache, r, stages, latest) for r in rows]
    img = Images(images, out_html)
    eval_json = eval_json or cache_root / "evaluation" / "evaluation.json"
    evaluation = (_read(eval_json) if eval_json.is_file() else None) or {}
    if truth_dir is None and getattr(manifest, "path", None):
        truth_dir = Path(manifest.path).parent / TRUTH_DIR
    if truth_dir is not None and Path(truth_dir).is_dir():
        for s in scans:
            add_truth_errors(cfg, s, Path(truth_dir))
    order = sorted(scans, key=lambda s: ({"bad": 0, "warn": 1, "ok": 2}[s.level], s.scan_id))
    n_bad = sum(s.level == "bad" for s in scans)
    n_warn = sum(s.level == "warn" for s in scans)
    n_flagged = sum(bool(s.flags) for s in scans)
    hint = f"headprep evaluate --manifest {getattr(manifest, 'path', '')} --cache {cache_root}"
    bad = f"<span class=err>{n_bad} with problems</span>" if n_bad else "0 with problems"
    body = [
        f"<h1>headprep report</h1><p class=meta>{time.strftime('%Y-%m-%d %H:%M:%S')} · manifest "
        f"<code>{esc(getattr(manifest, 'path', ''))}</code> · cache <code>{esc(cache_root)}</code> · config "
        f"{esc(cfg.name)} · {len(scans)} scans, {bad}, {n_warn} with warnings, {n_flagged} flagged "
        f"fits · outputs by {'latest' if latest else 'exact config keys'}</p>",
        _flame_notice(cfg, scans),
        scan_table(order, cfg, evaluation),
        _problems_section(order),
        f"<h2>Scan details ({min(len(order), max_scans)} of {len(order)} shown, problems first)</h2>",
        *(scan_section(s, stages, img, cfg, evaluation) for s in order[:max_scans]),
        training_section(runs_dir, img),
        _evaluation_section(eval_json, hint),
        _status_section(scans, stages),
        _run_summary_section(cache_root),
    ]
    page = (
        '<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>headprep report</title>'
        f"<style>{CSS}</style></head><body><main>{''.join(body)}</main><script>{SORT_JS}</script>"
        "</body></html>"
    )
    out_html.parent.mkdir(parents=True, exist_ok=True)
    out_html.write_text(page, encoding="utf-8")
    summary = {"scans": len(scans), "with_problems": n_bad, "with_warnings": n_warn, "images": img.count,
               "bytes": len(page.encode())}  # fmt: skip
    LOG.debug("report %s: %s", out_html, json.dumps(summary))
    return summary
