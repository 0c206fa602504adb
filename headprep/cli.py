"""The ``headprep`` command line (Typer): one thin function per command."""

# fmt: off
import logging
import os
import time
from pathlib import Path
from typing import Annotated

import typer

from headprep.errors import HeadprepError
from headprep.stages import STAGES

app = typer.Typer(add_completion=False, no_args_is_help=True, rich_markup_mode="rich",
                  help="Raw textured head scans -> FLAME fits -> GANHead training data -> a trained model.")
manifest_app = typer.Typer(no_args_is_help=True, help="Build dataset manifests (data_manifests/README.md).")
export_app = typer.Typer(no_args_is_help=True, help="Export cached artifacts in other tools' formats.")
config_app = typer.Typer(no_args_is_help=True, help="Inspect pipeline configs.")
app.add_typer(manifest_app, name="manifest")
app.add_typer(export_app, name="export")
import_app = typer.Typer(no_args_is_help=True, help="Import other tools' results as cache entries.")
app.add_typer(import_app, name="import")
app.add_typer(config_app, name="config")
cache_app = typer.Typer(no_args_is_help=True, help="Check, measure and clean a stage cache (checksums, footprint, unused entries).")
app.add_typer(cache_app, name="cache")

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


def _fail(exc: HeadprepError, code: int | None = None):
    """Print the coded error and exit: 2 for usage and config errors (E4xx, E901, E902),
    else 1 (unless ``code`` says otherwise)."""
    from headprep.pipeline.console import ERR_CONSOLE

    ERR_CONSOLE.print(f"[red]{exc}[/red]", markup=True, highlight=False)
    if code is None:
        code = 2 if exc.code.startswith("E4") or exc.code in ("E901", "E902") else 1
    raise typer.Exit(code=code)


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.WARNING, format="%(levelname)s %(message)s"
    )


def _model_flame_note(lm) -> None:
    """The stand-in notice for a checkpoint trained with the stand-in FLAME."""
    from headprep.pipeline.console import flame_note

    flame_note(lm.config.flame, getattr(lm.flame, "name", None))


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
    from headprep.pipeline.config import load_config
    from headprep.pipeline.console import CONSOLE, flame_note, note, stage_progress
    from headprep.pipeline.executors import check_executor_args, make_executor
    from headprep.pipeline.preflight import preflight
    from headprep.pipeline.runner import run_pipeline, select_rows
    from headprep.report.text import print_summary
    from headprep.scan.manifest import read_manifest
    from headprep.scan.pathcheck import check_cache
    from headprep.stages import get_spec, with_implicit

    _setup_logging(opts["verbose"])
    stages = with_implicit(stages)  # clean before the stages that use its meshes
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
        check_cache(opts["cache"])
        manifest = read_manifest(opts["manifest"], opts["root"])
        workers = opts["workers"] if opts["workers"] is not None else cfg.run.workers
        rows = select_rows(manifest, _parse_shard(opts["shard"]))
        kind = opts["executor"] or cfg.run.executor
        check_executor_args(kind, workers)  # usage errors (exit 2) before any check
        with make_executor(kind, workers, opts["address"]) as executor:
            pre = preflight(cfg, manifest, rows, stages, opts["cache"], keep_going=opts["keep_going"],
                            force=opts["force"], executor=executor)  # fmt: skip
            if pre.flame is not None:
                flame_note(cfg.flame, pre.flame["name"])
            for w in pre.warnings:
                note(f"warning: {w}")
            with stage_progress() as progress:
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
                    on_stage=lambda s: print_summary(
                        CONSOLE, [s]
                    ),  # printed before the summary file is written
                    flame_info=pre.flame,
                )
    except HeadprepError as exc:
        _fail(exc)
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


