"""Console summaries of runs and of ``headprep status``."""

from __future__ import annotations

from collections import Counter

from rich.console import Console
from rich.table import Table

FLAGGED_LISTED = 20  # flagged scans named in the run summary line (the rest: status --scans)


def flame_text(info: dict | None) -> str:
    """``standin-seed0 (the seeded stand-in, not FLAME)`` / ``FLAME ... (files)``."""
    if not info:
        return ""
    name = info.get("name") or f"not loaded ({info.get('error')})"
    what = "the seeded stand-in, not FLAME" if info.get("source") == "standin" else "real FLAME files"
    return f"{name} ({what})"


def flagged_text(flagged: dict[str, list[str]], listed: int = FLAGGED_LISTED) -> str:
    """``flagged N: id (reason, reason), ...`` (the first ``listed`` scans named)."""
    items = [f"{sid} ({', '.join(r)})" for sid, r in list(flagged.items())[:listed]]
    more = f", and {len(flagged) - listed} more (headprep status --scans)" if len(flagged) > listed else ""
    return f"flagged {len(flagged)}: " + ", ".join(items) + more


QA_LINES = 20  # per-scan summary lines printed per stage (all are in the run summary file)


def print_summary(console: Console, summaries) -> None:
    for s in summaries:
        console.rule(s.stage)
        if s.cached and not s.computed and not s.failed:
            console.print(f"Skipping {s.stage!r} for {s.cached} scans: nothing changed")
        flagged = getattr(s, "flagged", {}) or {}
        console.print(
            f"{s.stage}: computed {s.computed}, cached {s.cached}, failed {len(s.failed)}, "
            f"blocked {len(s.blocked)}"
            + (f", flagged {len(flagged)}" if s.stage == "fit-flame" else "")
            + f" ({s.wall_s:.1f} s over all scans)"
        )
        if getattr(s, "flame", None):
            console.print(f"  FLAME model: {flame_text(s.flame)}", highlight=False)
        if flagged:
            console.print(f"  [yellow]{flagged_text(flagged)}[/yellow]", highlight=False)
        qa = getattr(s, "qa", None) or {}
        changed = {sid: line for sid, line in qa.items() if not line.startswith("unchanged")}
        if qa:  # clean: what it changed, one line per changed scan (the first QA_LINES)
            console.print(f"  changed {len(changed)} of {len(qa)} scans", highlight=False)
            for sid, line in list(changed.items())[:QA_LINES]:
                console.print(f"  {sid}: {line}", highlight=False, markup=False)
            if len(changed) > QA_LINES:
                console.print(f"  ... {len(changed) - QA_LINES} more in <cache>/runs/", highlight=False)
        for f in s.failed:
            console.print(f"  [red]{f['scan_id']}: [{f.get('code')}] {f.get('message')}[/red]")
            if f.get("hint"):
                console.print(f"    hint: {f['hint']}")
        if s.blocked:
            console.print(f"  blocked by upstream failures: {', '.join(s.blocked)}")
        if s.not_run:
            console.print(
                f"  not run (stopped after a failure; --keep-going runs them): {', '.join(s.not_run)}"
            )
        for sid, ws in s.warnings.items():
            for w in ws:
                console.print(f"  [yellow]{sid}: {w}[/yellow]")


STATES = ("cached", "stale", "failed", "missing", "error")


def status_counts(table: dict[str, dict[str, str]]) -> Counter:
    """How many (stage, scan) cells are in each state of :data:`STATES`."""
    return Counter(v.split(":")[0] for scans in table.values() for v in scans.values())


def print_status(
    console: Console,
    table: dict[str, dict[str, str]],
    per_scan: bool = False,
    flagged: dict[str, list[str]] | None = None,
) -> None:
    """The per-stage counts, a totals line (with the flagged scans), and with ``per_scan``
    one row per scan (its state per stage and its flags)."""
    flagged = flagged or {}
    t = Table("stage", *STATES, "flagged")
    for stage, scans in table.items():
        c = Counter(v.split(":")[0] for v in scans.values())
        n_flag = sum(sid in flagged for sid in scans) if stage == "fit-flame" else 0
        t.add_row(stage, *(str(c.get(k, 0)) for k in STATES), str(n_flag) if stage == "fit-flame" else "")
    console.print(t)
    total = status_counts(table)
    console.print(
        "status: "
        + ", ".join(f"{k} {total.get(k, 0)}" for k in STATES)
        + f" (stage x scan); flagged {len(flagged)}",
        highlight=False,
    )
    if per_scan:
        stages = list(table)
        st = Table("scan", *stages, "flags")
        ids = sorted({sid for v in table.values() for sid in v})
        for sid in ids:
            flags = ", ".join(flagged.get(sid, []))
            st.add_row(sid, *(table[s].get(sid, "") for s in stages), f"flagged: {flags}" if flags else "")
        console.print(st)


def left_out_lines(left_out: list[dict], listed: int = FLAGGED_LISTED) -> list[str]:
    """What ``export ganhead`` left out and why, one line per reason: flagged fits (with
    their flags), then each split that was not asked for."""

    def ids(items: list[dict], with_reason: bool) -> str:
        names = [f"{d['scan_id']} ({d['reason']})" if with_reason else d["scan_id"] for d in items[:listed]]
        more = f", and {len(items) - listed} more" if len(items) > listed else ""
        return ", ".join(names) + more

    lines = []
    flagged = [d for d in left_out if d.get("kind") == "flagged"]
    if flagged:
        lines.append(
            f"left out {len(flagged)} flagged (--include-flagged exports them): {ids(flagged, True)}"
        )
    splits: dict[str, list[dict]] = {}
    for d in left_out:
        if d.get("kind") == "split":
            splits.setdefault(d["split"], []).append(d)
    for split, items in splits.items():
        why = "never exported" if split == "exclude" else f"--split {split} exports them"
        lines.append(f"left out {len(items)} of split {split!r} ({why}): {ids(items, False)}")
    return lines
