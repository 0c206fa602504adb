"""The ``headprep`` command line (Typer): one thin function per command."""

# fmt: off
import logging
import os
import time
from pathlib import Path
from typing import Annotated

import typer

from headprep.errors import HeadprepError

app = typer.Typer(add_completion=False, no_args_is_help=True, rich_markup_mode="rich",
                  help="Raw textured head scans -> FLAME fits -> GANHead training data -> a trained model.")
manifest_app = typer.Typer(no_args_is_help=True, help="Build dataset manifests (data_manifests/README.md).")
export_app = typer.Typer(no_args_is_help=True, help="Export cached artifacts in other tools' formats.")
config_app = typer.Typer(no_args_is_help=True, help="Inspect pipeline configs.")
app.add_typer(manifest_app, name="manifest")
app.add_typer(export_app, name="export")
app.add_typer(config_app, name="config")

ConfigOpt = Annotated[Path | None, typer.Option("--config", "-c", help="pipeline preset, e.g. pipelines/demo.toml")]
ManifestOpt = Annotated[Path, typer.Option("--manifest", "-m", help="manifest CSV")]
CacheOpt = Annotated[Path, typer.Option("--cache", help="cache folder")]
SetOpt = Annotated[list[str] | None, typer.Option("--set", help="override: section.key=value (repeatable)")]
WorkersOpt = Annotated[int | None, typer.Option("--workers", "-j", help="local worker processes")]
ShardOpt = Annotated[str | None, typer.Option("--shard", help="i/n: run slice i (0-based) of n")]
KeepOpt = Annotated[bool, typer.Option("--keep-going", help="continue past per-scan failures (exit 1)")]
ForceOpt = Annotated[bool, typer.Option("--force", help="recompute even when cached")]
ExecOpt = Annotated[str | None, typer.Option("--executor", help="local or ray")]
AddrOpt = Annotated[str | None, typer.Option("--address", help="Ray cluster address")]
RootOpt = Annotated[Path | None, typer.Option("--root", help="dataset root (default: the manifest's)")]
VerboseOpt = Annotated[bool, typer.Option("--verbose", "-V", help="debug logging")]
DEFAULT_CACHE = Path("headprep-cache")
# fmt: on


def _fail(exc: HeadprepError, code: int = 1):
    from headprep.console import ERR_CONSOLE

    ERR_CONSOLE.print(f"[red]{exc}[/red]", markup=True, highlight=False)
    raise typer.Exit(code=code)


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.WARNING, format="%(levelname)s %(message)s"
    )


def _parse_shard(text: str | None) -> tuple[int, int] | None:
    if not text:
        return None
    try:
        i, n = (int(x) for x in text.split("/"))
        if not 0 <= i < n:
            raise ValueError
    except ValueError:
        _fail(HeadprepError("E902", f"--shard {text!r}: expected i/n with 0 <= i < n", "e.g. --shard 0/4"), 2)
    return i, n


def _stages(opts: dict, stages: list[str]) -> None:
    """Shared body of every stage command and of ``run``."""
    from headprep.config import load_config
    from headprep.console import CONSOLE, stage_progress
    from headprep.executors import make_executor
    from headprep.manifest import read_manifest
    from headprep.report_text import print_summary
    from headprep.runner import run_pipeline, select_rows
    from headprep.stages import get_spec

    _setup_logging(opts["verbose"])
    missing = [s for s in stages if get_spec(s) is None]
    if missing:
        _fail(
            HeadprepError(
                "E901",
                f"stage(s) {', '.join(missing)} not built yet in this version",
                "see README.md, 'Status'",
            ),
            2,
        )
    try:
        cfg = load_config(opts["config"], opts["set"] or [])
        manifest = read_manifest(opts["manifest"], opts["root"])
        workers = opts["workers"] or cfg.run.workers
        rows = select_rows(manifest, _parse_shard(opts["shard"]))
        executor = make_executor(opts["executor"] or cfg.run.executor, workers, opts["address"])
        with executor, stage_progress() as progress:
            summaries = run_pipeline(
                stages,
                cfg,
                manifest,
                opts["cache"],
                executor=executor,
                rows=rows,
                force=opts["force"],
                keep_going=opts["keep_going"],
                progress=progress,
            )
    except HeadprepError as exc:
        _fail(exc)
    print_summary(CONSOLE, summaries)
    if any(not s.ok for s in summaries):
        raise typer.Exit(code=1)


def _stage_command(stage: str, doc: str):
    # fmt: off
    def command(config: ConfigOpt = None, manifest: ManifestOpt = Path("manifest.csv"),
                cache: CacheOpt = DEFAULT_CACHE, set_: SetOpt = None, workers: WorkersOpt = None,
                shard: ShardOpt = None, keep_going: KeepOpt = False, force: ForceOpt = False,
                executor: ExecOpt = None, address: AddrOpt = None, root: RootOpt = None,
                verbose: VerboseOpt = False) -> None:
        _stages(dict(config=config, manifest=manifest, cache=cache, set=set_, workers=workers, shard=shard,
                     keep_going=keep_going, force=force, executor=executor, address=address, root=root,
                     verbose=verbose), [stage])
    # fmt: on
    command.__doc__ = doc
    command.__name__ = stage.replace("-", "_") + "_cli"
    return command


