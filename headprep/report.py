"""``headprep report``: one self-contained HTML page for a run, for people.

The page, top to bottom:

0. **FLAME notice**: when the seeded stand-in model made the fits (the config's
   ``flame.source``, or the ``flame`` record of a fit's ``meta.json``), a banner says so.
1. **Problems**: every failed stage of every scan (code, message, hint, traceback folded)
   and every fit that is implausible or flagged, linked to the scan's section.
2. **Stage status**: per stage, how many scans are ok / flagged (fit-flame) / failed /
   blocked (an upstream stage failed) / stale (outputs exist for another config or code
   version) / missing.
3. **Latest run**: the newest ``<cache>/runs/*.json`` summary (computed, cached, failed, flagged,
   blocked, wall time per stage, failures).
4. **Evaluation**: Table 2 of ``headprep evaluate`` (``<cache>/evaluation/evaluation.json``
   by default) with its units.
5. **Training**: the newest run folder under ``--runs`` (or that folder itself): config
   name, dataset, checkpoints, the ``metrics.csv`` curves (inline SVG) and any PNGs under
   the folder (generated / animated samples).
6. **Scans**: per scan its stage chips, fit errors (landmark RMS, scan-to-model median /
   p90 on the face, face coverage; red beyond the ``fit_flame`` bounds of the config),
   flags (a fit with ``plausible: false`` or any flag is *flagged*: its fit-flame chip
   reads "flagged", never a green "ok", and its fit row is marked), warnings, failures,
   and the QA pictures ``qa_landmarks.png`` (landmark sheet), ``qa_fit.png`` (fit heat
   map) and ``qa_sample.png`` (sample preview). Scans with problems come first;
   ``max_scans`` caps the sections (the problem table lists all).

Outputs are found with the config's exact cache keys (as ``headprep status``), or with
``latest=True`` each scan's newest output of any key. Pictures are embedded (JPEG,
base64) or, with ``images="copy"``, copied to ``<page>_files/`` next to the page.

Error code: E761 the cache folder does not exist.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

from headprep.artifacts import read_json
from headprep.cache import Cache, Entry
from headprep.errors import HeadprepError
from headprep.report_html import CSS, Images, chip, esc, num, table
from headprep.report_training import training_section

LOG = logging.getLogger("headprep")
QA_PICTURES = (
    ("landmarks", "qa_landmarks.png", "landmark sheet"),
    ("fit-flame", "qa_fit.png", "fit: scan / FLAME / overlay / scan-to-model heat map"),
    ("sample", "qa_sample.png", "sample preview: views, normals, occupancy slice"),
)


@dataclass
class ScanInfo:
    """What the report knows about one scan."""

    scan_id: str
    status: dict[str, str] = field(default_factory=dict)  # stage -> ok|failed|blocked|stale|missing
    failures: dict[str, dict] = field(default_factory=dict)  # stage -> failure.json / error dict
    entries: dict[str, Entry | None] = field(default_factory=dict)
    outputs: dict[str, dict] = field(default_factory=dict)  # stage -> output.json
    warnings: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)  # quality problems (fit bounds, landmarks)
    level: str = "ok"  # ok | warn | bad
    flags: list[str] = field(default_factory=list)  # runner.output_flags of the fit ([] = not flagged)
    flame: dict | None = None  # the fit entry's meta.json "flame" record ({"source", "name"})


def _read(path: Path) -> dict | None:
    try:
        return read_json(path)
    except (OSError, ValueError):
        return None


def collect_scan(cfg, manifest, cache: Cache, row, stages: list[str], latest: bool) -> ScanInfo:
    """Stage states, outputs and problems of one scan."""
    from headprep.infer.evaluate import latest_entry
    from headprep.runner import output_flags, stage_keys

    info = ScanInfo(row.scan_id)
    keys: dict[str, str] = {}
    if not latest:
        try:
            keys = stage_keys(stages[-1], row, cfg, manifest.root)
        except HeadprepError as exc:
            for s in stages:
                info.status[s] = "failed"
            info.failures[stages[0]] = exc.to_dict()
            info.level = "bad"
            return info
    for s in stages:
        entry = latest_entry(cache, s, row.scan_id) if latest else cache.lookup(s, row.scan_id, keys[s])
        fail = cache.failure(s, row.scan_id)
        if latest and fail and entry is not None:  # a failure newer than the output wins
            fail = fail if fail.get("time", 0) > (entry.path / "meta.json").stat().st_mtime else None
        elif not latest and fail and fail.get("key") != keys[s]:
            fail = None
        info.entries[s] = entry
        upstream_bad = any(info.status.get(u) in ("failed", "blocked") for u in stages[: stages.index(s)])
        if fail is not None and (entry is None or latest):
            info.status[s], info.failures[s] = "failed", fail
        elif entry is not None:
            info.status[s] = "ok"
            info.outputs[s] = _read(entry.path / "output.json") or {}
            meta = _read(entry.path / "meta.json") or {}
            info.warnings += [f"{s}: {w}" for w in meta.get("warnings", [])]
            if s == "fit-flame":
                info.flags = output_flags(s, info.outputs[s])
                info.flame = meta.get("flame")
        elif upstream_bad:
            info.status[s] = "blocked"
        else:
            info.status[s] = "stale" if latest_entry(cache, s, row.scan_id) else "missing"
    _judge(info, cfg)
    return info


FIT_BOUNDS = (  # output.json field, config bound, direction, label
    ("lmk_rms_mm", "max_lmk_rms_mm", "max", "landmark RMS"),
    ("s2m_median_mm", "max_s2m_median_mm", "max", "scan-to-model median"),
    ("s2m_p90_mm", "max_s2m_p90_mm", "max", "scan-to-model p90"),
    ("face_coverage", "min_face_coverage", "min", "face coverage"),
)


def fit_cell_bad(fit: dict, cfg, name: str) -> bool:
    """True when a fit error lies beyond the config's ``fit_flame`` bound (or is not finite)."""
    for key, bound, how, _ in FIT_BOUNDS:
        if key == name:
            v, b = fit.get(key), getattr(cfg.fit_flame, bound)
            if not isinstance(v, int | float) or v != v:
                return True
            return v > b if how == "max" else v < b
    return False


