"""Run folders and the metrics CSV of a training run (the loop, :mod:`headprep.train.loop`, writes them).

A run folder ``<runs_dir>/<YYYYmmdd-HHMMSS>/`` holds ``config.toml`` (the resolved run
config), ``dataset.json`` (the dataset key and the scan ids in latent-code order),
``metrics.csv`` (one row every ``log_every`` steps) and ``checkpoints/``.
"""

import csv
import time
from pathlib import Path

from headprep.artifacts import write_json
from headprep.train.run_config import dump_toml


def make_run_dir(runs_dir: str | Path, now: float | None = None) -> Path:
    """A new ``<runs_dir>/<timestamp>[-k]/`` folder (created)."""
    root = Path(runs_dir)
    root.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(now))
    for k in range(1000):
        d = root / (stamp if k == 0 else f"{stamp}-{k}")
        try:
            d.mkdir()
            return d
        except FileExistsError:
            continue
    raise FileExistsError(f"no free run folder name under {root}")


def write_run_header(run_dir: Path, run_config: dict, dataset_key: str, scan_ids: list[str]) -> None:
    """``config.toml`` and ``dataset.json`` of a run."""
    (run_dir / "config.toml").write_text(dump_toml(run_config))
    write_json(run_dir / "dataset.json", {"dataset_key": dataset_key, "scan_ids": list(scan_ids)})


def metric_fields(loss_keys: tuple[str, ...]) -> tuple[str, ...]:
    """The metrics CSV's columns for a model whose loss dict has ``loss_keys``."""
    return ("step", "epoch", "steps_per_s", *loss_keys, "time")


class MetricsLog:
    """Append-only CSV of step metrics (columns ``fields``, or the existing file's header;
    terms a step does not have, such as the bone losses after the first epochs, are left empty)."""

    def __init__(self, path: Path, fields: tuple[str, ...]) -> None:
        self.path = path
        self.fields: list[str] | None = None
        if path.is_file() and path.stat().st_size:
            with path.open() as fh:
                self.fields = next(csv.reader(fh), None)
        self._default = list(fields)

    def write(self, row: dict) -> None:
        new = self.fields is None
        if new:
            self.fields = self._default
        with self.path.open("a", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=self.fields, extrasaction="ignore", restval="")
            if new:
                w.writeheader()
            w.writerow(row)

    def truncate_after(self, step: int) -> None:
        """Drop rows past ``step`` (a resumed run rewrites them)."""
        if self.fields is None:
            return
        with self.path.open() as fh:
            rows = [r for r in csv.DictReader(fh) if int(r["step"]) <= step]
        with self.path.open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=self.fields, extrasaction="ignore", restval="")
            w.writeheader()
            w.writerows(rows)