for _name, _doc in [
    ("render", "Render each scan: RGB, depth (m), normals, mask, face id + barycentrics per view."),
    ("landmarks", "dlib 68 landmarks on every view, lifted to exact 3D surface points and fused."),
    ("fit-flame", "Similarity alignment, then the FLAME shape 100 / expression 50 / pose 15 fit."),
    ("sample", "Occupancy, surface colour/normal samples and 9 training views (training frame)."),
    ("skin-targets", "Nearest fitted-FLAME surface point of every sample (skinning targets)."),
]:
    app.command(_name)(_stage_command(_name, _doc))


# fmt: off
@app.command("run")
def run_cli(config: ConfigOpt = None, manifest: ManifestOpt = Path("manifest.csv"), cache: CacheOpt = DEFAULT_CACHE,
            set_: SetOpt = None, workers: WorkersOpt = None, shard: ShardOpt = None, keep_going: KeepOpt = False,
            force: ForceOpt = False, executor: ExecOpt = None, address: AddrOpt = None, root: RootOpt = None,
            until: Annotated[str | None, typer.Option("--until", help="last stage to run")] = None,
            verbose: VerboseOpt = False) -> None:
    """Run all stages in order (up to --until), skipping what is cached."""
    from headprep.stages import STAGE_ORDER, built_stages
    stages = list(STAGE_ORDER) if until else built_stages()
    if until:
        if until not in STAGE_ORDER:
            _fail(HeadprepError("E902", f"--until {until!r}: no such stage", f"one of {', '.join(STAGE_ORDER)}"), 2)
        stages = stages[: STAGE_ORDER.index(until) + 1]
    _stages(dict(config=config, manifest=manifest, cache=cache, set=set_, workers=workers, shard=shard,
                 keep_going=keep_going, force=force, executor=executor, address=address, root=root,
                 verbose=verbose), stages)


@app.command("status")
def status_cli(config: ConfigOpt = None, manifest: ManifestOpt = Path("manifest.csv"),
               cache: CacheOpt = DEFAULT_CACHE, set_: SetOpt = None, root: RootOpt = None,
               scans: Annotated[bool, typer.Option("--scans", help="one line per scan")] = False) -> None:
    """Show, per stage, how many scans are cached, stale, failed or missing."""
    from headprep.config import load_config
    from headprep.console import CONSOLE
    from headprep.manifest import read_manifest
    from headprep.report_text import print_status
    from headprep.runner import scan_status, select_rows
    from headprep.stages import built_stages
    try:
        cfg = load_config(config, set_ or [])
        m = read_manifest(manifest, root)
        rows = select_rows(m)
        table = scan_status(cfg, m, cache, rows, built_stages())
    except HeadprepError as exc:
        _fail(exc)
    print_status(CONSOLE, table, per_scan=scans)
# fmt: on


def _not_built(name: str, doc: str):
    def command() -> None:
        _fail(
            HeadprepError(
                "E901",
                f"'headprep {name}' is not built yet in this version",
                "see README.md, 'Status' for what exists",
            ),
            2,
        )

    command.__doc__ = doc + " [not built yet]"
    command.__name__ = name.replace("-", "_") + "_cli"
    return command


# fmt: off
@app.command("train")
def train_cli(config: ConfigOpt = None,
              manifest: Annotated[Path | None, typer.Option("--manifest", "-m", help="manifest CSV (data.manifest)")] = None,
              cache: Annotated[Path | None, typer.Option("--cache", help="stage cache (data.cache_dir)")] = None,
              set_: SetOpt = None,
              resume: Annotated[Path | None, typer.Option("--resume", help="checkpoint to resume from")] = None,
              verbose: VerboseOpt = False) -> None:
    """Train GANHead stage 1 (geometry + deformer) on the sample / skin-targets outputs.

    Config: pipelines/train_tiny.toml (CPU, minutes) or pipelines/train_reference.toml (GPUs).
    Multi-GPU: torchrun --nproc_per_node=N -m headprep.train --config ... (same code path).
    Precompute and stage 2 (normal + texture) are not built yet.
    """
    from headprep.console import CONSOLE
    from headprep.train.data_sources import run_from_config
    from headprep.train.run_config import load_train_config
    _setup_logging(verbose)
    overrides = list(set_ or [])
    if manifest is not None:
        overrides.append(f"data.manifest={manifest}")
    if cache is not None:
        overrides.append(f"data.cache_dir={cache}")
    try:
        res = run_from_config(load_train_config(config, overrides), resume=resume)
    except HeadprepError as exc:
        _fail(exc)
    CONSOLE.print(f"stage 1 done: {res.step} steps, run folder {res.run_dir}")
# fmt: on


for _name, _doc in [
    ("generate", "Sample new heads from a trained model (mesh + turntable)."),
    ("animate", "Deform a generated or fitted avatar with FLAME pose / expression."),
    ("fit-scan", "Fit the model's codes to an unseen raw scan."),
    ("evaluate", "Chamfer, F-score and colour distance (paper Table 2)."),
    ("report", "One HTML page for a run."),
]:
    app.command(_name)(_not_built(_name, _doc))