def _judge(info: ScanInfo, cfg) -> None:
    fit = info.outputs.get("fit-flame")
    if fit is not None:
        for key, bound, how, label in FIT_BOUNDS:
            if fit_cell_bad(fit, cfg, key):
                lim = getattr(cfg.fit_flame, bound)
                info.problems.append(f"fit: {label} {num(fit.get(key))} beyond the bound ({how} {lim})")
        if not fit.get("plausible", True):
            info.problems.append("fit: marked implausible by fit-flame")
    lm = info.outputs.get("landmarks")
    if lm is not None and lm.get("n_valid", 68) < 51:
        info.problems.append(f"landmarks: only {lm.get('n_valid')} of 68 points valid")
    if info.failures or (fit is not None and (not fit.get("plausible", True) or info.problems)):
        info.level = "bad"
    elif info.problems or (fit or {}).get("flags") or info.warnings or "stale" in info.status.values():
        info.level = "warn"


# ---------------------------------------------------------------------------- sections


def _flame_notice(cfg, scans: list[ScanInfo]) -> str:
    """A banner when the seeded stand-in FLAME made (or, by the config, makes) the fits."""
    names = sorted({s.flame.get("name") for s in scans if s.flame and s.flame.get("source") == "standin"})
    if cfg.flame.source != "standin" and not names:
        return ""
    from headprep.flame.source import standin_notice

    name = ", ".join(str(n) for n in names) or f"standin-seed{cfg.flame.standin_seed}"
    text = standin_notice(cfg.flame, name).removeprefix("note: ")
    return f'<p class="notice" id="flame-notice"><b>Stand-in FLAME.</b> {esc(text)}</p>'


def _coded(f: dict) -> str:
    """``[code] message`` in red, then the hint."""
    return (
        f'<span class="err">[{esc(f.get("code"))}] {esc(f.get("message"))}</span> '
        f'<span class="hint">hint: {esc(f.get("hint"))}</span>'
    )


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


def chip_state(s: ScanInfo, stage: str) -> str:
    """The state a scan's stage chip shows: its status, but "flagged" for a flagged fit."""
    state = s.status.get(stage, "missing")
    return "flagged" if stage == "fit-flame" and state == "ok" and s.flags else state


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
            f"<li>{esc(s.get('stage'))} / {esc(f.get('scan_id'))}: {_coded(f)}</li>"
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


def _scan_eval(rows: list[dict], recon: Path | None, images: Images, sid: str) -> tuple[str, str]:
    """(table of the scan's evaluation rows, fit-scan picture figure) for a scan section."""
    from headprep.infer.metrics import EvalFrame

    fr, cells = EvalFrame(), []
    mm = lambda v: None if v is None else fr.to_mm(v)  # noqa: E731 (JSON null = not applicable)
    for r in rows:
        vals = [mm(r["full"]["chamfer"]), mm(r["face"]["chamfer"])]
        vals += [r[g][k] for k in ("fscore", "color") for g in ("full", "face")]
        cells.append([esc(r["method"]), *(f'<td class="num">{num(v)}</td>' for v in vals)])
    heads = ["method", "Chamfer full mm", "face mm", "F-score full %", "face %", "colour full", "face"]
    tab = table(heads, cells) if cells else ""
    pic = ""
    if recon is not None and (recon / sid / "posed_front.png").is_file():
        pic = images.tag(
            recon / sid / "posed_front.png", "fit-scan: model fitted to this scan", f"{sid}_fitscan.png"
        )
    return tab, pic


