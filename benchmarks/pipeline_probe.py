"""Measurement helpers of ``bench_pipeline.py`` (benchmark code, not part of the library).

- :class:`ProcTree`: samples a process and its descendants from ``/proc`` (VmHWM = peak RSS,
  CPU ticks, role: main / spawn worker / resource tracker) on a background thread.
- :class:`Probe` + :func:`install`: wraps library primitives (dlib, render backend calls,
  libigl, embree, the fit's LM solver) and the runner's steps (keys, loads, ``run``, saves,
  QA images, fsync) with wall + process-CPU timers, attributed to the stage that is running.
  A primitive called inside another timed primitive is recorded as ``nested`` and counted
  once (e.g. embree casts inside a render call, closest points inside the LM solver).
- :func:`floor_measure`: part 2 of the benchmark, in this process: start-up costs, one
  warm-up scan, then K scans through the in-process runner with the probe installed.
- :func:`cache_sizes`: bytes per stage and file kind of a cache folder.

Only stdlib at import time: the driver imports this module before it decides whether the
library is imported in this process at all.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import threading
import time
from collections import defaultdict
from pathlib import Path

CLK_TCK = os.sysconf("SC_CLK_TCK")


# --------------------------------------------------------------------------- /proc sampling


def _children(pid: int) -> list[int]:
    out: list[int] = []
    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{tid}/children") as fh:
                out += [int(x) for x in fh.read().split()]
    except OSError:
        pass
    return out


def _descendants(root: int) -> list[int]:
    seen, todo = [], [root]
    while todo:
        pid = todo.pop()
        seen.append(pid)
        todo += _children(pid)
    return seen


def _read_status(pid: int) -> dict[str, int]:
    vals = {}
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith(("VmHWM:", "VmRSS:")):
                k, v = line.split(":", 1)
                vals[k] = int(v.split()[0])  # kB
    return vals


def _read_cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as fh:
        rest = fh.read().rsplit(")", 1)[1].split()
    return (int(rest[11]) + int(rest[12])) / CLK_TCK  # utime + stime


def _role(pid: int, root: int) -> str:
    if pid == root:
        return "main"
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            cmd = fh.read().replace(b"\0", b" ")
    except OSError:
        return "?"
    if b"resource_tracker" in cmd:
        return "tracker"
    if b"spawn_main" in cmd or b"multiprocessing" in cmd:
        return "worker"
    return "child"


class ProcTree(threading.Thread):
    """Sample VmHWM / CPU of ``root`` and its descendants every ``interval`` s until stopped.

    VmHWM is the kernel's high-water mark of the resident set, so the last sample of a
    process is its peak up to at most ``interval`` before it exited.
    """

    def __init__(self, root: int, interval: float = 0.25, series_every: float = 1.0) -> None:
        super().__init__(daemon=True)
        self.root, self.interval, self.series_every = root, interval, series_every
        self.procs: dict[int, dict] = {}
        self._halt = threading.Event()
        self._t0 = time.perf_counter()
        self._last_series = -1e9

    def run(self) -> None:
        while not self._halt.is_set():
            self.sample()
            self._halt.wait(self.interval)

    def sample(self) -> None:
        """One sweep; every ``series_every`` s also append [t, VmRSS kB, VmHWM kB] per process
        (t: seconds since the watch started)."""
        t = time.perf_counter() - self._t0
        keep = t - self._last_series >= self.series_every
        if keep:
            self._last_series = t
        for pid in _descendants(self.root):
            try:
                st, cpu = _read_status(pid), _read_cpu_s(pid)
            except (OSError, IndexError, ValueError):
                continue  # exited between listing and reading
            if "VmHWM" not in st:  # zombie
                continue
            p = self.procs.setdefault(
                pid, {"pid": pid, "role": _role(pid, self.root), "hwm_kb": 0, "cpu_s": 0.0, "series": []}
            )
            p["hwm_kb"] = max(p["hwm_kb"], st["VmHWM"])
            p["cpu_s"] = max(p["cpu_s"], cpu)
            if keep:
                p["series"].append([round(t, 2), st["VmRSS"], st["VmHWM"]])

    def stop(self) -> dict[int, dict]:
        self._halt.set()
        self.join()
        return self.procs


# --------------------------------------------------------------------------- cache sizes


def _kind(name: str) -> str:
    if name == "artifact.npz":
        return "npz"
    return name.rsplit(".", 1)[-1] if "." in name else "other"


def cache_sizes(root: Path) -> dict[str, dict[str, int]]:
    """stage -> {file kind (npz, png, ply, json): bytes} (apparent sizes; ``runs`` left out)."""
    out: dict[str, dict[str, int]] = {}
    for stage_dir in sorted(Path(root).iterdir()):
        if not stage_dir.is_dir() or stage_dir.name == "runs":
            continue
        sizes: dict[str, int] = defaultdict(int)
        for dirpath, _, files in os.walk(stage_dir):
            for f in files:
                sizes[_kind(f)] += os.path.getsize(os.path.join(dirpath, f))
        out[stage_dir.name] = dict(sizes)
    return out


# --------------------------------------------------------------------------- probe


class Probe:
    """Timers keyed by (stage, kind, name) -> [calls, wall s, CPU s].

    kind: ``prim`` (an outermost primitive call), ``nested`` (a primitive inside another
    primitive) or ``part`` (a runner / save / load step; these overlap each other freely).
    """

    def __init__(self) -> None:
        self.stage = "-"
        self.depth = 0
        self.rec: dict[tuple[str, str, str], list] = defaultdict(lambda: [0, 0.0, 0.0])

    def wrap(self, kind: str, name: str, fn, name_of=None):
        probe = self

        @functools.wraps(fn)
        def timed(*args, **kwargs):
            label = name_of(args) if name_of else name
            prim = kind == "prim"
            outer = prim and probe.depth == 0
            probe.depth += prim
            w, c = time.perf_counter(), time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                dw, dc = time.perf_counter() - w, time.process_time() - c
                probe.depth -= prim
                r = probe.rec[(probe.stage, "prim" if outer else ("nested" if prim else kind), label)]
                r[0] += 1
                r[1] += dw
                r[2] += dc

        return timed

    def table(self) -> list[dict]:
        return [
            {"stage": s, "kind": k, "name": n, "calls": v[0], "wall_s": v[1], "cpu_s": v[2]}
            for (s, k, n), v in sorted(self.rec.items())
        ]


# Names of the primitives that make up the floor (the brief's list) and the extended floor.
FLOOR = (
    "render backend call (per view)",
    "dlib detect",
    "dlib 68 predictor",
    "fit LM solver",
    "igl winding tree build",
    "igl fast_winding_number (occupancy)",
    "igl AABB build",
    "igl AABB squared_distance",
)
EXTENDED = (
    "render setup (SceneData + backend)",
    "embree BVH build",
    "embree ray cast",
    "sample ortho views (embree)",
    "igl point_mesh_squared_distance (fit)",
)
QA_PRIMS = ("igl fast_winding_number (QA slice)", "igl point_mesh_squared_distance (QA points)")


def install(probe: Probe) -> None:
    """Wrap the library's primitives and runner steps with ``probe`` timers (in place)."""
    import igl
    import trimesh

    from headprep import cache as cache_mod
    from headprep.fit import pipeline as fit_pipeline
    from headprep.fit import qa as fit_qa
    from headprep.geometry import raycast, winding
    from headprep.imaging import backends as rb
    from headprep.imaging import face2d
    from headprep.imaging import qa as qa_images
    from headprep.pipeline import runner
    from headprep.stages import fit_flame, landmarks, output_io, render, sample, skin_targets

    P = probe.wrap
    # ---- primitives (models are loaded here, outside the timers: see startup costs)
    det_run = P("prim", "dlib detect", face2d._detector().run)
    pred = P("prim", "dlib 68 predictor", face2d._predictor())

    class _Det:
        run = staticmethod(det_run)

    face2d._detector = lambda: _Det
    face2d._predictor = lambda: pred
    for cls in (rb.PyrenderBackend, rb.EmbreeBackend):
        cls.render = P("prim", "render backend call (per view)", cls.render)
    rb.SceneData = P("prim", "render setup (SceneData + backend)", rb.SceneData)
    rb.make_backend = P("prim", "render setup (SceneData + backend)", rb.make_backend)
    qa_q = sample.Config().qa_slice_size ** 2
    # the sample stage's winding numbers go through one libigl FastWindingNumberBVH per scan
    winding.WindingTree.__init__ = P("prim", "igl winding tree build", winding.WindingTree.__init__)
    winding.WindingTree.__call__ = P(
        "prim",
        "",
        winding.WindingTree.__call__,
        name_of=lambda a: (
            "igl fast_winding_number (QA slice)"
            if len(a[1]) == qa_q
            else "igl fast_winding_number (occupancy)"
        ),
    )
    n_fit = fit_flame.Config().n_samples
    igl.point_mesh_squared_distance = P(
        "prim",
        "",
        igl.point_mesh_squared_distance,
        name_of=lambda a: (
            "igl point_mesh_squared_distance (QA points)"
            if len(a[0]) > n_fit
            else "igl point_mesh_squared_distance (fit)"
        ),
    )

    class _AABB(igl.AABB):
        pass

    _AABB.init = P("prim", "igl AABB build", igl.AABB.init)
    _AABB.squared_distance = P("prim", "igl AABB squared_distance", igl.AABB.squared_distance)
    igl.AABB = _AABB
    fit_pipeline.solve = P("prim", "fit LM solver", fit_pipeline.solve)
    raycast.MeshRaycaster.__init__ = P("prim", "embree BVH build", raycast.MeshRaycaster.__init__)
    raycast.MeshRaycaster.cast_raw = P("prim", "embree ray cast", raycast.MeshRaycaster.cast_raw)
    sample.render_yaw_views = P("prim", "sample ortho views (embree)", sample.render_yaw_views)

    # ---- runner steps
    orig_exec = runner._execute_stage
    timed_exec = P("part", "execute_task (whole task)", orig_exec)

    def execute_stage(stage, *args):
        probe.stage = stage
        try:
            return timed_exec(stage, *args)
        finally:
            probe.stage = "-"

    runner._execute_stage = execute_stage
    runner.stage_keys = P("part", "keys (scan hash, config)", runner.stage_keys)
    runner._load_row = P("part", "load scan (OBJ + texture)", runner._load_row)
    runner._flame = P("part", "get FLAME model (memoised)", runner._flame)
    cache_mod.Cache.lookup = P("part", "cache lookup", cache_mod.Cache.lookup)
    cache_mod.Cache.write = P("part", "cache write (save + meta + fsync + rename)", cache_mod.Cache.write)
    cache_mod._fsync_tree = P("part", "fsync of the entry's files", cache_mod._fsync_tree)
    specs = {}
    orig_get_spec = runner.get_spec

    def get_spec(name):
        if name not in specs:
            spec = orig_get_spec(name)
            specs[name] = dataclasses.replace(spec, run=P("part", "stage run()", spec.run))
        return specs[name]

    runner.get_spec = get_spec
    for mod in (render, landmarks, fit_flame, sample, skin_targets):
        out = mod.Output
        out.load = classmethod(P("part", f"load {out.STAGE} output", out.load.__func__))
        out.save = P("part", "Output.save (all files)", out.save)
    output_io.save_npz = P("part", "npz write", output_io.save_npz)
    # QA images: building them (inside run() or save()) and PNG encode / decode
    render.contact_sheet = P("part", "QA image build", render.contact_sheet)
    render.write_png = P("part", "QA PNG encode + write", render.write_png)
    orig_tiles = landmarks._tiles
    landmarks._tiles = P("part", "QA image build", lambda *a: list(orig_tiles(*a)))
    landmarks.contact_sheet = P("part", "QA image build", landmarks.contact_sheet)
    output_io.write_png = P("part", "QA PNG encode + write", output_io.write_png)  # Png sidecars
    output_io.read_png = P("part", "QA PNG decode (on load)", output_io.read_png)
    qa_images.write_png = P("part", "QA PNG encode + write", qa_images.write_png)
    sample.qa_sample_image = P("part", "QA image build", sample.qa_sample_image)
    fit_qa.render_qa = P("part", "QA image build", fit_qa.render_qa)
    trimesh.exchange.ply.export_ply = P("part", "PLY export", trimesh.exchange.ply.export_ply)