# fmt: off
@app.command("demo")
def demo_cli(out: Annotated[Path, typer.Option("--out", help="output folder")] = Path("demo-out"),
             scans: Annotated[int, typer.Option("--scans", help="number of demo scans")] = 6,
             seed: Annotated[int, typer.Option("--seed")] = 0,
             workers: WorkersOpt = 1,
             build_only: Annotated[bool, typer.Option("--build-only", help="only write the data")] = False) -> None:
    """Build the embedded demo data (stand-in FLAME scans + truth) and run every built stage on it."""
    from headprep.console import CONSOLE
    from headprep.demo_run import run_demo
    try:
        code = run_demo(out, scans, seed, workers or 1, build_only, CONSOLE)
    except HeadprepError as exc:
        _fail(exc)
    raise typer.Exit(code=code)


@manifest_app.command("glob")
def manifest_glob_cli(root: Path, pattern: str,
                      out: Annotated[Path, typer.Option("--out", "-o", help="output CSV")] = Path("manifest.csv"),
                      unit: Annotated[str, typer.Option("--unit", help="mm, cm or m")] = "m",
                      up: Annotated[str, typer.Option("--up", help="scan up axis, e.g. +y ('' = probe)")] = "",
                      forward: Annotated[str, typer.Option("--forward", help="scan forward axis")] = "",
                      no_hash: Annotated[bool, typer.Option("--no-hash", help="skip sha256")] = False) -> None:
    """One row per file under ROOT matching PATTERN (e.g. '**/*.obj')."""
    from headprep.console import CONSOLE
    from headprep.manifest import glob_manifest, write_manifest
    try:
        if unit not in ("mm", "cm", "m"):
            raise HeadprepError("E902", f"--unit {unit!r}", "mm, cm or m")
        m = glob_manifest(root, pattern, unit, not no_hash, up, forward)
        write_manifest(m.rows, out, root)
    except HeadprepError as exc:
        _fail(exc)
    CONSOLE.print(f"wrote {out}: {len(m.rows)} scans")


@manifest_app.command("faceverse")
def manifest_faceverse_cli(root: Path,
                           out: Annotated[Path, typer.Option("--out", "-o")] = Path("faceverse.csv"),
                           hash_files: Annotated[bool, typer.Option("--hash", help="pin sha256")] = False) -> None:
    """FaceVerse folder (NNN_EE scans) -> manifest; subject 101 (hat) is split 'exclude'."""
    from headprep.console import CONSOLE
    from headprep.manifest import faceverse_manifest, write_manifest
    try:
        m = faceverse_manifest(root, hash_files)
        write_manifest(m.rows, out, root)
    except HeadprepError as exc:
        _fail(exc)
    n_train = sum(r.split == "train" for r in m.rows)
    CONSOLE.print(f"wrote {out}: {len(m.rows)} scans, {n_train} train, {len(m.rows) - n_train} excluded, "
                  f"{len(m.skipped)} files skipped")


@export_app.command("ganhead")
def export_ganhead_cli(config: ConfigOpt = None, manifest: ManifestOpt = Path("manifest.csv"),
                       cache: CacheOpt = DEFAULT_CACHE, set_: SetOpt = None, root: RootOpt = None,
                       out: Annotated[Path, typer.Option("--out", "-o", help="output folder")] = Path("ganhead_data")) -> None:
    """Write OUT/<id>/{occupancy.npz, surface.npz, multi_view_256/, <id>_flame.pkl, <id>.obj} + the csv."""
    from headprep.config import load_config
    from headprep.console import CONSOLE
    from headprep.export_run import export_ganhead
    from headprep.manifest import read_manifest
    from headprep.runner import select_rows
    try:
        cfg = load_config(config, set_ or [])
        m = read_manifest(manifest, root)
        done, failed = export_ganhead(cfg, m, cache, select_rows(m, splits=("train", "val", "test")), out)
    except HeadprepError as exc:
        _fail(exc)
    CONSOLE.print(f"exported {len(done)} scans to {out}")
    for f in failed:
        CONSOLE.print(f"  [red]{f['scan_id']}: [{f['code']}] {f['message']}[/red]")
    if failed:
        raise typer.Exit(code=1)


@config_app.command("show")
def config_show_cli(config: ConfigOpt = None, set_: SetOpt = None) -> None:
    """Print the resolved config with each key's help."""
    from rich.table import Table

    from headprep.config import describe, load_config
    from headprep.console import CONSOLE
    try:
        cfg = load_config(config, set_ or [])
    except HeadprepError as exc:
        _fail(exc)
    t = Table("key", "value", "help")
    for k, v, h in describe(cfg):
        t.add_row(k, repr(v), h)
    CONSOLE.print(t)
# fmt: on


def main() -> None:  # pragma: no cover
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    t0 = time.perf_counter()
    try:
        app()
    finally:
        logging.getLogger("headprep").debug("took %.2fs", time.perf_counter() - t0)
