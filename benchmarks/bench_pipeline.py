"""Whole-pipeline throughput on the demo data (render -> landmarks -> fit-flame -> sample ->
skin-targets), the primitive floor of the same work, and the 1 -> 2 worker scaling.

1. **Pipeline**: for every ``--scans`` size and ``--workers`` count, the CLI
   (``headprep run --manifest M --cache C --config pipelines/demo.toml --until skin-targets
   --workers N``) as a child process on a fresh cache: wall seconds (process start to exit,
   start-up included), the stage walls of the run summary (``<cache>/runs/*.json``), scans
   per minute, CPU seconds of the whole process tree (``os.wait4`` rusage), peak RSS per
   process (``VmHWM`` sampled from ``/proc`` every 0.25 s; psutil is not installed) and the
   rusage max RSS of the tree, cache bytes per stage and file kind, the load average before
   and after.
2. **Floor** (``--floor-scans K``, a child process, one process, in-process executor): the
   library primitives timed where the pipeline calls them (see ``pipeline_probe.py``) on K
   scans after one warm-up scan: render backend calls, dlib detection + 68 predictor, the
   fit's LM solver (with its closest-point queries), ``igl.fast_winding_number`` on the
   occupancy points, the skin-targets AABB build + squared distances. Also the runner's
   non-primitive steps (keys, loads, saves, QA images, fsync) and the one-off start-up costs
   of a worker (imports, FLAME stand-in build, dlib model load, GL context).
   ``overhead = pipeline s/scan (1 worker) / floor s/scan - 1``.
3. **Scaling**: speed-up of 2 workers over 1 per data size.
4. **Scan size** (``--faces N [N ...]``, ``--face-scans K``): K demo scans refined without
   T-junctions (``benchmarks/dense_mesh.py``: whole midpoint rounds, then edge bisections;
   texture UVs interpolated) to about N faces each, one ``headprep run`` per size with one
   worker: stage seconds per scan (the run summary's per-scan seconds, the first scan left
   out: it pays the worker's warm-up), the
   ratio of the largest to the smallest size, cache MB per scan per stage, and the wall time
   projected for ``--project-scans`` scans (2,310: FaceVerse) of ``--project-faces`` faces
   (300k) on ``--project-cores`` cores (16): seconds per scan interpolated linearly in the
   face count between the measured sizes, times scans / cores / the parallel efficiency
   measured 1 -> 2 workers in part 1 (0.9 when part 1 did not run).

Every child runs with OMP / MKL / OpenBLAS at 1 thread (the pool workers pin themselves too).
Demo data are built once per invocation for the largest size (not timed); smaller sizes
use the first N scans of it.

Run: ``.venv/bin/python benchmarks/bench_pipeline.py --scans 8 32 --workers 1 2
[--floor-scans 3] [--faces 100000 1000000] [--set clean.face_budget=300000] [--work DIR]
[--json OUT.json]``; tables from
saved results (several runs merged): ``.venv/bin/python benchmarks/bench_pipeline.py --report A.json B.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import pipeline_probe as pp  # noqa: E402

from headprep.stages import STAGE_ORDER  # noqa: E402  (importlib only: no start-up cost)

ROOT = Path(__file__).resolve().parents[1]
PY = ROOT / ".venv" / "bin" / "python"
CLI = ROOT / ".venv" / "bin" / "headprep"
SETS: list[str] = []  # --set KEY=VALUE overrides for every headprep run
CONFIG = ROOT / "pipelines" / "demo.toml"
STAGES = STAGE_ORDER
MiB = 1024 * 1024


def child_env() -> dict[str, str]:
    """This environment with every thread pool at 1 thread (the variables the pool workers pin)."""
    from headprep.pipeline.executors import THREAD_VARS  # here: the floor worker times its own imports

    return {**os.environ, **dict.fromkeys(THREAD_VARS, "1")}


def uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "load average: " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


# --------------------------------------------------------------------------- data


def ensure_demo(work: Path, n: int, seed: int) -> Path:
    """The demo set of ``n`` scans under ``work`` (built in a child process unless present)."""
    root = work / f"demo-{n}-seed{seed}"
    if (root / "manifest.csv").is_file():
        return root
    t0 = time.perf_counter()
    code = (
        "from pathlib import Path; from headprep.demo.build import build_demo; "
        f"build_demo(Path({str(root)!r}), {n}, {seed})"
    )
    subprocess.run([str(PY), "-c", code], check=True, env=child_env())
    print(f"built demo data: {n} scans in {time.perf_counter() - t0:.0f} s ({root})", flush=True)
    return root


def subset_manifest(root: Path, n: int) -> Path:
    """``manifest-<n>.csv`` next to ``manifest.csv`` with its first ``n`` rows (scan-id order)."""
    lines = (root / "manifest.csv").read_text().splitlines()
    rows = sorted(lines[1:])
    if len(rows) < n:
        raise SystemExit(f"{root} holds {len(rows)} scans, {n} requested")
    path = root / f"manifest-{n}.csv"
    path.write_text("\n".join([lines[0], *rows[:n]]) + "\n")
    return path


def ensure_dense(work: Path, demo: Path, n_faces: int, k: int, seed: int) -> Path:
    """``k`` demo scans refined to about ``n_faces`` faces (no T-junctions), textured, with a manifest."""
    import numpy as np
    import trimesh
    from dense_mesh import refine_to  # benchmarks/ (this script's folder) is on sys.path

    root = work / f"conforming-{n_faces}-k{k}"  # (older "dense-*" folders had T-junctions)
    if (root / "manifest.csv").is_file():
        return root
    lines = (demo / "manifest.csv").read_text().splitlines()
    header, rows = lines[0], sorted(lines[1:])[:k]
    cols = header.split(",")
    rng = np.random.default_rng(seed)
    out_rows = []
    for line in rows:
        row = dict(zip(cols, line.split(",")))
        mesh = trimesh.load(demo / row["mesh"], process=False, force="mesh")
        v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
        v, f, uv = refine_to(v, f, np.asarray(mesh.visual.uv), n_faces, rng)
        sid = row["scan_id"]
        folder = root / "scans" / sid
        folder.mkdir(parents=True, exist_ok=True)
        image = mesh.visual.material.image
        dense = trimesh.Trimesh(v, f, visual=trimesh.visual.TextureVisuals(uv=uv, image=image), process=False)
        dense.export(folder / f"{sid}.obj")
        row.update(mesh=f"scans/{sid}/{sid}.obj", texture="", sha256="")
        out_rows.append(",".join(row[c] for c in cols))
        print(f"dense scan {sid}: {len(f)} faces", flush=True)
    (root / "manifest.csv").write_text("\n".join([header, *out_rows]) + "\n")
    return root


def size_figures(runs: list[dict], dense: list[dict], scans: int, faces: int, cores: int) -> dict:
    """Per face count: stage s/scan, cache MB/scan; the projection (module docstring, part 4)."""
    eff, src = 0.9, "assumed"
    by = {(r["scans"], r["workers"]): r for r in runs}
    pairs = [(n, by[(n, 1)], by[(n, 2)]) for n, w in by if w == 1 and (n, 2) in by]
    if pairs:
        n, one, two = max(pairs, key=lambda t: t[0])
        eff, src = one["wall_s"] / two["wall_s"] / 2.0, f"measured 1 -> 2 workers at {n} scans"
    rows = []
    for r in sorted(dense, key=lambda r: r["faces"]):
        # Per-scan stage seconds, the first scan left out (it pays the worker's warm-up:
        # dlib models, GL context, FLAME stand-in) when there are more.
        ids = sorted({sid for per in r["scan_s"].values() for sid in per})
        keep = ids[1:] if len(ids) > 1 else ids
        stage_s = {
            st: sum(per.get(i, 0.0) for i in keep) / max(len(keep), 1) for st, per in r["scan_s"].items()
        }
        mb = {st: sum(kinds.values()) / 1e6 / r["scans"] for st, kinds in r["cache_bytes"].items()}
        rows.append(
            {"faces": r["faces"], "s_per_scan": sum(stage_s.values()), "stage_s": stage_s, "cache_mb": mb}
        )
    out = {"rows": rows, "efficiency": eff, "efficiency_source": src}
    if len(rows) >= 2:
        xs = [r["faces"] for r in rows]
        ys = [r["s_per_scan"] for r in rows]
        import numpy as np

        t = (
            float(np.interp(faces, xs, ys))
            if xs[0] <= faces <= xs[-1]
            else float(np.polyval(np.polyfit(xs, ys, 1), faces))
        )
        out.update(
            ratio=ys[-1] / ys[0],
            projected_s_per_scan=t,
            projected_wall_h=scans * t / (cores * eff) / 3600.0,
            project=(scans, faces, cores),
        )
    return out


def table_sizes(fig: dict) -> None:
    rows = fig["rows"]
    if not rows:
        return
    stages = list(rows[0]["stage_s"])
    print("\n### scan size (one worker; stage seconds per scan, cache MB per scan)\n")
    print("| faces | " + " | ".join(f"{s} s" for s in stages) + " | total s/scan | cache MB/scan |")
    print("|" + "---|" * (len(stages) + 3))
    for r in rows:
        cells = " | ".join(f"{r['stage_s'].get(s, 0):.2f}" for s in stages)
        print(f"| {r['faces']:,} | {cells} | **{r['s_per_scan']:.2f}** | {sum(r['cache_mb'].values()):.1f} |")
    print(
        "\ncache MB per scan per stage: "
        + "; ".join(
            f"{r['faces']:,} faces: " + ", ".join(f"{k} {v:.2f}" for k, v in r["cache_mb"].items())
            for r in rows
        )
    )
    if "ratio" in fig:
        n, faces, cores = fig["project"]
        print(
            f"\n{rows[-1]['faces']:,} / {rows[0]['faces']:,} faces: **{fig['ratio']:.2f}x** per scan. "
            f"Projected: {n:,} scans of {faces:,} faces on {cores} cores: "
            f"{fig['projected_s_per_scan']:.2f} s/scan "
            f"-> **{fig['projected_wall_h']:.2f} h** wall (parallel efficiency {fig['efficiency']:.2f}, "
            f"{fig['efficiency_source']})"
        )


# --------------------------------------------------------------------------- part 1


def run_cli(manifest: Path, cache: Path, n: int, workers: int, log: Path, config: Path = CONFIG) -> dict:
    """One ``headprep run`` on a fresh cache, watched from outside."""
    if cache.exists():
        shutil.rmtree(cache)
    cmd = [
        str(CLI), "run", "--manifest", str(manifest), "--cache", str(cache), "--config", str(config),
        "--until", "skin-targets", "--workers", str(workers),
    ] + [a for kv in SETS for a in ("--set", kv)]  # fmt: skip
    load0, up0 = os.getloadavg(), uptime()
    with open(log, "w") as fh:
        t0 = time.perf_counter()
        p = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=child_env(), cwd=ROOT)
        watch = pp.ProcTree(p.pid)
        watch.start()
        _, status, ru = os.wait4(p.pid, 0)
        wall = time.perf_counter() - t0
        p.returncode = os.waitstatus_to_exitcode(status)
    procs = watch.stop()
    load1, up1 = os.getloadavg(), uptime()
    runs = sorted((cache / "runs").glob("*.json"))
    summary = json.loads(runs[-1].read_text()) if runs else {"stages": []}
    stage_wall = {s["stage"]: s["wall_s"] for s in summary["stages"]}
    scan_s = {s["stage"]: s.get("scan_s", {}) for s in summary["stages"]}
    return {
        "scans": n,
        "workers": workers,
        "rc": p.returncode,
        "command": " ".join(cmd),
        "wall_s": wall,
        "cpu_s": ru.ru_utime + ru.ru_stime,
        "ru_maxrss_kb": ru.ru_maxrss,
        "procs": sorted(procs.values(), key=lambda d: (d["role"], -d["hwm_kb"])),
        "stage_wall_s": stage_wall,
        "scan_s": scan_s,
        "computed": {s["stage"]: s["computed"] for s in summary["stages"]},
        "failed": sum(len(s["failed"]) + len(s["blocked"]) for s in summary["stages"]),
        "load_before": load0,
        "load_after": load1,
        "uptime_before": up0,
        "uptime_after": up1,
        "cache_bytes": pp.cache_sizes(cache),
    }


# --------------------------------------------------------------------------- part 2


def run_floor(manifest: Path, work: Path, k: int) -> dict:
    """Part 2 in a fresh child process (its start-up costs are measured there)."""
    cache = work / "cache-floor"
    if cache.exists():
        shutil.rmtree(cache)
    out = work / "floor.json"
    cmd = [str(PY), __file__, "--floor-worker", str(manifest), str(cache), str(k), str(out)]
    load0, up0 = os.getloadavg(), uptime()
    subprocess.run(cmd, check=True, env=child_env(), cwd=ROOT)
    res = json.loads(out.read_text())
    res.update(load_before=load0, uptime_before=up0, uptime_after=uptime())
    shutil.rmtree(cache, ignore_errors=True)
    return res


def floor_worker(argv: list[str]) -> None:
    manifest, cache, k, out = Path(argv[0]), Path(argv[1]), int(argv[2]), Path(argv[3])
    res = pp.floor_measure(manifest, CONFIG, cache, k)
    out.write_text(json.dumps(res, indent=1))


def _per_scan(floor: dict) -> dict[tuple[str, str, str], dict]:
    k = floor["n_scans"]
    return {
        (r["stage"], r["kind"], r["name"]): {
            "calls": r["calls"] / k,
            "wall_s": r["wall_s"] / k,
            "cpu_s": r["cpu_s"] / k,
        }
        for r in floor["records"]
    }


def floor_sums(floor: dict) -> dict[str, tuple[float, float]]:
    """Per-scan (wall, CPU) of the floor, the extended floor and the in-process task time."""
    per = _per_scan(floor)

    def total(names, kind="prim"):
        sel = [v for (s, kd, n), v in per.items() if kd == kind and n in names]
        return sum(v["wall_s"] for v in sel), sum(v["cpu_s"] for v in sel)

    f, e, q = total(pp.FLOOR), total(pp.EXTENDED), total(pp.QA_PRIMS)
    task = total(("execute_task (whole task)",), kind="part")
    # cache + I/O of the runner (everything it does besides calling run(); QA PNG files included)
    io_parts = (
        "keys (scan hash, config)", "cache lookup", "load scan (OBJ + texture)", "npz write",
        "fsync of the entry's files", "PLY export", "QA PNG encode + write",
    ) + tuple(f"load {s} output" for s in STAGES)  # fmt: skip
    io = total(io_parts, kind="part")
    write, save = (
        total(("cache write (save + meta + fsync + rename)",), "part"),
        total(("Output.save (all files)",), "part"),
    )
    io = (io[0] + write[0] - save[0], io[1] + write[1] - save[1])  # + meta.json and the rename
    return {
        "floor": f,
        "extended": (f[0] + e[0], f[1] + e[1]),
        "all_prims": (f[0] + e[0] + q[0], f[1] + e[1] + q[1]),
        "in_process": task,
        "cache_io": io,
    }


# --------------------------------------------------------------------------- tables


def _mib(kb: float) -> str:
    return f"{kb / 1024:.0f}"


def table_runs(runs: list[dict]) -> None:
    print("\n### 1. Pipeline runs (fresh cache each)\n")
    print(
        "| scans | workers | wall s | stages s | scans/min | CPU s/scan | CPU/wall | peak RSS main MiB "
        "| peak RSS per worker MiB | CPU s per worker | rusage max RSS MiB | load 1/5/15 before "
        "| load 1-min after | failed |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in runs:
        main = [p for p in r["procs"] if p["role"] == "main"]
        workers = [p for p in r["procs"] if p["role"] == "worker"]
        stages = sum(r["stage_wall_s"].values())
        rss_main = _mib(main[0]["hwm_kb"]) if main else "-"
        rss_w = ", ".join(_mib(p["hwm_kb"]) for p in workers) or "(in main)"
        cpu_w = ", ".join(f"{p['cpu_s']:.0f}" for p in workers) or "-"
        load = "/".join(f"{x:.2f}" for x in r["load_before"])
        failed = f"{r['failed']}" + ("" if r["rc"] == 0 else f" (rc {r['rc']})")
        print(
            f"| {r['scans']} | {r['workers']} | {r['wall_s']:.1f} | {stages:.1f} | "
            f"{60 * r['scans'] / r['wall_s']:.2f} | {r['cpu_s'] / r['scans']:.2f} | "
            f"{r['cpu_s'] / r['wall_s']:.2f} | {rss_main} | {rss_w} | {cpu_w} | {_mib(r['ru_maxrss_kb'])} | "
            f"{load} | {r['load_after'][0]:.2f} | {failed} |"
        )


def table_stages(runs: list[dict]) -> None:
    print("\n### Stage s per scan, summed over the scans (share of the total)\n")
    print("| scans | workers | " + " | ".join(STAGES) + " |")
    print("|---|---|" + "---|" * len(STAGES))
    for r in runs:
        tot = sum(r["stage_wall_s"].values()) or 1.0
        walls = [r["stage_wall_s"].get(s, 0.0) for s in STAGES]
        cells = [f"{w / r['scans']:.2f} ({100 * w / tot:.0f} %)" for w in walls]
        print(f"| {r['scans']} | {r['workers']} | " + " | ".join(cells) + " |")


def table_cache(runs: list[dict]) -> None:
    r = max(runs, key=lambda r: r["scans"])
    print(f"\n### Cache bytes per scan (run of {r['scans']} scans, {r['workers']} worker(s)), MB = 1e6 B\n")
    kinds = sorted({k for v in r["cache_bytes"].values() for k in v})
    print("| stage | " + " | ".join(kinds) + " | total MB/scan |")
    print("|---|" + "---|" * (len(kinds) + 1))
    grand = 0
    for s in STAGES:
        b = r["cache_bytes"].get(s, {})
        grand += sum(b.values())
        cells = [f"{b.get(k, 0) / r['scans'] / 1e6:.3f}" for k in kinds]
        print(f"| {s} | " + " | ".join(cells) + f" | {sum(b.values()) / r['scans'] / 1e6:.2f} |")
    print(f"| all | {' | '.join('' for _ in kinds)} | {grand / r['scans'] / 1e6:.2f} |")


def table_scaling(runs: list[dict]) -> None:
    print("\n### 3. Scaling 1 -> 2 workers\n")
    print(
        "| scans | wall s, 1 w | wall s, 2 w | speed-up (wall) | stage s per scan, 1 w / 2 w "
        "| load before (1 w/2 w) |"
    )
    print("|---|---|---|---|---|---|")
    by = {(r["scans"], r["workers"]): r for r in runs}
    for n in sorted({r["scans"] for r in runs}):
        a, b = by.get((n, 1)), by.get((n, 2))
        if not (a and b):
            continue
        sa, sb = sum(a["stage_wall_s"].values()) / n, sum(b["stage_wall_s"].values()) / n
        print(
            f"| {n} | {a['wall_s']:.1f} | {b['wall_s']:.1f} | {a['wall_s'] / b['wall_s']:.2f} | "
            f"{sa:.2f} / {sb:.2f} | {a['load_before'][0]:.2f} / {b['load_before'][0]:.2f} |"
        )
    print(
        "\n(stage s per scan: the time a scan's stages take inside its worker; with 2 workers each "
        "scan takes longer, the two workers sharing caches and memory bandwidth.)"
    )


def table_floor(floor: dict, runs: list[dict]) -> None:
    per = _per_scan(floor)
    k = floor["n_scans"]
    print(f"\n### 2. Primitive floor per scan (in-process, {k} scans after a warm-up scan)\n")
    print(
        f"load before: {floor['load_before'][0]:.2f}; scans {', '.join(floor['scan_ids'])} "
        f"(warm-up {floor['warmup_scan']})\n"
    )
    print("| stage | primitive | calls/scan | wall ms/scan | CPU ms/scan | counted in |")
    print("|---|---|---|---|---|---|")
    for s in STAGES:
        for (st, kind, name), v in sorted(per.items()):
            if st != s or kind not in ("prim", "nested"):
                continue
            where = (
                "floor"
                if kind == "prim" and name in pp.FLOOR
                else "extended"
                if kind == "prim" and name in pp.EXTENDED
                else "QA (not floor)"
                if name in pp.QA_PRIMS
                else "nested (inside a timed primitive)"
            )
            ms = f"{1000 * v['wall_s']:.0f} | {1000 * v['cpu_s']:.0f}"
            print(f"| {s} | {name} | {v['calls']:.1f} | {ms} | {where} |")
    sums = floor_sums(floor)
    (fw, fc), (ew, ec), (tw, tc) = sums["floor"], sums["extended"], sums["in_process"]
    (aw, ac), (iw, ic) = sums["all_prims"], sums["cache_io"]
    print("\n| per scan | wall s | CPU s |")
    print("|---|---|---|")
    print(f"| floor (the listed primitives) | {fw:.2f} | {fc:.2f} |")
    print(
        f"| extended floor (+ render setup, embree lifts, sample views, fit closest) | {ew:.2f} | {ec:.2f} |"
    )
    print(f"| every primitive call (extended + the QA images' igl calls) | {aw:.2f} | {ac:.2f} |")
    print(f"| in-process pipeline, steady state (sum of execute_task) | {tw:.2f} | {tc:.2f} |")
    print(f"| in-process total vs floor | {tw / fw - 1:+.0%} | {tc / fc - 1:+.0%} |")
    print(f"| in-process total vs every primitive call | {tw / aw - 1:+.0%} | {tc / ac - 1:+.0%} |")
    print(
        f"| of which cache + I/O (keys, lookups, scan parse, upstream loads, npz/PLY/PNG writes, "
        f"meta, fsync, rename) | {iw:.2f} ({iw / aw:+.0%}) | {ic:.2f} ({ic / ac:+.0%}) |"
    )
    gw, gc = tw - aw - iw, tc - ac - ic
    print(
        f"| of which stage code around the primitives (numpy glue, QA image building) "
        f"| {gw:.2f} ({gw / aw:+.0%}) | {gc:.2f} ({gc / ac:+.0%}) |"
    )
    print(
        "\n| pipeline run (the CLI, start-up included) | s/scan (wall) | vs floor, wall "
        "| vs every primitive call, wall | CPU s/scan | vs every primitive call, CPU |"
    )
    print("|---|---|---|---|---|---|")
    for r in runs:
        ws, cs = r["wall_s"] / r["scans"], r["cpu_s"] / r["scans"]
        tag = f"{r['scans']} scans, {r['workers']} worker(s)"
        if r["workers"] == 1:
            ratios = f"{ws / fw - 1:+.0%} | {ws / aw - 1:+.0%} | {cs:.2f} | {cs / ac - 1:+.0%}"
            print(f"| {tag} | {ws:.2f} | {ratios} |")
        else:  # wall per scan is throughput here: compare the CPU
            print(f"| {tag} (throughput) | {ws:.2f} | - | - | {cs:.2f} | {cs / ac - 1:+.0%} |")
    one = [r for r in runs if r["workers"] == 1]
    if one:
        stage_s = ", ".join(f"{sum(r['stage_wall_s'].values()) / r['scans']:.2f}" for r in one)
        print(
            f"\nThe in-process steady state ({tw:.2f} s per scan) is {k} scans under the probe (a timer "
            f"around every primitive and runner step); the 1-worker CLI runs' stages take {stage_s} s "
            "per scan unprobed, over all their scans. The CLI rows are the overhead to read."
        )

    print("\n### Where the non-primitive time goes (in-process, ms per scan, wall)\n")
    parts = [
        "execute_task (whole task)", "stage run()", "keys (scan hash, config)", "cache lookup",
        "load scan (OBJ + texture)", "get FLAME model (memoised)",
        "cache write (save + meta + fsync + rename)",
        "Output.save (all files)", "npz write", "fsync of the entry's files", "QA image build",
        "QA PNG encode + write", "QA PNG decode (on load)", "PLY export",
    ]  # fmt: skip
    loads = [f"load {s} output" for s in STAGES]
    print("| stage | " + " | ".join(parts) + " | upstream loads | run() minus outer primitives |")
    print("|---|" + "---|" * (len(parts) + 2))
    for s in STAGES:
        cell = {n: v["wall_s"] for (st, kd, n), v in per.items() if st == s and kd == "part"}
        prims = sum(v["wall_s"] for (st, kd, n), v in per.items() if st == s and kd == "prim")
        up = sum(cell.get(n, 0.0) for n in loads)
        print(
            f"| {s} | "
            + " | ".join(f"{1000 * cell.get(n, 0.0):.0f}" for n in parts)
            + f" | {1000 * up:.0f} | {1000 * (cell.get('stage run()', 0.0) - prims):.0f} |"
        )
    print("\nOutput.load, best of 3 on one entry (ms), and the decode time of the entry's PNGs:")
    for s, v in floor["artifacts"].items():
        ms = f"load {1000 * v['load_wall_s']:.0f} ms, PNG decode {1000 * v['png_decode_wall_s']:.0f} ms"
        print(f"- {s}: {ms} ({', '.join(v['pngs']) or 'no PNG'})")

    print("\n### Per-process start-up (fresh process, paid once per worker)\n")
    print("| item | wall s | CPU s |")
    print("|---|---|---|")
    for name, v in floor["startup"].items():
        print(f"| {name} | {v['wall_s']:.2f} | {v['cpu_s']:.2f} |")
    steady = sum(floor["stage_wall_s"].values()) / k
    print(f"| first scan after that (warm-up, all 5 stages) | {floor['warmup_wall_s']:.2f} | |")
    print(f"| a steady-state scan (mean of {k}) | {steady:.2f} | |")


def report(results: list[dict]) -> None:
    runs = sorted(
        [r for res in results for r in res.get("runs", [])], key=lambda r: (r["scans"], r["workers"])
    )
    floors = [res["floor"] for res in results if res.get("floor")]
    print("\n## headprep pipeline benchmark\n")
    for res in results:
        print(f"- {res.get('started', '?')}: {res.get('machine', '')}")
    if runs:
        table_runs(runs)
        table_stages(runs)
        table_cache(runs)
    if floors:
        table_floor(floors[-1], runs)
    if runs:
        table_scaling(runs)
    dense = [r for res in results for r in res.get("dense", [])]
    if dense:
        project = next((res["project"] for res in results if res.get("project")), [2310, 300_000, 16])
        table_sizes(size_figures(runs, dense, *project))


def machine() -> str:
    import platform

    return f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, {uptime()}"


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--floor-worker":
        floor_worker(sys.argv[2:])
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, nargs="*", default=[8, 32], help="part 1 sizes (none: skip it)")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--floor-scans", type=int, default=3, help="K scans for part 2 (0: skip it)")
    ap.add_argument("--seed", type=int, default=0, help="demo data seed")
    ap.add_argument("--work", type=Path, default=None, help="work folder (default: a new one in /tmp)")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    ap.add_argument("--keep-cache", action="store_true", help="keep each run's cache")
    ap.add_argument("--report", type=Path, nargs="+", default=None, help="print tables of saved results")
    ap.add_argument("--faces", type=int, nargs="*", default=[], help="part 4: scan sizes (faces)")
    ap.add_argument("--face-scans", type=int, default=3, help="part 4: scans per size (the first warms up)")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="config override passed to every 'headprep run' (repeatable)")  # fmt: skip
    ap.add_argument("--project-scans", type=int, default=2310)
    ap.add_argument("--project-faces", type=int, default=300_000)
    ap.add_argument("--project-cores", type=int, default=16)
    args = ap.parse_args()
    SETS[:] = args.sets
    if args.report:
        report([json.loads(p.read_text()) for p in args.report])
        return
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_pipeline_"))
    work.mkdir(parents=True, exist_ok=True)
    res = {
        "started": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": machine(),
        "runs": [],
        "floor": None,
        "dense": [],
        "project": [args.project_scans, args.project_faces, args.project_cores],
    }
    print(f"work folder {work}; {res['machine']}", flush=True)
    demo = ensure_demo(work, max(args.scans + [args.floor_scans + 1, args.face_scans]), args.seed)

    def save():
        if args.json:
            args.json.write_text(json.dumps(res, indent=1))

    if args.floor_scans > 0:
        man = subset_manifest(demo, args.floor_scans + 1)
        res["floor"] = run_floor(man, work, args.floor_scans)
        fw, fc = floor_sums(res["floor"])["floor"]
        print(f"floor: {fw:.2f} s wall, {fc:.2f} s CPU per scan ({uptime()})", flush=True)
        save()
    for n in args.scans:
        man = subset_manifest(demo, n)
        for w in args.workers:
            cache = work / f"cache-{n}-w{w}"
            r = run_cli(man, cache, n, w, work / f"log-{n}-w{w}.txt")
            res["runs"].append(r)
            print(
                f"{n} scans, {w} worker(s): {r['wall_s']:.1f} s, {60 * n / r['wall_s']:.2f} scans/min, "
                f"rc {r['rc']}; {r['uptime_after']}",
                flush=True,
            )
            save()  # before the (slow, ~12 GB at 128 scans) cache removal
            if not args.keep_cache:
                shutil.rmtree(cache, ignore_errors=True)
    for nf in args.faces:
        root = ensure_dense(work, demo, nf, args.face_scans, args.seed)
        cache = work / f"cache-dense-{nf}"
        r = run_cli(root / "manifest.csv", cache, args.face_scans, 1, work / f"log-dense-{nf}.txt")
        r["faces"] = nf
        res["dense"].append(r)
        print(
            f"{nf} faces x {args.face_scans}: {r['wall_s']:.1f} s, rc {r['rc']}; {r['uptime_after']}",
            flush=True,
        )
        save()
        if not args.keep_cache:
            shutil.rmtree(cache, ignore_errors=True)
    report([res])


if __name__ == "__main__":
    main()
