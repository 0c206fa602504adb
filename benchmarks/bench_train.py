"""Stage-1 training speed: the tiny and the reference configs on the CPU, or the reference
size on a GPU with fp32 vs bf16.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_train.py [--steps 5] [--ref-batch 2]
    .venv/bin/python benchmarks/bench_train.py --device cuda [--steps 20] [--json out.json]

**CPU** (default): the tiny config, then the reference config at its full network and point
sizes (2000 + 250 points per scan, 50 Broyden steps) with ``--ref-batch`` scans per step
(default 2: a CPU cannot do 32 in reasonable time); scans/s is printed so it can be scaled.

**CUDA** (``--device cuda``; skipped with a message and exit status 0 when no CUDA device is
visible): the reference config at the reference size, ``--ref-batch`` (default 32) scans per
step on this one GPU (= one rank of ``torchrun``), 2000 + 250 points each, trained for
``--steps`` steps twice from the same initialisation on the same batches, once in fp32 (the
reproduction default) and once with ``train.precision = "bf16"``. Printed per precision:
s/step (mean and median over the timed steps; CUDA-synchronised), peak GPU memory
(``torch.cuda.max_memory_allocated`` / ``max_memory_reserved``, reset per run), the fraction
of the occupancy points whose root converged (mean over the steps and at the last step),
and the loss terms; then |fp32 - bf16| of each term at the first step (same weights: the
rounding alone) and at step N (after N steps of each: the trajectories' drift). Whether
TF32 is allowed is printed too (it affects "fp32" convolutions on Ampere and later).

Data: synthetic posed scans of the FLAME stand-in (``--flame standin``, ~5k vertices like
FLAME) or of the small random model (``--flame random``), ``--scans`` of them (default: the
batch size). One warm-up step is not timed. ``--objective`` picks the stage-1 objective
(``paper`` or ``reference-code``); ``--pretrain`` times first-epoch steps (bone losses on).

Peak memory on the CPU: the process's peak resident set (``resource.getrusage``; a
high-water mark over the whole process, so the reference figure includes the tiny run's).
"""

import argparse
import json
import resource
import statistics
import sys
import time

import torch

from headprep.flame.standin import make_standin
from headprep.flame.toy import random_flame_model
from headprep.model.ganhead import GANHead, count_parameters
from headprep.train.dataset import Stage1Dataset, StepSampler, collate
from headprep.train.loop import lr_at, make_optimizer
from headprep.train.run_config import Stage1RunConfig
from headprep.train.synthetic import synthetic_scans


def peak_rss_mib() -> float:
    """Peak resident set of this process in MiB (ru_maxrss is KiB on Linux, bytes on macOS)."""
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / 2**20 if sys.platform == "darwin" else rss / 2**10


def make_dataset(cfg: Stage1RunConfig, flame, n_scans: int) -> Stage1Dataset:
    tc = cfg.train
    scans = synthetic_scans(
        flame, n_scans, seed=0, n_near=4 * tc.points_near, n_uniform=4 * tc.points_uniform, with_nn=False
    )
    return Stage1Dataset.from_scans(scans, tc.points_near, tc.points_uniform)