def _scan_section(s: ScanInfo, stages: list[str], images: Images, cfg, evaluation: dict) -> str:
    chips = "".join(chip(f"{st}: {chip_state(s, st)}", chip_state(s, st)) for st in stages)
    out = [
        f'<div class="scan {s.level}" id="scan-{esc(s.scan_id)}"><h3>{esc(s.scan_id)}</h3><div>{chips}</div>'
    ]
    fit = s.outputs.get("fit-flame")
    if fit is not None:
        cells = []
        for key, *_ in FIT_BOUNDS:
            cls = "num bad" if fit_cell_bad(fit, cfg, key) else "num"
            cells.append(f'<td class="{cls}">{num(fit.get(key), 3 if key == "face_coverage" else 2)}</td>')
        plaus = '<td class="bad">no</td>' if not fit.get("plausible", True) else "<td>yes</td>"
        flags = ", ".join(fit.get("flags", [])) or "none"
        flag_cls = "bad" if not fit.get("plausible", True) else ("warn" if s.flags else "")
        cells += [
            plaus,
            f'<td class="{flag_cls}">{esc(flags)}</td>',
            f"<td>{esc(fit.get('unit_source'))}</td>",
        ]
        cells.append('<td class="bad">flagged</td>' if s.flags else "<td>clean</td>")
        heads = [
            "lmk RMS mm",
            "s2m median mm",
            "s2m p90 mm",
            "face coverage",
            "plausible",
            "flags",
            "unit",
            "fit",
        ]
        out.append(table(heads, [cells], ["flagged" if s.flags else ""]))
    lm = s.outputs.get("landmarks")
    if lm is not None:
        out.append(
            f"<p>landmarks: detected in {lm.get('n_detected')}/{len(lm.get('view_names', []))} views, "
            f"{lm.get('n_valid')}/68 points valid ({esc(lm.get('image_kind'))} images)</p>"
        )
    for stage, f in s.failures.items():
        out.append(f"<p>{esc(stage)} failed: {_coded(f)}</p>")
    if s.problems or s.warnings:
        out.append("<ul>" + "".join(f"<li>{esc(p)}</li>" for p in s.problems + s.warnings) + "</ul>")
    rows = [r for r in evaluation.get("per_scan", []) if r.get("scan_id") == s.scan_id]
    recon = Path(evaluation["recon_dir"]) if evaluation.get("recon_dir") else None
    eval_table, fit_scan_pic = _scan_eval(rows, recon, images, s.scan_id)
    out.append(eval_table)
    figs = []
    for stage, fname, caption in QA_PICTURES:
        if stage in stages and s.status.get(stage) == "ok":
            wide = "wide" if stage == "sample" else ""
            figs.append(images.tag(s.entries[stage].path / fname, caption, f"{s.scan_id}_{fname}", wide))
    out.append('<div class="qarow">' + "".join(figs) + fit_scan_pic + "</div></div>")
    return "".join(out)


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
) -> dict:
    """Write the report page; returns counts (scans, problems, images, bytes)."""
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
    order = sorted(scans, key=lambda s: ({"bad": 0, "warn": 1, "ok": 2}[s.level], s.scan_id))
    n_bad = sum(s.level == "bad" for s in scans)
    n_warn = sum(s.level == "warn" for s in scans)
    n_flagged = sum(bool(s.flags) for s in scans)
    hint = f"headprep evaluate --manifest {getattr(manifest, 'path', '')} --cache {cache_root}"
    body = [
        f"<h1>headprep report</h1><p class=meta>{time.strftime('%Y-%m-%d %H:%M:%S')} · manifest "
        f"<code>{esc(getattr(manifest, 'path', ''))}</code> · cache <code>{esc(cache_root)}</code> · config "
        f"{esc(cfg.name)} · {len(scans)} scans, <span class=err>{n_bad} with problems</span>, {n_warn} with "
        f"warnings, {n_flagged} flagged fits · outputs by {'latest' if latest else 'exact config keys'}</p>",
        _flame_notice(cfg, scans),
        _problems_section(order),
        _status_section(scans, stages),
        _run_summary_section(cache_root),
        _evaluation_section(eval_json, hint),
        training_section(runs_dir, img),
        f"<h2>Scans ({min(len(order), max_scans)} of {len(order)} shown, problems first)</h2>",
        *(_scan_section(s, stages, img, cfg, evaluation) for s in order[:max_scans]),
    ]
    page = (
        '<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>headprep report</title>'
        f"<style>{CSS}</style></head><body><main>{''.join(body)}</main></body></html>"
    )
    out_html.parent.mkdir(parents=True, exist_ok=True)
    out_html.write_text(page, encoding="utf-8")
    summary = {"scans": len(scans), "with_problems": n_bad, "with_warnings": n_warn, "images": img.count,
               "bytes": len(page.encode())}  # fmt: skip
    LOG.debug("report %s: %s", out_html, json.dumps(summary))
    return summary