# --------------------------------------------------------------------------- part 2


def _t(fn):
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w, time.process_time() - c


def startup_costs(config_path: Path):
    """One-off costs every worker process pays, as {item: (wall s, CPU s)}, and the loaded
    config. Call first in a fresh process (nothing of headprep imported yet)."""
    res = {}

    def imports():
        import headprep.fit.pipeline  # noqa: F401
        import headprep.pipeline.config  # noqa: F401  (imports every stage's Config: pydantic, torch, ...)
        import headprep.pipeline.executors  # noqa: F401
        import headprep.pipeline.runner  # noqa: F401
        from headprep.stages import STAGE_ORDER, get_spec

        for s in STAGE_ORDER:
            get_spec(s)

    _, w, c = _t(imports)
    res["imports (config, runner, 5 stage modules: torch, igl, dlib, trimesh, ...)"] = (w, c)
    from headprep.imaging import backends as rb
    from headprep.imaging import face2d
    from headprep.pipeline import runner
    from headprep.pipeline.config import load_config

    cfg = load_config(config_path)
    flame_json = cfg.flame.model_dump_json()
    _, w, c = _t(lambda: (runner._flame(flame_json), runner._flame_hash(flame_json)))
    res[f"FLAME model ({cfg.flame.source}) build + content hash"] = (w, c)
    _, w, c = _t(lambda: (face2d._detector(), face2d._predictor()))
    res["dlib detector + 68 predictor load"] = (w, c)
    if cfg.render.backend in ("auto", "pyrender"):
        ok, w, c = _t(rb.gl_available)
        res[f"GL context ({rb.gl_platform() or 'none'}){'' if ok else ' FAILED'}"] = (w, c)
    return res, cfg


