"""The one console and progress helpers (rich)."""

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from headprep.pipeline.progress import PlainProgress

CONSOLE = Console(width=120, stderr=False)
ERR_CONSOLE = Console(width=120, stderr=True)


def stage_progress(console: Console = CONSOLE) -> Progress | PlainProgress:
    """Progress of the stage commands: rich bars on a terminal; elsewhere (a batch job's
    log, a pipe) :class:`~headprep.pipeline.progress.PlainProgress`: one plain line per finished
    scan-stage and a heartbeat line, on the same stream (stdout for :data:`CONSOLE`)."""
    if not console.is_terminal:
        return PlainProgress(lambda: console.file)
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[rate]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        transient=False,
    )


def note(text: str, style: str = "yellow") -> None:
    """One line on stderr, never wrapped (notices such as the stand-in FLAME line)."""
    ERR_CONSOLE.print(text, style=style, soft_wrap=True, markup=False, highlight=False)


def flame_note(flame_cfg, name: str | None = None) -> None:
    """The stand-in notice (:func:`headprep.flame.config.standin_notice`) when ``flame_cfg``
    selects the stand-in; nothing for the real files."""
    if getattr(flame_cfg, "source", None) == "standin":
        from headprep.flame.config import standin_notice  # (no torch: the coordinator prints it)

        note(standin_notice(flame_cfg, name))
