"""Tables of ``headprep evaluate``: JSON, CSV and the paper-layout console table.

Files (see :func:`write_tables`):

- ``evaluation.json``: settings, units, per-method means, per-scan metrics (every
  :class:`~headprep.infer.metrics.RegionMetrics` field, frame units), skipped scans, notes.
  Not-applicable values (FLAME colour) are ``null``.
- ``evaluation.csv``: one row per method (the paper's methods), columns
  ``cd_full_e2, cd_face_e2`` (Chamfer x 10^-2 frame units, as Table 2), ``fscore_full,
  fscore_face`` (percent), ``color_full, color_face`` (x ``color_scale``; ``--`` = not
  applicable), then ``cd_full_mm, cd_face_mm``.
- ``evaluation_per_scan.csv``: the same six values per scan and method.
"""

from __future__ import annotations

import csv
import math
from dataclasses import asdict
from pathlib import Path

from headprep.artifacts import write_json
from headprep.infer.evaluate import EvalResult, columns

HEAD = ("cd_full_e2", "cd_face_e2", "fscore_full", "fscore_face", "color_full", "color_face")


def fmt(v: float | None, digits: int) -> str:
    """A table cell: ``--`` for missing / not-applicable values."""
    return "--" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def _cells(c: dict[str, float]) -> list[str]:
    return [
        fmt(100.0 * c["cd_full"], 4),
        fmt(100.0 * c["cd_face"], 4),
        fmt(c["fscore_full"], 3),
        fmt(c["fscore_face"], 3),
        fmt(c["color_full"], 4),
        fmt(c["color_face"], 4),
    ]


def paper_rows(result: EvalResult) -> list[list[str]]:
    """Table 2's layout: ``[region, method, Ch. x 10^-2, F-score, colour]`` per row."""
    out = []
    for region, label in (("full", "Full avatar"), ("face", "Face")):
        for method, m in result.means.items():
            out.append(
                [
                    label,
                    method,
                    fmt(100.0 * m[f"cd_{region}"], 3),
                    fmt(m[f"fscore_{region}"], 2),
                    fmt(m[f"color_{region}"], 3),
                ]
            )
    return out


CHAMFER_TEXT = {
    "l1": "symmetric L1 Chamfer (mean of both directions' mean distances), frame units",
    "l1_sum": "L1 Chamfer, sum of both directions' mean distances, frame units",
    "l2sq": "squared Chamfer (mean of both directions' mean squared distances), frame units squared",
    "l2sq_sum": "squared Chamfer, sum of both directions' mean squared distances, frame units squared",
}


def units(result: EvalResult) -> dict[str, str | float]:
    """What every number means (written into the JSON and shown in the report)."""
    fr, st = result.frame, result.settings
    mm = "*_mm columns in millimetres" if st.chamfer.startswith("l1") else "*_mm columns not lengths"
    return {
        "frame": fr.name,
        "units_per_metre": fr.units_per_metre,
        "switches": {
            "frame": st.frame,
            "chamfer": st.chamfer,
            "color_unit": st.color_unit,
            "face_rule": st.face_rule,
            "face_crop": st.crop_targets,
        },  # fmt: skip
        "cd": f"{CHAMFER_TEXT[st.chamfer]}; the paper and the *_e2 columns print it x 10^-2, {mm}",
        "fscore": f"percent at threshold {st.threshold} frame units = {fr.to_mm(st.threshold):.2f} mm "
        "(a point counts when d < threshold)",
        "color": f"symmetric RGB L2 distance x {st.color_scale} ({st.color_unit}; colours in [0, 1]); "
        "null / -- = not applicable (FLAME has no colour)",
        "face": f"face region rule {st.face_rule!r}; "
        + ("both sets cropped" if st.crop_targets else "region queries, neighbours in the whole other set"),
    }


def chamfer_mm(result: EvalResult, v: float) -> float:
    """A Chamfer value in millimetres (NaN for the squared variants: not a length)."""
    return result.frame.to_mm(v) if result.settings.chamfer.startswith("l1") else float("nan")


def _json_safe(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json_safe(v) for v in x]
    return x


def write_tables(result: EvalResult, out_dir: Path) -> dict[str, Path]:
    """Write ``evaluation.json``, ``evaluation.csv`` and ``evaluation_per_scan.csv`` into ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {
        "json": out_dir / "evaluation.json",
        "csv": out_dir / "evaluation.csv",
        "per_scan_csv": out_dir / "evaluation_per_scan.csv",
    }
    payload = {
        "settings": asdict(result.settings),
        "units": units(result),
        "means": result.means,
        "n_scans": result.n_scans,
        "paper_rows": paper_rows(result),
        "per_scan": result.per_scan,
        "skipped": result.skipped,
        "notes": result.notes,
        "recon_dir": result.recon_dir,
    }
    write_json(paths["json"], _json_safe(payload))
    with paths["csv"].open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["method", "n_scans", *HEAD, "cd_full_mm", "cd_face_mm"])
        for method, m in result.means.items():
            mm = [fmt(chamfer_mm(result, m["cd_full"]), 3), fmt(chamfer_mm(result, m["cd_face"]), 3)]
            w.writerow([method, result.n_scans[method], *_cells(m), *mm])
    with paths["per_scan_csv"].open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["scan_id", "method", *HEAD])
        for r in result.per_scan:
            w.writerow([r["scan_id"], r["method"], *_cells(columns(r))])
    return paths


def print_table(console, result: EvalResult) -> None:
    """The paper-layout table on a rich console, then the notes and the skipped scans."""
    from rich.table import Table

    fr, st = result.frame, result.settings
    title = (
        f"Scan fitting, {fr.name}; Chamfer {st.chamfer}; F-score at {st.threshold} = "
        f"{fr.to_mm(st.threshold):.2f} mm; colour {st.color_unit}; face {st.face_rule}"
    )
    t = Table("Region", "Method", "Ch. x1e-2 (lower)", "F-Score % (higher)", "Color (lower)", title=title)
    for row in paper_rows(result):
        t.add_row(*row)
    console.print(t)
    for method, n in result.n_scans.items():
        m = result.means[method]
        console.print(
            f"{method}: {n} scans; Chamfer full {fmt(chamfer_mm(result, m['cd_full']), 2)} mm, "
            f"face {fmt(chamfer_mm(result, m['cd_face']), 2)} mm"
        )
    for note in result.notes:
        console.print(f"[yellow]{note}[/yellow]")
    for s in result.skipped:
        console.print(f"[yellow]skipped {s['scan_id']} ({s['method']}): {s['reason']}[/yellow]")