for _stage in STAGES:  # one command per registered stage (headprep.stages: no stage is imported)
    app.command(_stage.name)(_stage_command(_stage.name, _stage.help))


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
               scans: Annotated[bool, typer.Option("--scans", help="one line per scan (with its flags)")] = False,
               check: Annotated[bool, typer.Option("--check", help="exit 1 when any stage of any scan failed or is stale")] = False) -> None:
    """Show, per stage, how many scans are cached, stale, failed or missing, and the flagged fits.

    Exit 0 (also with failures) unless --check: then 1 when any (stage, scan) is failed,
    error (its key cannot be computed, e.g. a missing file) or stale."""
    from headprep.pipeline.config import load_config
    from headprep.pipeline.console import CONSOLE
    from headprep.pipeline.runner import scan_status, select_rows
    from headprep.report.text import print_status, status_counts
    from headprep.scan.manifest import read_manifest
    from headprep.stages import built_stages
    flagged: dict[str, list[str]] = {}
    try:
        cfg = load_config(config, set_ or [])
        m = read_manifest(manifest, root)
        rows = select_rows(m)
        table = scan_status(cfg, m, cache, rows, built_stages(), flagged=flagged)
    except HeadprepError as exc:
        _fail(exc)
    print_status(CONSOLE, table, per_scan=scans, flagged=flagged)
    counts = status_counts(table)
    if check and (counts["failed"] or counts["error"] or counts["stale"]):
        raise typer.Exit(code=1)
