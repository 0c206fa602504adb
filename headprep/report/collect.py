"""What the run report knows about each scan: stage states, outputs, quality problems, and
(for demo scans) the errors against the ground truth.

Outputs are found with the config's exact cache keys (as ``headprep status``), or with
``latest=True`` each scan's newest output of any key.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

from headprep.artifacts import read_json
from headprep.cache import Cache, Entry
from headprep.errors import HeadprepError
from headprep.report.html import num

LOG = logging.getLogger("headprep")
N_LMK = 68
MIN_VALID_LMK = 51  # fewer valid landmarks than this is a problem (the inner 51 carry the fit)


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
    unit: str = "m"  # the scan's unit (landmarks output, else the manifest row)
    unit_source: str = "declared"  # "declared" | "snapped" | "estimated" (landmarks output)
    unit_to_m: float | None = None  # metres per scan unit, when the landmarks output says
    unit_declared: str = ""  # the manifest's unit, when the landmarks output records it
    truth: dict[str, float] = field(default_factory=dict)  # demo scans: errors against the truth


def read_or_none(path: Path) -> dict | None:
    try:
        return read_json(path)
    except (OSError, ValueError):
        return None


def collect_scan(cfg, manifest, cache: Cache, row, stages: list[str], latest: bool) -> ScanInfo:
    """Stage states, outputs and problems of one scan."""
    from headprep.pipeline.outputs import config_keys, find_outputs
    from headprep.pipeline.runner import output_flags

    info = ScanInfo(row.scan_id, unit=row.unit)
    keys: dict[str, str] | None = None
    if not latest:
        try:
            keys = config_keys(row, stages, cfg, manifest.root)
        except HeadprepError as exc:
            for s in stages:
                info.status[s] = "failed"
            info.failures[stages[0]] = exc.to_dict()
            info.level = "bad"
            return info
    entries = find_outputs(cache, row.scan_id, stages, keys)
    for s in stages:
        entry = entries[s]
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
            info.outputs[s] = read_or_none(entry.path / "output.json") or {}
            meta = read_or_none(entry.path / "meta.json") or {}
            info.warnings += [f"{s}: {w}" for w in meta.get("warnings", [])]
            if s == "fit-flame":
                info.flags = output_flags(s, info.outputs[s])
                info.flame = meta.get("flame")
        elif upstream_bad:
            info.status[s] = "blocked"
        else:
            info.status[s] = "stale" if cache.latest(s, row.scan_id) else "missing"
    _read_unit(info)
    _judge(info, cfg)
    return info


def _read_unit(info: ScanInfo) -> None:
    """The unit, its source and metres per unit as the landmarks stage found them: its
    ``output.json`` record ``unit_choice`` (``unit``, ``m_per_unit``, ``source``,
    ``declared``), or flat ``unit`` / ``unit_source`` / ``unit_to_m`` fields, where that
    version of the stage writes them; otherwise the manifest row's unit, "declared"."""
    lm = info.outputs.get("landmarks") or {}
    uc = lm.get("unit_choice") if isinstance(lm.get("unit_choice"), dict) else {}
    info.unit = str(uc.get("unit") or lm.get("unit") or info.unit)
    info.unit_source = str(uc.get("source") or lm.get("unit_source") or "declared")
    info.unit_declared = str(uc.get("declared") or "")
    u2m = uc.get("m_per_unit", lm.get("unit_to_m", lm.get("m_per_unit")))
    info.unit_to_m = float(u2m) if isinstance(u2m, int | float) and u2m == u2m else None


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
    if lm is not None and lm.get("n_valid", N_LMK) < MIN_VALID_LMK:
        info.problems.append(f"landmarks: only {lm.get('n_valid')} of {N_LMK} points valid")
    if info.failures or (fit is not None and (not fit.get("plausible", True) or info.problems)):
        info.level = "bad"
    elif info.problems or (fit or {}).get("flags") or info.warnings or "stale" in info.status.values():
        info.level = "warn"


def chip_state(s: ScanInfo, stage: str) -> str:
    """The state a scan's stage chip shows: its status, but "flagged" for a flagged fit."""
    state = s.status.get(stage, "missing")
    return "flagged" if stage == "fit-flame" and state == "ok" and s.flags else state


# ---------------------------------------------------------------------------- ground truth

TRUTH_DIR = "ground_truth"  # demo data: <manifest folder>/ground_truth/<scan_id>.npz


def add_truth_errors(cfg, info: ScanInfo, truth_dir: Path) -> None:
    """Fill ``info.truth`` with the demo's errors against the ground truth (the numbers
    ``headprep demo`` writes to ``report.txt``), when ``truth_dir/<scan_id>.npz`` exists and
    the landmarks / fit-flame outputs are there. The measures are the demo's own
    (:func:`headprep.demo.run.landmark_errors`, :func:`headprep.demo.run.fit_errors`).

    Only the arrays they need are read (``artifact.npz`` holds each Output's arrays under
    their field names) and the scalars of ``output.json``, not the whole Output: a report
    still reads outputs that an older version of a stage wrote."""
    path = Path(truth_dir) / f"{info.scan_id}.npz"
    if not path.is_file():
        return
    from types import SimpleNamespace

    from headprep.artifacts import load_npz
    from headprep.demo.run import fit_errors, landmark_errors

    try:
        gt = load_npz(path)
        lm = info.entries.get("landmarks")
        if info.status.get("landmarks") == "ok" and lm is not None:
            arrays = load_npz(lm.path / "artifact.npz")
            info.truth.update(landmark_errors(arrays["lmk3d"], gt["landmarks3d"], arrays["valid"]))
        fit = info.entries.get("fit-flame")
        if info.status.get("fit-flame") == "ok" and fit is not None:
            arrays = load_npz(fit.path / "artifact.npz")
            out = SimpleNamespace(**{**info.outputs["fit-flame"], **arrays})
            info.truth.update(fit_errors(out, gt, cfg))
    except (OSError, ValueError, KeyError, TypeError, HeadprepError) as exc:  # the page goes on
        LOG.warning("report: no errors against the truth for %s (%s)", info.scan_id, exc)
