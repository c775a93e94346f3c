"""Shared helpers: every test runs the real SAPIEN simulator (software Vulkan on the CPU)."""

from collections import Counter
from pathlib import Path

import numpy as np
import pytest


def rerun_rows(path: str | Path) -> Counter:
    """Rows logged per entity path in a Rerun .rrd file, read back with Rerun's own reader."""
    from rerun.chunk import RrdReader

    rows = Counter()
    for chunk in RrdReader(str(path)).stream().to_chunks():
        rows[chunk.entity_path] += chunk.num_rows
    return rows


@pytest.fixture
def rng():
    return np.random.default_rng(1234)