# fmt: on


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
    Stage 2 (precompute + normal / texture nets): --set train.stage=2 --resume <stage-1 checkpoint>.
    """
    from headprep.pipeline.console import CONSOLE
    from headprep.train.data_sources import run_from_config
    from headprep.train.run_config import load_train_config
    _setup_logging(verbose)
    overrides = list(set_ or [])
    if manifest is not None:
        overrides.append(f"data.manifest={manifest}")
    if cache is not None:
        overrides.append(f"data.cache_dir={cache}")
    try:
        tcfg = load_train_config(config, overrides)
        from headprep.pipeline.console import flame_note
        flame_note(tcfg.flame)
        res = run_from_config(tcfg, resume=resume)
    except HeadprepError as exc:
        _fail(exc)
    CONSOLE.print(f"stage {res.stage} done: {res.step} steps, run folder {res.run_dir}")
# fmt: on


# fmt: off
CkptOpt = Annotated[Path, typer.Option("--checkpoint", "-k", help="trained checkpoint, e.g. runs/<run>/checkpoints/last.pt")]
DeviceOpt = Annotated[str, typer.Option("--device", help="auto, cpu or cuda")]
ResOpt = Annotated[int, typer.Option("--resolution", help="marching-cubes cells per axis (multi-resolution search)")]
SizeOpt = Annotated[int, typer.Option("--size", help="image height in pixels")]


@app.command("generate")
def generate_cli(checkpoint: CkptOpt, out: Annotated[Path, typer.Option("--out", "-o", help="output folder")] = Path("generated"),
                 n: Annotated[int, typer.Option("--n", help="avatars to sample")] = 4,
                 seed: Annotated[int, typer.Option("--seed", help="sampling seed")] = 0,
                 scale: Annotated[float, typer.Option("--scale", help="spread of the codes around their mean")] = 1.0,
                 sigma: Annotated[float, typer.Option("--sigma", help="std of N(0, sigma) codes if too few training scans")] = 0.5,
                 interpolate: Annotated[tuple[str, str] | None, typer.Option("--interpolate", help="two training scan ids: interpolate their codes")] = None,
                 steps: Annotated[int, typer.Option("--steps", help="interpolation steps, endpoints included")] = 5,
                 resolution: ResOpt = 256, views: Annotated[int, typer.Option("--views", help="turntable images per avatar")] = 8,
                 size: SizeOpt = 256, device: DeviceOpt = "auto", verbose: VerboseOpt = False) -> None:
    """Sample new heads (or interpolate two training scans): canonical mesh PLY (colours, normals) + turntable PNGs."""
    from headprep.infer.avatars import load_model
    from headprep.infer.generate import GenerateSettings, generate
    from headprep.model.config import MeshConfig
    from headprep.pipeline.console import CONSOLE
    from headprep.scan.pathcheck import check_out
    _setup_logging(verbose)
    try:
        check_out(out)
        lm = load_model(checkpoint, device=device)
        _model_flame_note(lm)
        s = GenerateSettings(n=n, seed=seed, scale=scale, sigma=sigma, interpolate=interpolate, steps=steps,
                             mesh=MeshConfig(resolution=resolution), views=views, size=size)
        res = generate(lm, s, out)
    except HeadprepError as exc:
        _fail(exc)
    CONSOLE.print(f"wrote {len(res['avatars'])} avatars to {out}")


@app.command("animate")
def animate_cli(checkpoint: CkptOpt, out: Annotated[Path, typer.Option("--out", "-o", help="output folder")] = Path("animated"),
                avatar: Annotated[Path | None, typer.Option("--avatar", help="avatar.npz from generate / fit-scan")] = None,
                scan: Annotated[str | None, typer.Option("--scan", help="a training scan's codes instead")] = None,
                jaw: Annotated[str | None, typer.Option("--jaw", help="jaw rad about x, or a,b,c axis-angle")] = None,
                neck: Annotated[str | None, typer.Option("--neck", help="a,b,c axis-angle")] = None,
                global_orient: Annotated[str | None, typer.Option("--global-orient", help="a,b,c axis-angle")] = None,
                leye: Annotated[str | None, typer.Option("--leye", help="a,b,c axis-angle")] = None,
                reye: Annotated[str | None, typer.Option("--reye", help="a,b,c axis-angle")] = None,
                expression: Annotated[str | None, typer.Option("--expression", help="index:value,... e.g. 0:1.5,3:-1")] = None,
                sequence: Annotated[list[Path] | None, typer.Option("--sequence", help="npz / json / fit-flame cache folder (repeatable)")] = None,
                resolution: ResOpt = 256, size: SizeOpt = 256, device: DeviceOpt = "auto", verbose: VerboseOpt = False) -> None:
    """Deform an avatar to FLAME pose / expression parameters: one PLY + PNG per frame."""
    from headprep.infer.animate import animate, cli_frame, load_sequence
    from headprep.infer.avatars import Avatar, load_model, training_avatar
    from headprep.model.config import MeshConfig
    from headprep.pipeline.console import CONSOLE
    _setup_logging(verbose)
    if (avatar is None) == (scan is None):
        _fail(HeadprepError("E902", "give exactly one of --avatar FILE and --scan ID", "e.g. --avatar generated/sample_000/avatar.npz"), 2)
    try:
        from headprep.scan.pathcheck import check_out
        check_out(out)
        lm = load_model(checkpoint, device=device)
        _model_flame_note(lm)
        av = Avatar.load(avatar, lm) if avatar is not None else training_avatar(lm, scan)
        over = cli_frame(jaw, neck, global_orient, leye, reye, expression)
        frames = [f for p in (sequence or []) for f in load_sequence(p)] or [{}]
        res = animate(lm, av, [f | over for f in frames], out, MeshConfig(resolution=resolution), size)
    except HeadprepError as exc:
        _fail(exc)
    CONSOLE.print(f"wrote {len(res['frames'])} frames to {out}")


@app.command("fit-scan")
def fit_scan_cli(checkpoint: CkptOpt, scan: Annotated[list[str] | None, typer.Option("--scan", help="scan id (repeatable)")] = None,
                 cache: CacheOpt = DEFAULT_CACHE,
                 manifest: Annotated[Path | None, typer.Option("--manifest", "-m", help="manifest (with --config: exact cache keys; with --split: its scans)")] = None,
                 config: ConfigOpt = None,
                 split: Annotated[str | None, typer.Option("--split", help="fit every scan of this manifest split")] = None,
                 out: Annotated[Path, typer.Option("--out", "-o", help="results: OUT/<scan_id>/")] = Path("fitted"),
                 steps: Annotated[int, typer.Option("--steps", help="Adam steps")] = 300,
                 lr: Annotated[float, typer.Option("--lr", help="Adam learning rate")] = 0.02,
                 seed: Annotated[int, typer.Option("--seed", help="seed of the fit's point subsets")] = 0,
                 root: RootOpt = None,
                 resolution: ResOpt = 256, device: DeviceOpt = "auto", verbose: VerboseOpt = False) -> None:
    """Fit the model's shape / detail / colour codes to unseen scans (their cached sample + fit-flame outputs)."""
    from headprep.infer.avatars import load_model
    from headprep.infer.fit_scan import FitSettings, fit_scan, load_scan, scan_ids_of
    from headprep.model.config import MeshConfig
    from headprep.pipeline.console import CONSOLE
    _setup_logging(verbose)
    try:
        from headprep.scan.pathcheck import check_out
        check_out(out)
        ids = scan_ids_of(scan or [], manifest, split, root)
        lm = load_model(checkpoint, device=device)
        _model_flame_note(lm)
        s = FitSettings(steps=steps, lr=lr, seed=seed, mesh=MeshConfig(resolution=resolution))
        for sid in ids:
            rec = fit_scan(lm, load_scan(cache, sid, lm.flame, config, manifest, root), s, out / sid)
            CONSOLE.print(f"{sid}: occupancy IoU {rec['iou_start']:.3f} -> {rec['iou_end']:.3f}, wrote {out / sid}")
    except HeadprepError as exc:
        _fail(exc)
