"""The per-scan parts of the run report: the one-row-per-scan table (the page's first
screen) and each scan's section (labelled QA pictures, fit numbers, evaluation rows).

Table columns: scan id, unit and its source, landmarks valid (n/68), the fit-flame errors
(landmark RMS, scan-to-model median / p90 on the face, face coverage; red beyond the
config's ``fit_flame`` bounds), the errors against the ground truth where it is known (the
demo), the evaluation's FLAME Chamfer on the face where ``headprep evaluate`` ran, flags
and status. Flagged rows carry ``class="flagged"`` and a ⚑, failed rows ``class="failed"``
and a ✖; a click on a header sorts (:data:`headprep.report.html.SORT_JS`).
"""

from __future__ import annotations

from pathlib import Path

from headprep.imaging.qa import CYAN, GREEN, RED, YELLOW
from headprep.report.collect import (
    FIT_BOUNDS,
    MIN_VALID_LMK,
    N_LMK,
    ScanInfo,
    chip_state,
    fit_cell_bad,
)
from headprep.report.html import Images, chip, esc, num, table

FLAG_MARK, FAIL_MARK = "\u2691", "\u2716"  # ⚑ flagged fit, ✖ failed stage
STATUS_RANK = {"failed": 0, "flagged": 1, "warn": 2, "ok": 3}  # sort key of the status column
# (ScanInfo.truth key, header, unit, tooltip)
TRUTH_COLUMNS = (
    ("fit_face_median_mm", "face med", "mm", "fitted FLAME face vertices vs the true ones: median"),
    ("fit_face_p95_mm", "face p95", "mm", "fitted FLAME face vertices vs the true ones: 95th percentile"),
    ("lmk_inner51_median_pct_iod", "lmk inner", "% IOD", "inner 51 landmarks vs the true ones: median"),
    (
        "lmk_jaw_median_pct_iod",
        "lmk jaw",
        "% IOD",
        "the valid ones of the 17 jaw landmarks vs the true ones: median",
    ),
)
FIT_HEADS = {  # FIT_BOUNDS key -> (header, unit, tooltip)
    "lmk_rms_mm": ("lmk RMS", "mm", "fit-flame: RMS of the landmark residuals, mm"),
    "s2m_median_mm": ("s2m med", "mm", "fit-flame: scan-to-FLAME distance on the face, median, mm"),
    "s2m_p90_mm": ("s2m p90", "mm", "fit-flame: scan-to-FLAME distance on the face, 90th percentile, mm"),
    "face_coverage": ("face cov.", "", "fit-flame: share of FLAME face vertices with a scan point near"),
}  # fmt: skip


def _header(heads: list[tuple[str, str, str, str]]) -> str:
    """Two header rows: the groups (colspan over equal neighbours), then one ``<th>`` per
    column (name, unit under it, tooltip); the sort script binds the last row."""
    groups: list[list] = []
    for g, *_ in heads:
        if groups and groups[-1][0] == g:
            groups[-1][1] += 1
        else:
            groups.append([g, 1])
    top = "".join(
        f'<th colspan="{n}" class="group">{esc(g)}</th>' if n > 1 else f'<th class="group">{esc(g)}</th>'
        for g, n in groups
    )
    cols = "".join(
        f'<th title="{esc(t)}">{esc(h)}' + (f'<br><span class="unit">{esc(u)}</span>' if u else "") + "</th>"
        for _, h, u, t in heads
    )
    return f"<thead><tr>{top}</tr><tr>{cols}</tr></thead>"


def _rgb(c) -> str:
    return f"rgb({c[0]},{c[1]},{c[2]})"


def unit_text(s: ScanInfo) -> str:
    """``mm (declared)``; ``cm (snapped; declared mm)`` when the unit found is not the declared one."""
    differs = s.unit_declared and s.unit_declared != s.unit
    return f"{s.unit} ({s.unit_source}" + (f"; declared {s.unit_declared})" if differs else ")")


def scan_state(s: ScanInfo) -> tuple[str, str]:
    """(kind, text) of a scan's status cell: kind is failed / flagged / warn / ok."""
    if s.failures:
        stage, f = next(iter(s.failures.items()))
        return "failed", f"failed at {stage} [{f.get('code')}]"
    if s.flags:
        return "flagged", "flagged fit"
    incomplete = [st for st, v in s.status.items() if v != "ok"]
    if incomplete:
        return "warn", "incomplete: " + ", ".join(f"{st} {s.status[st]}" for st in incomplete)
    if s.problems or s.warnings:
        return "warn", f"ok, {len(s.problems) + len(s.warnings)} notes"
    return "ok", "ok"


