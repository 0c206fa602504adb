"""Shared fixtures. Data is generated at test time; nothing binary is committed."""

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest  # noqa: E402
import trimesh  # noqa: E402

# fixtures shared across folders (the stage-2 tests in tests/train use the trained model too)
pytest_plugins = ["fixtures_flame", "fixtures_trained"]


def pytest_collection_modifyitems(config, items):
    try:
        import torch

        has_cuda = torch.cuda.is_available()
    except Exception:
        has_cuda = False
    skip_gpu = pytest.mark.skip(reason="needs CUDA")
    for item in items:
        if "gpu" in item.keywords and not has_cuda:
            item.add_marker(skip_gpu)


@pytest.fixture
def icosphere():
    return trimesh.creation.icosphere(subdivisions=3)


@pytest.fixture
def tmp_cache(tmp_path):
    d = tmp_path / "cache"
    d.mkdir()
    return d


@pytest.fixture(scope="session")
def demo_data(tmp_path_factory):
    """Three demo scans with ground truth (built once per session)."""
    from headprep.demo.build import build_demo

    out = tmp_path_factory.mktemp("demo")
    build_demo(out, n_scans=3, seed=0)
    return out