# fmt: on


# fmt: off
@app.command("evaluate")
def evaluate_cli(config: ConfigOpt = None, manifest: ManifestOpt = Path("manifest.csv"),
                 cache: CacheOpt = DEFAULT_CACHE, set_: SetOpt = None, root: RootOpt = None,
                 split: Annotated[list[str] | None, typer.Option("--split", help="manifest splits (default: all)")] = None,
                 recon: Annotated[Path | None, typer.Option("--recon", help="fit-scan --out folder: <DIR>/<scan_id>/posed.ply (or recon.npz)")] = None,
                 out: Annotated[Path | None, typer.Option("--out", "-o", help="output folder (default <cache>/evaluation)")] = None,
                 n_points: Annotated[int, typer.Option("--points", help="points per set and scan")] = 100_000,
                 threshold: Annotated[float, typer.Option("--threshold", help="F-score threshold in --frame units (0.05 FLAME6 = 8.33 mm)")] = 0.05,
                 frame: Annotated[str, typer.Option("--frame", help="length frame: flame6 (training frame), flame_m or mm")] = "flame6",
                 chamfer: Annotated[str, typer.Option("--chamfer", help="l1 ((acc+comp)/2), l1_sum, l2sq or l2sq_sum")] = "l1",
                 color_unit: Annotated[str, typer.Option("--color-unit", help="8bit (x255), percent, unit or signed ([-1, 1])")] = "8bit",
                 face_rule: Annotated[str, typer.Option("--face-rule", help="flame_face or z_half")] = "flame_face",
                 face_crop: Annotated[bool, typer.Option("--face-crop", help="crop both sets to the face before the face metrics")] = False,
                 compare_fits: Annotated[bool, typer.Option("--compare-fits", help="instead: vertex distances (mm) of imported vs own FLAME fits")] = False,
                 latest: Annotated[bool, typer.Option("--latest", help="newest cached outputs of any key")] = False) -> None:
    """Chamfer, F-score and colour distance (paper Table 2) of the FLAME fits (and fit-scan results).

    The protocol switches (--frame, --chamfer, --color-unit, --face-rule, --face-crop) and
    their defaults are documented in headprep/infer/evaluate.py. --compare-fits compares the
    fits of 'headprep import ganhead-fits' with headprep's own (headprep/infer/compare_fits.py)."""
    from headprep.infer.eval_tables import print_table, write_tables
    from headprep.infer.evaluate import EvalSettings, evaluate
    from headprep.pipeline.config import load_config
    from headprep.pipeline.console import CONSOLE
    from headprep.pipeline.runner import select_rows
    from headprep.scan.manifest import read_manifest
    try:
        from headprep.scan.pathcheck import check_out
        check_out(out or cache / "evaluation", option="--out" if out else "--cache (its evaluation/ folder)")
        cfg = load_config(config, set_ or [])
        m = read_manifest(manifest, root)
        rows = select_rows(m, splits=tuple(split) if split else ("train", "val", "test"))
        from headprep.pipeline.console import flame_note
        flame_note(cfg.flame)
        if compare_fits:
            from headprep.infer.compare_fits import run_compare
            return run_compare(cfg, m, cache, rows, out or cache / "evaluation", latest, CONSOLE)
        settings = EvalSettings(n_points=n_points, threshold=threshold, frame=frame, chamfer=chamfer, color_unit=color_unit,
                                face_rule=face_rule, crop_targets=face_crop, latest=latest, seed=cfg.run.seed)
        result = evaluate(cfg, m, cache, rows, settings, recon_dir=recon)
        paths = write_tables(result, out or cache / "evaluation")
    except HeadprepError as exc:
        _fail(exc)
    print_table(CONSOLE, result)
    CONSOLE.print(f"wrote {paths['json']}, {paths['csv']}")