def _subset_rows(manifest, n: int):
    from headprep.pipeline.runner import select_rows

    rows = select_rows(manifest)
    if len(rows) < n:
        raise SystemExit(f"the demo set has {len(rows)} scans, the floor needs {n}")
    return rows[:n]


def floor_measure(manifest_path: Path, config_path: Path, cache_root: Path, n_scans: int) -> dict:
    """Part 2: start-up costs, a warm-up scan, then ``n_scans`` scans in this process with the
    probe installed. Returns JSON-able figures (totals over the timed scans)."""
    t_proc = time.perf_counter()
    startup, cfg = startup_costs(config_path)
    from headprep.pipeline.executors import InProcess
    from headprep.pipeline.runner import run_pipeline
    from headprep.scan.manifest import read_manifest
    from headprep.stages import STAGE_ORDER

    probe = Probe()
    install(probe)
    manifest = read_manifest(manifest_path)
    rows = _subset_rows(manifest, n_scans + 1)
    stages = list(STAGE_ORDER)
    ex = InProcess()
    w0 = time.perf_counter()
    warm = run_pipeline(stages, cfg, manifest, cache_root, executor=ex, rows=rows[:1])
    warm_s = time.perf_counter() - w0
    probe.rec.clear()
    w0, c0 = time.perf_counter(), time.process_time()
    summ = run_pipeline(stages, cfg, manifest, cache_root, executor=ex, rows=rows[1:])
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    failed = [f for s in warm + summ for f in s.failed]
    return {
        "n_scans": n_scans,
        "scan_ids": [r.scan_id for r in rows[1:]],
        "warmup_scan": rows[0].scan_id,
        "warmup_wall_s": warm_s,
        "warmup_stage_wall_s": {s.stage: s.wall_s for s in warm},
        "startup": {k: {"wall_s": w, "cpu_s": c} for k, (w, c) in startup.items()},
        "wall_s": wall,
        "cpu_s": cpu,
        "stage_wall_s": {s.stage: s.wall_s for s in summ},
        "failed": failed,
        "records": probe.table(),
        "process_wall_s": time.perf_counter() - t_proc,
        "loadavg": os.getloadavg(),
        "artifacts": artifact_io(cache_root, stages),
    }


def artifact_io(cache_root: Path, stages: list[str], repeat: int = 3) -> dict:
    """Per stage, on one committed entry: best-of-``repeat`` Output.load wall s and the PNG
    decode time of its QA images (the loads run again for every downstream stage)."""
    from PIL import Image

    from headprep.stages import get_spec

    out = {}
    for s in stages:
        entries = sorted(p.parent for p in (Path(cache_root) / s).glob("*/*/meta.json"))
        if not entries:
            continue
        d = entries[-1]
        cls = get_spec(s).output_cls
        load = min(_t(lambda c=cls, p=d: c.load(p))[1] for _ in range(repeat))
        pngs = sorted(d.glob("*.png"))
        dec = sum(
            min(_t(lambda p=p: Image.open(p).convert("RGB").load())[1] for _ in range(repeat)) for p in pngs
        )
        out[s] = {"load_wall_s": load, "png_decode_wall_s": dec, "pngs": [p.name for p in pngs]}
    return out
