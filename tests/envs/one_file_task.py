"""A task that exists only in the test suite: reaching a disk that hovers low, at 0.3 m.

``tests/envs/test_task_registry.py`` copies this file, alone, into a copy of ``vcrl/envs/`` and
drives the CLI with it: adding a task is adding one file.
"""

from __future__ import annotations

import numpy as np

from vcrl.envs.reaching import TARGET_RADIUS_RANGE_M, Reaching
from vcrl.envs.task import register_task

LOW_TARGET_HEIGHT_M = 0.3


@register_task
class LowReaching(Reaching):
    """Reaching's arm, joints and reward; its target hovers 0.2 m lower."""

    name = "low_reaching"

    def sample_spawn(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, None]:
        alpha = rng.uniform(-np.pi, np.pi, n)
        radius = rng.uniform(*TARGET_RADIUS_RANGE_M, n)
        target = np.stack([radius * np.sin(alpha), radius * np.cos(alpha), np.full(n, LOW_TARGET_HEIGHT_M)], axis=1)
        return target, None