def _cell(text: str, key: object, cls: str = "") -> str:
    """A ``<td>`` with sort key ``data-v`` (empty for missing values)."""
    k = "" if key is None or (isinstance(key, float) and key != key) else key
    c = f' class="{cls}"' if cls else ""
    return f'<td{c} data-v="{esc(k)}">{text}</td>'


def scan_table(scans: list[ScanInfo], cfg, evaluation: dict) -> str:
    """The sortable one-row-per-scan table (see the module docstring)."""
    truth_cols = [c for c in TRUTH_COLUMNS if any(c[0] in s.truth for s in scans)]
    chamfer = _flame_chamfer(evaluation)
    heads = [
        ("", "", "", "⚑ flagged fit, ✖ failed stage"),
        ("", "scan", "", "scan id: click to go to its section"),
        ("", "unit", "", "the scan's unit and where it came from (declared / snapped / estimated)"),
        ("landmarks", "valid", f"of {N_LMK}", "landmarks stage: fused 3D landmarks valid"),
    ]
    heads += [("fit-flame", *FIT_HEADS[k]) for k, *_ in FIT_BOUNDS]
    heads += [("errors against the truth (demo)", h, u, t) for _, h, u, t in truth_cols]
    if chamfer:
        heads.append(("evaluate", "Chamfer face", "mm", "headprep evaluate: FLAME fit vs scan, face, mm"))
    heads += [("", "flags", "", "fit-flame flags"), ("", "status", "", "worst state over the stages")]
    body = []
    for s in scans:
        kind, text = scan_state(s)
        mark = FAIL_MARK if kind == "failed" else (FLAG_MARK if kind == "flagged" else "")
        unit_cls = "" if s.unit_source == "declared" else "warn"
        lm, fit = s.outputs.get("landmarks"), s.outputs.get("fit-flame")
        n_valid = lm.get("n_valid") if lm else None
        cells = [
            _cell(mark, STATUS_RANK[kind], "mark"),
            _cell(f'<a href="#scan-{esc(s.scan_id)}">{esc(s.scan_id)}</a>', s.scan_id),
            _cell(esc(unit_text(s)), s.unit_source, f"nowrap {unit_cls}".strip()),
            _cell("--" if lm is None else f"{n_valid}/{N_LMK}", n_valid, _lmk_cls(n_valid)),
        ]
        for key, *_ in FIT_BOUNDS:
            v = None if fit is None else fit.get(key)
            cls = "num bad" if fit is not None and fit_cell_bad(fit, cfg, key) else "num"
            cells.append(_cell(num(v, 3 if key == "face_coverage" else 2), v, cls))
        cells += [_cell(num(s.truth.get(k)), s.truth.get(k), "num") for k, *_ in truth_cols]
        if chamfer:
            v = chamfer.get(s.scan_id)
            cells.append(_cell(num(v), v, "num"))
        flags = ", ".join(s.flags)
        cells.append(_cell(esc(flags) or "none", flags, "warn" if flags else ""))
        cells.append(_cell(esc(text), STATUS_RANK[kind], "bad" if kind == "failed" else ""))
        cls = {"failed": "failed", "flagged": "flagged", "warn": "warn"}.get(kind, "")
        body.append((f'<tr class="{cls}">' if cls else "<tr>") + "".join(cells) + "</tr>")
    n_fail = sum(scan_state(s)[0] == "failed" for s in scans)
    n_flag = sum(scan_state(s)[0] == "flagged" for s in scans)
    note = (
        f"<p class=meta>{len(scans)} scans: {n_fail} failed ({FAIL_MARK}), {n_flag} flagged "
        f"({FLAG_MARK}); problems first; click a header to sort; red cells lie beyond the "
        "config's fit_flame bounds"
        + ("; truth columns: the demo's ground truth (as report.txt)" if truth_cols else "")
        + "</p>"
    )
    return (
        f'<h2 id="scans">Scans</h2>{note}<table class="sortable" id="scan-table">{_header(heads)}'
        f"<tbody>{''.join(body)}</tbody></table>"
    )


def _lmk_cls(n_valid) -> str:
    return "num bad" if isinstance(n_valid, int) and n_valid < MIN_VALID_LMK else "num"


def _flame_chamfer(evaluation: dict) -> dict[str, float]:
    """scan id -> the evaluation's FLAME face Chamfer in mm (empty without evaluation)."""
    from headprep.infer.metrics import EvalFrame

    fr, out = EvalFrame(), {}
    for r in evaluation.get("per_scan", []):
        v = (r.get("face") or {}).get("chamfer")
        if r.get("method") == "FLAME" and v is not None:
            out[r["scan_id"]] = fr.to_mm(v)
    return out