@app.command("report")
def report_cli(config: ConfigOpt = None, manifest: ManifestOpt = Path("manifest.csv"),
               cache: CacheOpt = DEFAULT_CACHE, set_: SetOpt = None, root: RootOpt = None,
               runs: Annotated[Path | None, typer.Option("--runs", help="training runs folder (or one run folder)")] = None,
               eval_json: Annotated[Path | None, typer.Option("--eval", help="evaluation.json (default <cache>/evaluation/)")] = None,
               out: Annotated[Path, typer.Option("--out", "-o", help="HTML file")] = Path("report.html"),
               images: Annotated[str, typer.Option("--images", help="embed (base64) or copy (<out>_files/)")] = "embed",
               max_scans: Annotated[int, typer.Option("--max-scans", help="scan sections at most (problems first)")] = 200,
               latest: Annotated[bool, typer.Option("--latest", help="newest cached outputs of any key")] = False) -> None:
    """One HTML page for a run: failures, stage status, QA pictures, fit errors, training, evaluation."""
    from headprep.pipeline.config import load_config
    from headprep.pipeline.console import CONSOLE
    from headprep.pipeline.runner import select_rows
    from headprep.report.build import build_report
    from headprep.scan.manifest import read_manifest
    try:
        if images not in ("embed", "copy"):
            raise HeadprepError("E902", f"--images {images!r}", "embed or copy")
        from headprep.scan.pathcheck import check_out
        check_out(out, "file")
        cfg = load_config(config, set_ or [])
        m = read_manifest(manifest, root)
        rows = select_rows(m)
        from headprep.pipeline.console import flame_note
        flame_note(cfg.flame)
        res = build_report(cfg, m, cache, rows, out, runs_dir=runs, eval_json=eval_json, images=images,
                           latest=latest, max_scans=max_scans)
    except HeadprepError as exc:
        _fail(exc)
    CONSOLE.print(f"wrote {out}: {res['scans']} scans, {res['with_problems']} with problems, {res['images']} pictures")
# fmt: on


