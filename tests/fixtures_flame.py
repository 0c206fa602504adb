"""Fixtures of the model / train tests: a small random FLAME-shaped model and its FLAME6
(generated at test time). Helper classes live in ``modeltest_helpers.py``."""

import pytest
import torch

from headprep.flame.toy import random_flame_model
from headprep.model.flame6 import Flame6


@pytest.fixture(scope="session")
def rflame():
    """Random FLAME-format model (642 vertices), FLAME frame."""
    return random_flame_model(seed=3)


@pytest.fixture(scope="session")
def flame6_64(rflame):
    return Flame6(rflame, dtype=torch.float64)
