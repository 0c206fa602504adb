"""Find a scan's outputs of some stages in the cache: the one lookup every reader uses
(training data, ``fit-scan``, ``evaluate``, the report, ``export ganhead``, the demo).

Two ways, as ``headprep status`` and ``--latest`` have them:

- by the config's keys (:func:`config_keys`: the keys ``headprep run`` gives the stages with
  that config, :func:`headprep.pipeline.runner.stage_keys`), found with :meth:`Cache.lookup`;
- ``keys=None``: each stage's newest verified entry of any key (:meth:`Cache.latest`).

Either way every entry is verified (a corrupt one is moved aside and counts as missing);
:func:`require_outputs` makes a missing one a coded error, :func:`load_outputs` loads them.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from headprep.cache import Cache, Entry, load_output
from headprep.errors import CacheError
from headprep.pipeline.config import PipelineConfig
from headprep.pipeline.runner import stage_keys
from headprep.scan.manifest import ScanRow
from headprep.stages import get_spec


def config_keys(row: ScanRow, stages: Iterable[str], cfg: PipelineConfig, root: Path) -> dict[str, str]:
    """stage -> the key ``cfg`` gives it for this scan (upstream stages asked for once)."""
    stages = list(stages)
    keys: dict[str, str] = {}
    for s in reversed(stages):  # the last stage's keys usually hold all the others
        if s not in keys:
            keys.update(stage_keys(s, row, cfg, root))
    return {s: keys[s] for s in stages}


def find_outputs(
    cache: Cache, scan_id: str, stages: Iterable[str], keys: dict[str, str] | None = None
) -> dict[str, Entry | None]:
    """stage -> the scan's verified entry under ``keys[stage]`` (or, with ``keys`` None, its
    newest of any key), None where there is none."""
    if keys is None:
        return {s: cache.latest(s, scan_id) for s in stages}
    return {s: cache.lookup(s, scan_id, keys[s]) for s in stages}


def require_outputs(
    cache: Cache, scan_id: str, stages: Iterable[str], keys: dict[str, str] | None = None
) -> dict[str, Entry]:
    """:func:`find_outputs` where each must be there: E202 when the entry under the key was
    corrupt (moved aside), E201 when there is none."""
    stages = list(stages)
    if keys is not None:
        return {s: cache.require(s, scan_id, keys[s]) for s in stages}
    entries = find_outputs(cache, scan_id, stages)
    missing = [s for s, e in entries.items() if e is None]
    if missing:
        raise CacheError(
            "E201",
            f"no {missing[0]!r} output for scan {scan_id!r} in {cache.root}",
            f"run 'headprep run --until {stages[-1]}'",
        )
    return entries


def load_outputs(entries: dict[str, Entry]) -> dict:
    """stage -> its loaded Output (E202 for one that cannot be loaded: :func:`load_output`)."""
    return {s: load_output(e, get_spec(s).output_cls) for s, e in entries.items()}


def outputs_key(entries: dict[str, Entry]) -> str:
    """One string naming the entries (``stage:key;...``): what a dataset built on them hashes."""
    return ";".join(f"{s}:{e.key}" for s, e in entries.items())