def train_steps(
    cfg: Stage1RunConfig, flame, ds: Stage1Dataset, steps: int, device: torch.device, pretrain: bool
) -> dict:
    """``steps + 1`` training steps as the trainer does them (the first one untimed).

    Returns s/step of each timed step, the per-step loss dicts (floats), the parameter count
    and, on CUDA, the peak allocated / reserved memory in MiB.
    """
    tc = cfg.train
    cuda = device.type == "cuda"
    if cuda:
        torch.cuda.synchronize(device)
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)
    torch.manual_seed(tc.seed)
    model = GANHead(cfg.model, flame, len(ds), tc).to(device)
    opt = make_optimizer(tc, model.parameters())
    sampler = StepSampler(len(ds), tc.batch_size, tc.passes_per_epoch, tc.seed, 0, steps + 1)
    times, terms = [], []
    for step in range(steps + 1):
        batch = collate([ds[k] for k in sampler.batch(step)]).to(device)
        if cuda:
            torch.cuda.synchronize(device)
        t0 = time.perf_counter()
        for group in opt.param_groups:
            group["lr"] = lr_at(tc.lr, tc.lr_final_frac, step, steps + 1, tc.lr_decay_start)
        out = model(batch, pretrain=pretrain)
        opt.zero_grad(set_to_none=True)
        out["loss"].backward()
        if tc.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
        opt.step()
        if cuda:
            torch.cuda.synchronize(device)
        if step > 0:
            times.append(time.perf_counter() - t0)
        terms.append({k: float(v.detach()) for k, v in out.items()})
    res = {"s_per_step": times, "terms": terms, "params": count_parameters(model)}
    if cuda:
        res["peak_alloc_mib"] = torch.cuda.max_memory_allocated(device) / 2**20
        res["peak_reserved_mib"] = torch.cuda.max_memory_reserved(device) / 2**20
    return res


def bench_cpu(
    name: str, cfg: Stage1RunConfig, flame, steps: int, device: torch.device, pretrain: bool
) -> None:
    tc = cfg.train
    ds = make_dataset(cfg, flame, tc.batch_size)
    r = train_steps(cfg, flame, ds, steps, device, pretrain)
    dt = sum(r["s_per_step"]) / steps
    pts = tc.points_near + tc.points_uniform
    last = r["terms"][-1]
    gpu = f", GPU peak {r['peak_alloc_mib']:.0f} MiB" if "peak_alloc_mib" in r else ""
    print(
        f"{name:10s} params {r['params']:>9,d}  batch {tc.batch_size:2d} x {pts} pts  "
        f"{1 / dt:7.3f} steps/s  {tc.batch_size / dt:7.3f} scans/s  "
        f"({dt * 1e3:.0f} ms/step, loss {last['loss']:.4f}, roots {last['frac_root']:.3f}; "
        f"peak RSS {peak_rss_mib():.0f} MiB{gpu})"
    )


def with_train(cfg: Stage1RunConfig, **update) -> Stage1RunConfig:
    return cfg.model_copy(update={"train": cfg.train.model_copy(update=update)})


