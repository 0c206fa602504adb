"""Plain progress lines for runs outside a terminal (a Slurm log, a pipe, CI).

On a terminal the stage commands show rich bars (:func:`headprep.pipeline.console.stage_progress`).
Those draw nothing when stdout is not a terminal, so a batch job's log stayed empty until
the run summary. There :class:`PlainProgress` takes their place and writes plain lines to
**stdout** (where the bars and the run summary go), each flushed at once:

- one line per finished scan-stage, as the runner receives it::

      <stage> <scan_id> <seconds>s <status> [flagged:<flag>,<flag>...]

  with status ``computed``, ``cached`` or ``failed:<code>``, and the output's quality flags
  (:func:`headprep.pipeline.runner.output_flags`, fit-flame only) when it has any, e.g.
  ``fit-flame S012 41.3s computed flagged:implausible,lmk_rms_high``. The seconds are the
  stage's own time in its worker (0.0 for a stage whose worker died);
- every :data:`HEARTBEAT_S` seconds while scans are still to come, one heartbeat line::

      ... render 12/40, landmarks 11/40 done, 3 scans running, 95 s elapsed

  with, per stage, the scan-stages finished (any status) of all scans; the number running
  is the executor's worker slots capped by the scans not yet finished (left out for an
  executor that does not say how many it runs at once, such as Ray).

Results reach the runner in manifest order (:mod:`headprep.pipeline.executors`), so a scan that
finished early is printed when the scans before it have finished.
"""

from __future__ import annotations

import threading
import time
from typing import IO

HEARTBEAT_S = 30.0  # seconds between heartbeat lines; read at every wait (tests shorten it)


class PlainProgress:
    """The part of ``rich.progress.Progress`` the runner uses (``add_task``, ``update``, a
    context manager), printing the lines of the module docstring instead of bars.

    The runner also calls :meth:`task_result` with each :class:`headprep.pipeline.runner.TaskResult`
    and passes two fields to ``add_task`` / ``update``: ``slots`` (how many scans the
    executor runs at once, or None) and ``left`` (scans not yet received). A rich
    ``Progress`` keeps such fields unused.

    Args:
        file: a callable returning the stream to write to, looked up at every line (so a
            swapped ``sys.stdout``, as in tests, is honoured).
    """

    def __init__(self, file) -> None:
        self._file = file
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._tasks: dict[int, dict] = {}  # task id -> {"stage", "total", "slots", "left"}
        self._done: dict[str, int] = {}  # stage -> scan-stages finished
        self._t0 = time.perf_counter()

    # -- the rich.progress.Progress subset
    def add_task(self, description: str, total: float | None = None, **fields) -> int:
        with self._lock:
            tid = len(self._tasks)
            self._tasks[tid] = {
                "stage": description,
                "total": int(total or 0),
                "slots": fields.get("slots"),
                "left": int(fields.get("left", total or 0)),
            }
            self._done.setdefault(description, 0)
            return tid

    def update(self, task_id: int, *, advance: float | None = None, **fields) -> None:
        with self._lock:
            task = self._tasks[task_id]
            for name in ("slots", "left"):
                if name in fields:
                    task[name] = fields[name]

    def __enter__(self) -> PlainProgress:
        self._t0 = time.perf_counter()
        self._stop.clear()
        self._thread = threading.Thread(target=self._heartbeats, name="headprep-heartbeat", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None

    # -- lines
    def task_result(self, res) -> None:
        """The line of one finished scan-stage (a :class:`headprep.pipeline.runner.TaskResult`)."""
        status = res.status
        if status == "failed":
            status = f"failed:{(res.error or {}).get('code', 'E699')}"
        line = f"{res.stage} {res.scan_id} {res.seconds:.1f}s {status}"
        if res.flags:
            line += " flagged:" + ",".join(str(f).replace(" ", "_") for f in res.flags)
        with self._lock:
            self._done[res.stage] = self._done.get(res.stage, 0) + 1
            self._write(line)

    def heartbeat(self) -> str | None:
        """Write the heartbeat line now, if scans are still to come; returns it (or None)."""
        with self._lock:
            tasks = list(self._tasks.values())
            left = max((t["left"] for t in tasks), default=0)
            if left <= 0:
                return None
            counts = ", ".join(f"{t['stage']} {self._done.get(t['stage'], 0)}/{t['total']}" for t in tasks)
            slots = next((t["slots"] for t in tasks if t["slots"]), None)
            n = min(int(slots), left) if slots else 0
            running = f", {n} scan{'' if n == 1 else 's'} running" if slots else ""
            elapsed = time.perf_counter() - self._t0
            line = f"... {counts} done{running}, {elapsed:.0f} s elapsed"
            self._write(line)
            return line

    def _heartbeats(self) -> None:
        while not self._stop.wait(HEARTBEAT_S):
            try:
                self.heartbeat()
            except (OSError, ValueError):  # the stream closed under us: stop quietly
                return

    def _write(self, line: str) -> None:
        out: IO[str] = self._file()
        out.write(line + "\n")
        out.flush()