# ---------------------------------------------------------------------------- scan sections


def _legend(items: list[tuple[str, str, str]]) -> str:
    """``<ul class=legend>`` of (swatch kind "dot"/"frame", css colour, text)."""
    li = "".join(
        f'<li><span class="sw {k}" style="{"border-color" if k == "frame" else "background"}:{c}">'
        f"</span>{esc(t)}</li>"
        for k, c, t in items
    )
    return f'<ul class="legend">{li}</ul>'


def _nums(pairs: list[tuple[str, str]]) -> str:
    return '<p class="nums">' + " · ".join(f"{esc(k)} <b>{v}</b>" for k, v in pairs) + "</p>"


def _landmarks_figure(s: ScanInfo, images: Images) -> str:
    from headprep.stages.landmarks import BLUE, MAGENTA, ORANGE

    lm = s.outputs["landmarks"]
    views = lm.get("view_names", [])
    iod = lm.get("inter_ocular")
    n_geo = lm.get("n_geometry_boxes")
    nums = [
        ("valid", f"{lm.get('n_valid')}/{N_LMK}"),
        ("contour valid", f"{lm.get('n_valid_contour', '-')}/17"),
        ("68 points in", f"{lm.get('n_detected')}/{len(views)} views"),
        ("boxes from geometry", f"{n_geo if n_geo is not None else '-'}"),
        ("images", esc(lm.get("image_kind"))),
        ("inter-ocular", f"{num(iod, 1)} {esc(s.unit)}"),
    ]
    legend = _legend(
        [
            ("dot", _rgb(YELLOW), "predictor point (dlib, 2D, this view)"),
            ("dot", _rgb(ORANGE), "predictor contour point"),
            ("dot", _rgb(CYAN), "fused 3D landmark, re-projected into this view"),
            ("dot", _rgb(MAGENTA), "fused contour point (valid)"),
            ("frame", _rgb(GREEN), "view used (the detector's box)"),
            ("frame", _rgb(BLUE), "view used (box from the 3D landmarks)"),
            ("frame", _rgb(ORANGE), "points found, none used"),
            ("frame", _rgb(RED), "no face found"),
        ]
    )
    caption = (
        f"{s.scan_id} · landmark sheet: one tile per rendered view ({', '.join(views)}); under each "
        "tile its view, s = detector score (geom box: the box came from the 3D landmarks), used = "
        "landmarks it gave the fused point, r = median 2D residual of the fused points in this view"
    )
    path = s.entries["landmarks"].path / "qa_landmarks.png"
    return images.tag(path, caption, f"{s.scan_id}_qa_landmarks.png", extra_html=_nums(nums) + legend)


def _fit_figure(s: ScanInfo, images: Images, cfg) -> str:
    fit = s.outputs["fit-flame"]
    nums = []
    for key, _, _, label in FIT_BOUNDS:
        v = num(fit.get(key), 3 if key == "face_coverage" else 2) + ("" if key == "face_coverage" else " mm")
        nums.append((label, f'<span class="err">{v}</span>' if fit_cell_bad(fit, cfg, key) else v))
    nums.append(("flags", esc(", ".join(s.flags)) or "none"))
    caption = (
        f"{s.scan_id} · fit: rows front (from +z) and side (from the subject's left); columns: scan "
        "samples (grey) | fitted FLAME (blue) | overlay, the nearer surface wins | scan-to-FLAME "
        "distance, 0 (dark blue) to 5 mm (red), grey = points the fit left out (hair, shoulders, mouth)"
    )
    path = s.entries["fit-flame"].path / "qa_fit.png"
    return images.tag(path, caption, f"{s.scan_id}_qa_fit.png", extra_html=_nums(nums))


def _sample_figure(s: ScanInfo, images: Images) -> str:
    smp = s.outputs.get("sample") or {}
    nums = [
        ("near-surface points", f"{smp.get('n_near_face')} face + {smp.get('n_near_rest')} rest"),
        ("colours", esc(smp.get("color_source"))),
        ("inside test", esc(smp.get("inside_test"))),
    ]
    caption = (
        f"{s.scan_id} · sample preview: row 1 the RGB training views (yaw) and the winding-number slice "
        "through the root joint (face to the right; white outside, dark inside, red line = inside "
        "threshold); row 2 the normal maps and the near-surface points within 0.02 of that plane "
        "(red inside, blue outside)"
    )
    path = s.entries["sample"].path / "qa_sample.png"
    return images.tag(path, caption, f"{s.scan_id}_qa_sample.png", "wide", extra_html=_nums(nums))