def bench_cuda(args, flame, device: torch.device, preset: str = "reference") -> dict:
    """Reference size on one GPU: fp32, then bf16, same init and batches (see the module docstring).

    ``preset = "tiny"`` and a CPU ``device`` run the same code at the tiny size (the CPU test of
    this function; bf16 autocast is CUDA-only, so there the two runs are the same fp32 run).
    """
    cuda = device.type == "cuda"
    base = Stage1RunConfig(name="reference") if preset == "reference" else Stage1RunConfig.tiny()
    batch = args.ref_batch or (32 if preset == "reference" else base.train.batch_size)
    ref = with_train(base, batch_size=batch, objective=args.objective)
    tc = ref.train
    n_scans = args.scans or batch
    t0 = time.perf_counter()
    ds = make_dataset(ref, flame, n_scans)
    print(f"data: {n_scans} synthetic scans in {time.perf_counter() - t0:.0f} s")
    report = {
        "device": torch.cuda.get_device_name(device) if cuda else "cpu",
        "torch": torch.__version__,
        "preset": preset,
        "tf32_matmul": torch.backends.cuda.matmul.allow_tf32,
        "tf32_cudnn": torch.backends.cudnn.allow_tf32,
        "batch": batch,
        "points": [tc.points_near, tc.points_uniform],
        "steps": args.steps,
        "objective": args.objective,
        "pretrain": args.pretrain,
        "runs": {},
    }
    print(
        f"{preset} size on {report['device']}: batch {batch} x ({tc.points_near} + {tc.points_uniform}) "
        f"points, {ref.model.deformer.max_steps} Broyden steps, objective {args.objective}, "
        f"{args.steps} timed steps; TF32 matmul {report['tf32_matmul']}, cuDNN {report['tf32_cudnn']}"
    )
    for precision in ("fp32", "bf16"):
        r = train_steps(with_train(ref, precision=precision), flame, ds, args.steps, device, args.pretrain)
        s = r["s_per_step"]
        roots = [t["frac_root"] for t in r["terms"]]
        report["runs"][precision] = r | {"frac_root_mean": statistics.fmean(roots)}
        last = r["terms"][-1]
        mem = (
            f"peak GPU memory {r['peak_alloc_mib']:,.0f} MiB allocated / "
            f"{r['peak_reserved_mib']:,.0f} MiB reserved"
            if cuda
            else f"peak RSS {peak_rss_mib():,.0f} MiB"
        )
        print(
            f"{precision}: {statistics.fmean(s):.3f} s/step (median {statistics.median(s):.3f}, "
            f"{batch / statistics.fmean(s):.1f} scans/s), {mem}, points with a root "
            f"{statistics.fmean(roots):.4f} (last step {roots[-1]:.4f}), loss at step {args.steps} "
            f"{last['loss']:.6f} ({', '.join(f'{k} {last[k]:.5g}' for k in sorted(last) if k != 'loss')})"
        )
    a, b = report["runs"]["fp32"]["terms"], report["runs"]["bf16"]["terms"]
    for label, i in (("first step (same weights)", 0), (f"step {args.steps}", -1)):
        diff = {k: abs(a[i][k] - b[i][k]) for k in a[i]}
        report[f"diff_{'first' if i == 0 else 'last'}"] = diff
        rel = diff["loss"] / max(abs(a[i]["loss"]), 1e-12)
        print(
            f"|fp32 - bf16| at the {label}: loss {diff['loss']:.3g} ({rel:.2%}); "
            + ", ".join(f"{k} {diff[k]:.3g}" for k in sorted(diff) if k != "loss")
        )
    return report


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=None, help="timed steps (default 5 on CPU, 20 on CUDA)")
    ap.add_argument(
        "--ref-batch", type=int, default=None, help="reference scans/step (default 2 CPU, 32 CUDA)"
    )
    ap.add_argument("--scans", type=int, default=None, help="synthetic scans (CUDA; default the batch)")
    ap.add_argument("--flame", choices=("standin", "random"), default="standin")
    ap.add_argument("--device", choices=("auto", "cpu", "cuda"), default="cpu")
    ap.add_argument("--objective", choices=("paper", "reference-code"), default="paper")
    ap.add_argument("--pretrain", action="store_true", help="time first-epoch steps (bone losses on)")
    ap.add_argument("--json", default=None, help="CUDA: also write the figures to this JSON file")
    args = ap.parse_args()
    if args.device == "cuda" and not torch.cuda.is_available():
        print("bench_train: --device cuda but no CUDA device is visible: skipped")
        return 0
    use_cuda = args.device == "cuda" or (args.device == "auto" and torch.cuda.is_available())
    device = torch.device("cuda" if use_cuda else "cpu")
    flame = make_standin(0) if args.flame == "standin" else random_flame_model(0)
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), FLAME model {flame.name} "
        f"({flame.n_vertices} vertices), device {device}; peak RSS before training {peak_rss_mib():.0f} MiB"
    )
    if use_cuda:
        args.steps = args.steps or 20
        report = bench_cuda(args, flame, device)
        if args.json:
            with open(args.json, "w") as f:
                json.dump(report, f, indent=1)
        return 0
    steps = args.steps or 5
    tiny = with_train(Stage1RunConfig.tiny(), objective=args.objective)
    bench_cpu("tiny", tiny, flame, steps, device, args.pretrain)
    ref = with_train(
        Stage1RunConfig(name="reference"), batch_size=args.ref_batch or 2, objective=args.objective
    )
    bench_cpu("reference", ref, flame, max(1, steps // 2), device, args.pretrain)
    return 0


if __name__ == "__main__":
    sys.exit(main())
