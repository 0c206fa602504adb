"""Stage-1 training speed on the CPU: steps/s for the tiny and the reference configs.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_train.py [--steps 5] [--ref-batch 2]

The reference config runs at its full network and point sizes (2000 + 250 points per scan,
50 Broyden steps) but with ``--ref-batch`` scans per step instead of 32 (a CPU cannot do 32
in reasonable time); scans/s is printed so it can be scaled. Data: synthetic posed scans of
the FLAME stand-in (``--flame standin``, ~5k vertices like FLAME) or of the small random
model (``--flame random``). One warm-up step is not timed.

Peak memory: the process's peak resident set (``resource.getrusage(RUSAGE_SELF).ru_maxrss``;
a high-water mark over the whole process, so the reference figure includes the tiny run's)
and, on CUDA (``--device cuda``, or ``auto`` with a GPU), ``torch.cuda.max_memory_allocated``
reset before each config. The GPU figure is skipped without CUDA.
"""

import argparse
import resource
import sys
import time

import torch

from headprep.model.ganhead import GANHead, count_parameters
from headprep.train.dataset import Stage1Dataset, StepSampler, collate
from headprep.train.run_config import Stage1RunConfig
from headprep.train.synthetic import default_flame_model, random_flame_model, synthetic_scans


def peak_rss_mib() -> float:
    """Peak resident set of this process in MiB (ru_maxrss is KiB on Linux, bytes on macOS)."""
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / 2**20 if sys.platform == "darwin" else rss / 2**10


def bench(name: str, cfg: Stage1RunConfig, flame, steps: int, device: torch.device) -> None:
    tc = cfg.train
    cuda = device.type == "cuda"
    if cuda:
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
    scans = synthetic_scans(
        flame,
        tc.batch_size,
        seed=0,
        n_near=4 * tc.points_near,
        n_uniform=4 * tc.points_uniform,
        with_nn=False,
    )
    ds = Stage1Dataset.from_scans(scans, tc.points_near, tc.points_uniform)
    torch.manual_seed(tc.seed)
    model = GANHead(cfg.model, flame, len(ds), tc).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=tc.lr)
    sampler = StepSampler(len(ds), tc.batch_size, tc.passes_per_epoch, tc.seed, 0, steps + 1)
    times = []
    for step in range(steps + 1):
        batch = collate([ds[k] for k in sampler.batch(step)]).to(device)
        t0 = time.perf_counter()
        out = model(batch, pretrain=False)
        opt.zero_grad()
        out["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
        opt.step()
        if cuda:
            torch.cuda.synchronize(device)
        times.append(time.perf_counter() - t0)
    dt = sum(times[1:]) / steps
    pts = tc.points_near + tc.points_uniform
    loss, roots = float(out["loss"].detach()), float(out["frac_root"])
    gpu = f", GPU peak {torch.cuda.max_memory_allocated(device) / 2**20:.0f} MiB" if cuda else ""
    print(
        f"{name:10s} params {count_parameters(model):>9,d}  batch {tc.batch_size:2d} x {pts} pts  "
        f"{1 / dt:7.3f} steps/s  {tc.batch_size / dt:7.3f} scans/s  "
        f"({dt * 1e3:.0f} ms/step, loss {loss:.4f}, roots {roots:.3f}; "
        f"peak RSS {peak_rss_mib():.0f} MiB{gpu})"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--ref-batch", type=int, default=2)
    ap.add_argument("--flame", choices=("standin", "random"), default="standin")
    ap.add_argument("--device", choices=("auto", "cpu", "cuda"), default="cpu")
    args = ap.parse_args()
    if args.device == "cuda" and not torch.cuda.is_available():
        ap.error("--device cuda: no CUDA device is visible")
    use_cuda = args.device == "cuda" or (args.device == "auto" and torch.cuda.is_available())
    device = torch.device("cuda" if use_cuda else "cpu")
    flame = default_flame_model(0) if args.flame == "standin" else random_flame_model(0)
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), FLAME model {flame.name} "
        f"({flame.n_vertices} vertices), device {device}; peak RSS before training {peak_rss_mib():.0f} MiB"
    )
    tiny = Stage1RunConfig.tiny()
    bench("tiny", tiny, flame, args.steps, device)
    ref = Stage1RunConfig(name="reference")
    ref = ref.model_copy(update={"train": ref.train.model_copy(update={"batch_size": args.ref_batch})})
    bench("reference", ref, flame, max(1, args.steps // 2), device)


if __name__ == "__main__":
    main()