def _render_figure(s: ScanInfo, images: Images) -> str:
    r = s.outputs["render"]
    nums = [
        ("up / forward", f"{esc(r.get('up'))} / {esc(r.get('forward'))} ({esc(r.get('axes_source'))})"),
        ("backend", esc(r.get("backend"))),
        ("colours", esc(r.get("color_source"))),
        ("mesh", f"{r.get('n_vertices')} vertices, {r.get('n_faces')} faces"),
    ]
    caption = (
        f"{s.scan_id} · render sheet (what the landmark detector was given): one column per view "
        f"({', '.join(r.get('view_names', []))}); top row lit, bottom row unlit"
    )
    path = s.entries["render"].path / "qa_render.png"
    return images.tag(path, caption, f"{s.scan_id}_qa_render.png", "wide", extra_html=_nums(nums))


def qa_figures(s: ScanInfo, stages: list[str], images: Images, cfg) -> list[str]:
    """The scan's labelled QA pictures; a scan whose landmarks did not come out shows its
    render sheet (the views the detector saw)."""
    ok = lambda st: st in stages and s.status.get(st) == "ok" and s.entries.get(st) is not None  # noqa: E731
    figs = []
    if ok("render") and not ok("landmarks"):
        figs.append(_render_figure(s, images))
    if ok("landmarks"):
        figs.append(_landmarks_figure(s, images))
    if ok("fit-flame"):
        figs.append(_fit_figure(s, images, cfg))
    if ok("sample"):
        figs.append(_sample_figure(s, images))
    return figs


def coded(f: dict) -> str:
    """``[code] message`` in red, then the hint."""
    return (
        f'<span class="err">[{esc(f.get("code"))}] {esc(f.get("message"))}</span> '
        f'<span class="hint">hint: {esc(f.get("hint"))}</span>'
    )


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
            recon / sid / "posed_front.png",
            f"{sid} · fit-scan: model fitted to this scan",
            f"{sid}_fitscan.png",
        )
    return tab, pic


def _fit_details(s: ScanInfo, cfg) -> str:
    fit = s.outputs["fit-flame"]
    cells = []
    for key, *_ in FIT_BOUNDS:
        cls = "num bad" if fit_cell_bad(fit, cfg, key) else "num"
        cells.append(f'<td class="{cls}">{num(fit.get(key), 3 if key == "face_coverage" else 2)}</td>')
    plaus = '<td class="bad">no</td>' if not fit.get("plausible", True) else "<td>yes</td>"
    flags = ", ".join(fit.get("flags", [])) or "none"
    flag_cls = "bad" if not fit.get("plausible", True) else ("warn" if s.flags else "")
    cells += [plaus, f'<td class="{flag_cls}">{esc(flags)}</td>', f"<td>{esc(fit.get('unit_source'))}</td>"]
    cells.append('<td class="bad">flagged</td>' if s.flags else "<td>clean</td>")
    heads = ["lmk RMS mm", "s2m median mm", "s2m p90 mm", "face coverage", "plausible", "flags",
             "fit scale", "fit"]  # fmt: skip
    return table(heads, [cells], ["flagged" if s.flags else ""])


def scan_section(s: ScanInfo, stages: list[str], images: Images, cfg, evaluation: dict) -> str:
    """One scan: stage chips, failures and notes, the labelled QA pictures, then the fit
    numbers and the scan's evaluation rows."""
    chips = "".join(chip(f"{st}: {chip_state(s, st)}", chip_state(s, st)) for st in stages)
    unit = "unit " + esc(unit_text(s))
    if s.unit_to_m:
        unit += f", {s.unit_to_m:.4g} m per unit"
    out = [
        f'<div class="scan {s.level}" id="scan-{esc(s.scan_id)}"><h3>{esc(s.scan_id)} '
        f'<span class="meta">{unit}</span></h3><div>{chips}</div>'
    ]
    out += [f"<p>{esc(stage)} failed: {coded(f)}</p>" for stage, f in s.failures.items()]
    if s.problems or s.warnings:
        out.append("<ul>" + "".join(f"<li>{esc(p)}</li>" for p in s.problems + s.warnings) + "</ul>")
    rows = [r for r in evaluation.get("per_scan", []) if r.get("scan_id") == s.scan_id]
    recon = Path(evaluation["recon_dir"]) if evaluation.get("recon_dir") else None
    eval_table, fit_scan_pic = _scan_eval(rows, recon, images, s.scan_id)
    out.append('<div class="qarow">' + "".join(qa_figures(s, stages, images, cfg)) + fit_scan_pic + "</div>")
    if s.outputs.get("fit-flame") is not None:
        out.append(_fit_details(s, cfg))
    out.append(eval_table + "</div>")
    return "".join(out)
