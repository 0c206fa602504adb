"""Fixtures of the sample / skin-targets / export tests (synthetic data, built at test time)."""

import numpy as np
import pytest
from sample_toys import make_case, make_toy_flame

from headprep.stages import sample as sample_stage


@pytest.fixture(scope="session")
def toy_flame():
    return make_toy_flame(seed=0, subdivisions=3)


@pytest.fixture(scope="session")
def case(toy_flame):
    """Toy FLAME fit + a watertight synthetic scan (posed mesh in a mm scan frame, textured)."""
    return make_case(toy_flame, seed=1)


@pytest.fixture(scope="session")
def small_cfg():
    """Reduced counts and view size: fast, same code paths."""
    return sample_stage.Config(
        n_near_face=7000, n_near_rest=3000, n_uniform=10000, n_surface=10000, view_size=64, qa_slice_size=32
    )


@pytest.fixture(scope="session")
def small_sample(case, toy_flame, small_cfg):
    return sample_stage.run(
        small_cfg, {"fit-flame": case.fit}, case.scan, rng=np.random.default_rng(0), flame=toy_flame
    )
