"""Shared helpers: every test runs the real SAPIEN simulator (software Vulkan on the CPU)."""

import numpy as np
import pytest


@pytest.fixture
def rng():
    return np.random.default_rng(1234)