# fmt: off
@app.command("demo")
def demo_cli(out: Annotated[Path, typer.Option("--out", help="output folder")] = Path("demo-out"),
             scans: Annotated[int, typer.Option("--scans", help="number of demo scans")] = 6,
             seed: Annotated[int, typer.Option("--seed")] = 0,
             workers: WorkersOpt = 1,
             build_only: Annotated[bool, typer.Option("--build-only", help="only write the data")] = False,
             no_model: Annotated[bool, typer.Option("--no-model", help="stop after the data stages (no training)")] = False,
             train_steps: Annotated[int, typer.Option("--train-steps", help="stage-1 steps of the tiny model (~400 localise the jaw)")] = 400,
             overwrite: Annotated[bool, typer.Option("--overwrite", help="write into a non-empty --out headprep's demo did not make")] = False) -> None:
    """Build the demo data (stand-in FLAME scans + truth), run every stage, train a tiny GANHead,
    generate, animate, fit the held-out scan, evaluate and write demo-out/report.html."""
    from headprep.demo.run import run_demo
    from headprep.pipeline.console import CONSOLE
    try:
        code = run_demo(out, scans, seed, workers or 1, build_only, CONSOLE, model=not no_model,
                        train_steps=train_steps, overwrite=overwrite)
    except HeadprepError as exc:
        _fail(exc)
    raise typer.Exit(code=code)


@manifest_app.command("glob")
def manifest_glob_cli(root: Path,
                      pattern: Annotated[str, typer.Argument(help="glob below ROOT; only mesh files (OBJ, PLY, GLB, glTF, OFF, STL) are kept")] = "**/*",
                      out: Annotated[Path, typer.Option("--out", "-o", help="output CSV")] = Path("manifest.csv"),
                      unit: Annotated[str, typer.Option("--unit", help="auto (found from the face, the default), mm, cm, dm, m or in")] = "auto",
                      up: Annotated[str, typer.Option("--up", help="scan up axis, e.g. +y ('' = probe)")] = "",
                      forward: Annotated[str, typer.Option("--forward", help="scan forward axis")] = "",
                      no_hash: Annotated[bool, typer.Option("--no-hash", help="skip sha256")] = False) -> None:
    """One row per mesh file under ROOT matching PATTERN (default: every OBJ/PLY/GLB/glTF/OFF/STL below ROOT)."""
    from headprep.pipeline.console import CONSOLE
    from headprep.scan.manifest import glob_manifest, manifest_root_note, write_manifest
    try:
        from headprep.scan.units import DECLARABLE
        if unit not in DECLARABLE:
            raise HeadprepError("E902", f"--unit {unit!r}", f"one of {', '.join(DECLARABLE)}")
        from headprep.scan.pathcheck import check_out
        check_out(out, "file")
        m = glob_manifest(root, pattern, unit, not no_hash, up, forward)
        if not m.rows:
            raise HeadprepError(
                "E114",
                f"no file under {root} matches {pattern!r}" + ("" if Path(root).is_dir() else f" ({root} is not a folder)"),
                "check ROOT and quote the pattern so the shell does not expand it, e.g. '**/*.obj' "
                "(matches every .obj below ROOT; the pattern is case-sensitive)",
            )
        write_manifest(m.rows, out, root)
    except HeadprepError as exc:
        _fail(exc)
    CONSOLE.print(f"wrote {out}: {len(m.rows)} scans")
    if note := manifest_root_note(out, root):
        CONSOLE.print(f"note: {note}", highlight=False)


@manifest_app.command("faceverse")
def manifest_faceverse_cli(root: Path,
                           out: Annotated[Path, typer.Option("--out", "-o")] = Path("faceverse.csv"),
                           hash_files: Annotated[bool, typer.Option("--hash", help="pin sha256")] = False) -> None:
    """FaceVerse folder (NNN_EE scans) -> manifest; subject 101 (hat) is split 'exclude'."""
    from headprep.pipeline.console import CONSOLE
    from headprep.scan.manifest import faceverse_manifest, manifest_root_note, write_manifest
    try:
        from headprep.scan.pathcheck import check_out
        check_out(out, "file")
        m = faceverse_manifest(root, hash_files)
        write_manifest(m.rows, out, root)
    except HeadprepError as exc:
        _fail(exc)
    n_train = sum(r.split == "train" for r in m.rows)
    CONSOLE.print(f"wrote {out}: {len(m.rows)} scans, {n_train} train, {len(m.rows) - n_train} excluded, "
                  f"{len(m.skipped)} files skipped")
    if note := manifest_root_note(out, root):
        CONSOLE.print(f"note: {note}", highlight=False)


