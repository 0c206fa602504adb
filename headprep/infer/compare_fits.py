"""``headprep evaluate --compare-fits``: per-scan vertex distances between the imported
FLAME fits (``headprep import ganhead-fits``, :mod:`headprep.export.import_fits`) and headprep's own.

Both fits share FLAME's topology, so vertex ``i`` of one is compared with vertex ``i`` of
the other. The imported mesh is carried into the scan frame with its own
``T_scan_to_flame`` and from there into the **own fit's FLAME frame** (metres) with the own
fit's; distances are reported in **millimetres of that frame** (metric when the own fit's
unit is right): mean, median, 95th percentile and maximum over all vertices, and the mean
over the FLAME ``face`` region. ``scale_ratio`` is the imported fit's FLAME-metres-per-scan-
unit over the own fit's (1 when both agree on the unit and size).

Which entries: the own fit under the config's key with ``fit_import.source = "fit"``; the
imported one under the import key when ``fit_import.dir`` is set, else the scan's newest
imported entry in the cache (so ``headprep evaluate --compare-fits`` needs no more than the
cache the import wrote into). With ``latest`` the own fit is the scan's newest entry that
was not imported. Scans lacking either are listed as skipped. E751 when no scan has both.

Outputs: ``compare_fits.json`` (settings, per-scan rows, skipped) and ``compare_fits.csv``.
"""

from __future__ import annotations

import csv
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from headprep.artifacts import read_json, write_json
from headprep.cache import META, Cache, Entry, load_output
from headprep.errors import HeadprepError
from headprep.geometry.frames import apply

FIELDS = ("mean_mm", "median_mm", "p95_mm", "max_mm", "face_mean_mm", "scale_ratio")


@dataclass(frozen=True)
class FitDistance:
    """Vertex distances of one scan's imported fit to its own fit (mm, own FLAME frame)."""

    scan_id: str
    n_vertices: int
    mean_mm: float
    median_mm: float
    p95_mm: float
    max_mm: float
    face_mean_mm: float  # NaN without a FLAME face mask
    scale_ratio: float  # imported / own FLAME metres per scan unit
    own_key: str
    imported_key: str
    imported_frame: str  # the scan frame the import used (beside | manifest)


@dataclass
class CompareResult:
    rows: list[FitDistance] = field(default_factory=list)
    skipped: list[dict] = field(default_factory=list)  # scan_id, reason


def fit_distance(own, imported, face_vertices: np.ndarray | None = None) -> dict[str, float]:
    """Per-vertex distances between two fit-flame Outputs of one scan (module docstring)."""
    v_imp = apply(np.asarray(own.T_scan_to_flame, np.float64), imported.vertices_in_scan())
    d = np.linalg.norm(v_imp - np.asarray(own.vertices, np.float64), axis=1) * 1000.0
    face = (
        float(d[face_vertices].mean()) if face_vertices is not None and len(face_vertices) else float("nan")
    )
    return {
        "n_vertices": len(d),
        "mean_mm": float(d.mean()),
        "median_mm": float(np.median(d)),
        "p95_mm": float(np.percentile(d, 95)),
        "max_mm": float(d.max()),
        "face_mean_mm": face,
        "scale_ratio": float(imported.scale / own.scale),
    }


def _entries(cfg, manifest, cache: Cache, row, latest: bool) -> tuple[Entry | None, Entry | None]:
    from headprep.export.import_fits import with_import
    from headprep.pipeline.runner import stage_keys

    root = manifest.root
    if latest:
        own = cache.latest("fit-flame", row.scan_id, where=lambda meta: "imported" not in meta)
    else:
        key = stage_keys("fit-flame", row, with_import(cfg, source="fit"), root)["fit-flame"]
        own = cache.lookup("fit-flame", row.scan_id, key)
    if cfg.fit_import.dir:
        key = stage_keys("fit-flame", row, with_import(cfg), root)["fit-flame"]
        imp = cache.lookup("fit-flame", row.scan_id, key)
    else:
        imp = cache.latest("fit-flame", row.scan_id, where=lambda meta: "imported" in meta)
    return own, imp


