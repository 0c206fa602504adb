"""Console summaries of runs and of ``headprep status``."""

from __future__ import annotations

from collections import Counter

from rich.console import Console
from rich.table import Table


def print_summary(console: Console, summaries) -> None:
    for s in summaries:
        console.rule(s.stage)
        if s.cached and not s.computed and not s.failed:
            console.print(f"Skipping {s.stage!r} for {s.cached} scans: nothing changed")
        console.print(
            f"{s.stage}: computed {s.computed}, cached {s.cached}, failed {len(s.failed)}, "
            f"blocked {len(s.blocked)} ({s.wall_s:.1f} s over all scans)"
        )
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


def print_status(console: Console, table: dict[str, dict[str, str]], per_scan: bool = False) -> None:
    t = Table("stage", "cached", "stale", "failed", "missing", "error")
    for stage, scans in table.items():
        c = Counter(v.split(":")[0] for v in scans.values())
        t.add_row(stage, *(str(c.get(k, 0)) for k in ("cached", "stale", "failed", "missing", "error")))
    console.print(t)
    if per_scan:
        stages = list(table)
        st = Table("scan", *stages)
        ids = sorted({sid for v in table.values() for sid in v})
        for sid in ids:
            st.add_row(sid, *(table[s].get(sid, "") for s in stages))
        console.print(st)