@export_app.command("ganhead")
def export_ganhead_cli(config: ConfigOpt = None, manifest: ManifestOpt = Path("manifest.csv"),
                       cache: CacheOpt = DEFAULT_CACHE, set_: SetOpt = None, root: RootOpt = None,
                       out: Annotated[Path, typer.Option("--out", "-o", help="output folder")] = Path("ganhead_data"),
                       split: Annotated[list[str] | None, typer.Option("--split", help="train, val or test (repeatable; default train): one csv per split")] = None,
                       include_flagged: Annotated[bool, typer.Option("--include-flagged", help="also export fits that are implausible or carry a flag")] = False,
                       allow_standin: Annotated[bool, typer.Option("--allow-standin", help="export fits made with the seeded stand-in FLAME (tests, demo)")] = False,
                       overwrite: Annotated[bool, typer.Option("--overwrite", help="write into a non-empty --out headprep did not make")] = False) -> None:
    """Write OUT/<id>/{occupancy.npz, surface.npz, multi_view_256/, <id>_flame.pkl, <id>.obj} + one csv per split.

    Train only by default (faceverse.csv; --split val / test: faceverse_val.csv /
    faceverse_test.csv); flagged fits and stand-in fits are left out / refused unless asked for."""
    from headprep.export.run import SPLIT_CSV, export_ganhead
    from headprep.pipeline.config import load_config
    from headprep.pipeline.console import CONSOLE, flame_note
    from headprep.pipeline.runner import select_rows
    from headprep.report.text import left_out_lines
    from headprep.scan.manifest import read_manifest
    try:
        if bad := [s for s in split or () if s not in SPLIT_CSV]:
            raise HeadprepError("E902", f"--split {', '.join(bad)}: no such split", "train, val or test (repeatable)")
        cfg = load_config(config, set_ or [])
        m = read_manifest(manifest, root)
        if allow_standin:
            flame_note(cfg.flame)
        res = export_ganhead(cfg, m, cache, select_rows(m, splits=("train", "val", "test", "exclude")), out,
                             overwrite=overwrite, splits=tuple(split or ("train",)),
                             include_flagged=include_flagged, allow_standin=allow_standin)
    except HeadprepError as exc:
        _fail(exc)
    per = ", ".join(f"{name} {len(ids)}" for name, ids in res.csvs.items())
    CONSOLE.print(f"exported {len(res.done)} scans to {out} ({per}; FLAME {res.flame.get('name')})",
                  highlight=False)
    for line in left_out_lines(res.left_out):
        CONSOLE.print(f"  [yellow]{line}[/yellow]", highlight=False)
    for f in res.failed:
        CONSOLE.print(f"  [red]{f['scan_id']}: [{f['code']}] {f['message']}[/red]")
    if res.failed:
        raise typer.Exit(code=1)


