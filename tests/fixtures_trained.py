"""Fixtures of the inference / stage-2 tests: a tiny model trained at test time.

``trained`` trains stage 1 (50 steps) and stage 2 (30 steps) of the tiny preset on two
synthetic scans of a small random FLAME-format model (642 vertices) with three 48-px views
each, once per session, into a temporary runs folder. Everything goes through the same
config path as ``headprep train`` (``load_train_config`` + ``build_dataset``), so CLI tests
can reuse its checkpoints and precompute cache.
"""

from dataclasses import dataclass
from pathlib import Path

import pytest

from headprep.flame.toy import random_flame_model
from headprep.train.data_sources import build_dataset
from headprep.train.run_config import Stage1RunConfig, load_train_config
from headprep.train.stage1 import train_stage1
from headprep.train.stage2 import train_stage2

PIPELINES = Path(__file__).resolve().parents[1] / "pipelines"
STAGE1_STEPS = 50
STAGE2_STEPS = 30


def overrides(runs_dir: Path) -> list[str]:
    """The tiny preset at test sizes (what the CLI tests pass with --set too)."""
    return [
        f"runs_dir={runs_dir}",
        "data.n_scans=2",
        "data.n_near=3000",
        "data.n_uniform=1500",
        "data.n_surface=1000",
        "data.view_size=48",
        f"train.max_steps={STAGE1_STEPS}",
        "train.progress=false",
        "train.log_every=5",
        f"stage2.max_steps={STAGE2_STEPS}",
        "stage2.log_every=2",
        "stage2.pixels_per_view=0",
        "stage2.precompute.mesh.resolution=48",
    ]


@dataclass
class Trained:
    cfg1: Stage1RunConfig
    cfg2: Stage1RunConfig
    flame: object
    ckpt1: Path
    ckpt2: Path
    run1: Path
    run2: Path
    data2: object  # the stage-2 dataset (scans with views)
    overrides: list[str]


@pytest.fixture(scope="session")
def iflame():
    return random_flame_model(seed=3)


@pytest.fixture(scope="session")
def trained(iflame, tmp_path_factory) -> Trained:
    runs = tmp_path_factory.mktemp("runs")
    ov = overrides(runs)
    cfg1 = load_train_config(PIPELINES / "train_tiny.toml", ov)
    r1 = train_stage1(cfg1, build_dataset(cfg1, iflame), iflame)
    cfg2 = load_train_config(PIPELINES / "train_tiny.toml", [*ov, "train.stage=2"])
    data2 = build_dataset(cfg2, iflame)
    r2 = train_stage2(cfg2, data2, iflame, checkpoint=r1.last_checkpoint)
    return Trained(
        cfg1, cfg2, iflame, r1.last_checkpoint, r2.last_checkpoint, r1.run_dir, r2.run_dir, data2, ov
    )


@pytest.fixture(scope="session")
def lm2(trained):
    from headprep.infer.avatars import load_model

    return load_model(trained.ckpt2, flame=trained.flame, device="cpu")


@pytest.fixture(scope="session")
def lm1(trained):
    from headprep.infer.avatars import load_model

    return load_model(trained.ckpt1, flame=trained.flame, device="cpu")


UNSEEN = "unseen01"


@pytest.fixture(scope="session")
def sample_cache(trained, tmp_path_factory):
    """A stage cache holding real ``sample`` output (and a hand-built ``fit-flame`` Output with
    the true parameters) for scan UNSEEN: the hair-capped posed mesh of training scan 0, in
    metres with the FLAME frame as its scan frame, coloured by the synthetic colour field of
    its training-frame position, three 48-px views."""
    import numpy as np

    from headprep.cache import Cache
    from headprep.geometry.frames import apply, flame_to_train
    from headprep.scan.load import Scan
    from headprep.stages import fit_flame, sample
    from headprep.train.synthetic import posed_mesh, synthetic_color

    flame, params = trained.flame, trained.data2.scan(0).flame
    verts = posed_mesh(flame, params, 0.006)
    colors = synthetic_color(apply(flame_to_train(flame.v_template), verts))  # training-frame colour field
    scan = Scan(UNSEEN, verts, np.asarray(flame.faces), unit="m", vertex_colors=colors)
    names = (
        "betas",
        "expression",
        "global_orient",
        "neck_pose",
        "jaw_pose",
        "leye_pose",
        "reye_pose",
        "transl",
    )
    fit = fit_flame.Output(
        **{k: np.asarray(params[k], np.float64) for k in names},
        scale=1.0,
        T_scan_to_flame=np.eye(4),
        vertices=posed_mesh(flame, params, 0.0),
        faces=np.asarray(flame.faces),
        lmk_residual_mm=np.zeros(68),
        lmk_rms_mm=0.0,
        s2m_median_mm=0.0,
        s2m_p90_mm=0.0,
        face_coverage=1.0,
        iterations=(0,),
        unit_source="declared",
        flags=(),
        plausible=True,
    )
    cfg = sample.Config(
        n_near_face=1500,
        n_near_rest=1500,
        n_uniform=1500,
        n_surface=1000,
        n_views=3,
        view_size=48,
        qa_slice_size=16,
    )
    out = sample.run(cfg, {"fit-flame": fit}, scan, rng=np.random.default_rng(0), flame=flame)
    cache = Cache(tmp_path_factory.mktemp("stagecache"))
    cache.write("fit-flame", UNSEEN, "a" * 64, fit.save, {})
    cache.write("sample", UNSEEN, "b" * 64, out.save, {})
    return cache
