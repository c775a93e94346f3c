"""A task that exists only in the test suite: reaching a disk that hovers low, at 0.3 m.

``tests/envs/test_task_registry.py`` copies this file, alone, into a copy of ``vcrl/envs/`` and
drives the CLI with it: adding a task is adding one file. Like every task file it derives from no
other task and calls the shared pieces of ``robot.py`` for its prop and its scripted controller.
"""

from __future__ import annotations

import numpy as np

from vcrl.envs.robot import arm_pose, build_target_disk, track
from vcrl.envs.task import register_task

TARGET_HEIGHT_M = 0.3  # reaching's disk, 0.2 m lower
TARGET_RADIUS_RANGE_M = (0.5, 1.0)
SUCCESS_DISTANCE_M = 0.1


@register_task
class LowReaching:
    """Reaching's arm, joints and reward; its target hovers 0.2 m lower."""

    name = "low_reaching"
    initial_angles_deg = (0.0, 0.0, 0.0, 0.0, 90.0, 0.0, 0.0)
    controlled_joints = (0, 1, 3)
    has_object = False
    penalises_floor_contact = True

    def build_props(self, sapien, scene):
        return build_target_disk(sapien, scene, 0.10, [0.02, 0.02, 0.02, 1.0], half_thickness_m=0.002), None

    def sample_spawn(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, None]:
        alpha = rng.uniform(-np.pi, np.pi, n)
        radius = rng.uniform(*TARGET_RADIUS_RANGE_M, n)
        target = np.stack([radius * np.sin(alpha), radius * np.cos(alpha), np.full(n, TARGET_HEIGHT_M)], axis=1)
        return target, None

    def distance(self, raw: dict[str, np.ndarray]) -> np.ndarray:
        return np.sqrt(np.square(raw["tip_pos"] - raw["target_pos"]).sum(axis=1))

    def reward(self, distance_m: np.ndarray, floor_contact: np.ndarray, raw=None) -> tuple[np.ndarray, np.ndarray]:
        success = distance_m < SUCCESS_DISTANCE_M
        return 1.0 - distance_m + success - floor_contact.astype(np.float64), success

    def scripted_action(self, raw: dict[str, np.ndarray]) -> np.ndarray:
        return track(raw, arm_pose(raw["target_pos"]), self.controlled_joints)
