"""Fixtures for the scale-out / robustness tests: a small demo set and its reference cache."""

import pytest
from robust_helpers import run_args, run_cli


@pytest.fixture(scope="session")
def demo2(tmp_path_factory):
    """Two demo scans (built once)."""
    from headprep.demo.build import build_demo

    out = tmp_path_factory.mktemp("demo2")
    build_demo(out, n_scans=2, seed=3)
    return out


@pytest.fixture(scope="session")
def reference_cache(demo2, tmp_path_factory):
    """An uninterrupted single-process run of every stage on demo2."""
    cache = tmp_path_factory.mktemp("refcache")
    res = run_cli(*run_args(demo2, cache))
    assert res.returncode == 0, res.stdout + res.stderr
    return cache