@import_app.command("ganhead-fits")
def import_ganhead_fits_cli(folder: Annotated[Path, typer.Argument(help="folder of <id>_flame.pkl (or <id>/<id>_flame.pkl) files")],
                            config: ConfigOpt = None, manifest: ManifestOpt = Path("manifest.csv"),
                            cache: CacheOpt = DEFAULT_CACHE, set_: SetOpt = None, root: RootOpt = None,
                            force: ForceOpt = False) -> None:
    """The GANHead authors' <id>_flame.pkl files -> fit-flame cache entries (keyed by the pkl's bytes).

    Which mesh a pkl describes: fit_import.scan_frame (auto: the <id>.obj next to it when there
    is one, as 'headprep export ganhead' writes, else the manifest's scan). Use the imported fits
    downstream with --set fit_import.source=imported --set fit_import.dir=DIR (headprep/export/import_fits.py)."""
    from headprep.export.import_fits import import_ganhead_fits, print_import
    from headprep.pipeline.config import load_config
    from headprep.pipeline.console import CONSOLE, flame_note
    from headprep.pipeline.runner import select_rows
    from headprep.scan.manifest import read_manifest
    try:
        cfg = load_config(config, set_ or [])
        m = read_manifest(manifest, root)
        flame_note(cfg.flame)
        res = import_ganhead_fits(cfg, m, cache, select_rows(m), folder, force=force)
    except HeadprepError as exc:
        _fail(exc)
    print_import(CONSOLE, res, cfg)
    if res.failed:
        raise typer.Exit(code=1)


@config_app.command("show")
def config_show_cli(config: ConfigOpt = None, set_: SetOpt = None) -> None:
    """Print the resolved config with each key's help."""
    from rich.table import Table

    from headprep.pipeline.config import describe, load_config
    from headprep.pipeline.console import CONSOLE
    try:
        cfg = load_config(config, set_ or [])
    except HeadprepError as exc:
        _fail(exc)
    t = Table("key", "value", "help")
    for k, v, h in describe(cfg):
        t.add_row(k, repr(v), h)
    CONSOLE.print(t)


@cache_app.command("verify")
def cache_verify_cli(cache: CacheOpt = DEFAULT_CACHE,
                     fix: Annotated[bool, typer.Option("--fix", help="move bad entries aside (.corrupt-*)")] = False) -> None:
    """Check every entry's files against the sizes and sha256 in its meta.json; exit 1 if any is bad."""
    from headprep.pipeline.cache_tools import run_verify
    from headprep.pipeline.console import CONSOLE
    try:
        code = run_verify(cache, fix, CONSOLE)
    except HeadprepError as exc:
        _fail(exc)
    raise typer.Exit(code=code)


@cache_app.command("du")
def cache_du_cli(cache: CacheOpt = DEFAULT_CACHE,
                 manifest: Annotated[Path | None, typer.Option("--manifest", "-m", help="also: what this manifest's keys reference and would need")] = None,
                 config: ConfigOpt = None, set_: SetOpt = None, root: RootOpt = None) -> None:
    """The cache's footprint per stage (MB, MB per scan), and with --manifest what its scans would need."""
    from headprep.pipeline.cache_du import run_du
    from headprep.pipeline.console import CONSOLE
    try:
        code = run_du(cache, manifest, config, set_ or [], root, CONSOLE)
    except HeadprepError as exc:
        _fail(exc)
    raise typer.Exit(code=code)


@cache_app.command("prune")
def cache_prune_cli(manifest: Annotated[Path, typer.Option("--manifest", "-m", help="manifest CSV whose keys to keep")],
                    cache: CacheOpt = DEFAULT_CACHE, config: ConfigOpt = None, set_: SetOpt = None, root: RootOpt = None,
                    apply: Annotated[bool, typer.Option("--apply", help="remove them (default: dry run, list only)")] = False,
                    tmp_age: Annotated[float, typer.Option("--tmp-age", help="hours before .tmp-/.trash-/.corrupt- folders go")] = 24.0) -> None:
    """List (or --apply: remove) entries no key of the manifest + config references, and old leftover folders."""
    from headprep.pipeline.cache_tools import run_prune
    from headprep.pipeline.console import CONSOLE
    try:
        code = run_prune(cache, manifest, config, set_ or [], apply, tmp_age, root, CONSOLE)
    except HeadprepError as exc:
        _fail(exc)
    raise typer.Exit(code=code)
# fmt: on


def main() -> None:  # pragma: no cover
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    t0 = time.perf_counter()
    try:
        app()
    finally:
        logging.getLogger("headprep").debug("took %.2fs", time.perf_counter() - t0)