def compare_fits(cfg, manifest, cache_root: Path, rows, *, latest: bool = False, flame=None) -> CompareResult:
    """Compare the imported and own fits of every scan of ``rows`` (module docstring)."""
    from headprep.stages.fit_flame import Output

    if flame is None:
        from headprep.flame.source import get_flame

        flame = get_flame(cfg.flame)
    face = flame.region_vertices("face")
    cache = Cache(cache_root)
    res = CompareResult()
    for row in rows:
        try:
            own, imp = _entries(cfg, manifest, cache, row, latest)
        except HeadprepError as exc:
            res.skipped.append({"scan_id": row.scan_id, "reason": str(exc)})
            continue
        if own is None or imp is None:
            what = " and ".join(n for n, e in (("own", own), ("imported", imp)) if e is None)
            res.skipped.append({"scan_id": row.scan_id, "reason": f"no {what} fit-flame entry"})
            continue
        d = fit_distance(load_output(own, Output), load_output(imp, Output), face)
        frame = read_json(imp.path / META)["imported"].get("scan_frame", "")
        res.rows.append(
            FitDistance(row.scan_id, **d, own_key=own.key, imported_key=imp.key, imported_frame=frame)
        )
    if not res.rows:
        raise HeadprepError(
            "E751",
            f"no scan of the manifest has both an own and an imported fit-flame entry in {cache_root} "
            f"({len(rows)} scans looked at)",
            "run 'headprep fit-flame' (own fits) and 'headprep import ganhead-fits DIR' on the same cache",
        )
    return res


def write_comparison(res: CompareResult, out_dir: Path) -> dict[str, Path]:
    """``compare_fits.json`` and ``compare_fits.csv`` in ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"json": out_dir / "compare_fits.json", "csv": out_dir / "compare_fits.csv"}
    safe = lambda v: None if isinstance(v, float) and not np.isfinite(v) else v  # noqa: E731
    write_json(
        paths["json"],
        {
            "units": "mm in the own fit's FLAME frame; vertex i against vertex i (same FLAME topology)",
            "per_scan": [{k: safe(v) for k, v in asdict(r).items()} for r in res.rows],
            "skipped": res.skipped,
        },
    )
    with paths["csv"].open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["scan_id", "n_vertices", *FIELDS, "imported_frame", "own_key", "imported_key"])
        for r in res.rows:
            vals = [f"{getattr(r, k):.6g}" for k in FIELDS]
            w.writerow(
                [r.scan_id, r.n_vertices, *vals, r.imported_frame, r.own_key[:16], r.imported_key[:16]]
            )
    return paths


def print_comparison(console, res: CompareResult) -> None:
    """One row per scan, then the skipped scans."""
    from rich.table import Table

    t = Table(
        "scan",
        "mean mm",
        "median mm",
        "p95 mm",
        "max mm",
        "face mean mm",
        "scale ratio",
        "frame",
        title="Imported vs own FLAME fits: vertex distances (mm, own fit's FLAME frame)",
    )
    for r in res.rows:
        t.add_row(r.scan_id, *(f"{getattr(r, k):.3g}" for k in FIELDS), r.imported_frame)
    console.print(t)
    for s in res.skipped:
        console.print(f"[yellow]skipped {s['scan_id']}: {s['reason']}[/yellow]")


def run_compare(cfg, manifest, cache_root: Path, rows, out_dir: Path, latest: bool, console) -> None:
    """``headprep evaluate --compare-fits``: compare, write the files, print the table."""
    res = compare_fits(cfg, manifest, cache_root, rows, latest=latest)
    paths = write_comparison(res, out_dir)
    print_comparison(console, res)
    console.print(f"wrote {paths['json']}, {paths['csv']}")
