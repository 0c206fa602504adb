"""``python -m headprep.train --config pipelines/train_tiny.toml [--set k=v ...] [--resume CKPT]``.

The torchrun entry point: ``torchrun --nproc_per_node=4 -m headprep.train --config ...``
(each process joins the group from the environment; see :mod:`headprep.train.ddp`).
"""

import argparse
import sys

from headprep.errors import HeadprepError


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m headprep.train", description="GANHead training")
    ap.add_argument("--config", default=None, help="training TOML (pipelines/train_*.toml)")
    ap.add_argument(
        "--set", dest="overrides", action="append", default=[], help="override, e.g. train.lr=5e-4"
    )
    ap.add_argument("--resume", default=None, help="checkpoint to resume from")
    args = ap.parse_args(argv)
    from headprep.train.data_sources import run_from_config
    from headprep.train.run_config import load_train_config

    try:
        res = run_from_config(load_train_config(args.config, args.overrides), resume=args.resume)
    except HeadprepError as exc:
        sys.stderr.write(f"{exc}\n")
        return 1
    if res.run_dir is not None:
        sys.stdout.write(f"stage {res.stage} done: {res.step} steps, run folder {res.run_dir}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
