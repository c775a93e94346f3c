"""Reaching: touch a hovering black disk with the end effector.

Task sheet (thesis 4.1.4)
-------------------------
- Initial joint angles: joint 4 = 90 deg, all others 0 (the arm stands upright).
- Controlled joints: {0, 1, 3} (base yaw, shoulder, elbow); the others are held.
- Target: a black disk, 10 cm diameter, parallel to the floor, no gravity, visual only,
  at ``(r sin a, r cos a, 0.5)`` with ``a ~ U(-pi, pi)``, ``r ~ U(0.5, 1)`` m.
- Reward: ``1 - d + 1[d < 0.1] - 1[a robot link touches the floor]``,
  ``d = |p_tip - p_target|`` in metres (thesis eq. 4.1); no clipping.
- Success: ``d < 0.1`` m. Episodes always last 250 steps.
"""

from __future__ import annotations

import numpy as np

from vcrl.envs.robot import arm_pose, build_target_disk, track
from vcrl.envs.task import register_task

NAME = "reaching"
INITIAL_ANGLES_DEG = (0.0, 0.0, 0.0, 0.0, 90.0, 0.0, 0.0)
CONTROLLED_JOINTS = (0, 1, 3)
TARGET_DIAMETER_M = 0.10
TARGET_HEIGHT_M = 0.5
TARGET_RADIUS_RANGE_M = (0.5, 1.0)
SUCCESS_DISTANCE_M = 0.1
TARGET_COLOR = [0.02, 0.02, 0.02, 1.0]


@register_task
class Reaching:
    """The reaching task: props, spawn, reward and a scripted solver."""

    name = NAME
    initial_angles_deg = INITIAL_ANGLES_DEG
    controlled_joints = CONTROLLED_JOINTS
    has_object = False
    penalises_floor_contact = True

    def build_props(self, sapien, scene):
        """The target disk (visual only, 4 mm thick); no object."""
        return build_target_disk(sapien, scene, TARGET_DIAMETER_M, TARGET_COLOR, half_thickness_m=0.002), None

    def sample_spawn(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, None]:
        """(n, 3) target positions relative to the base."""
        alpha = rng.uniform(-np.pi, np.pi, n)
        radius = rng.uniform(*TARGET_RADIUS_RANGE_M, n)
        target = np.stack([radius * np.sin(alpha), radius * np.cos(alpha), np.full(n, TARGET_HEIGHT_M)], axis=1)
        return target, None

    def distance(self, raw: dict[str, np.ndarray]) -> np.ndarray:
        """(N,) tip-to-target distance in metres."""
        return np.sqrt(np.square(raw["tip_pos"] - raw["target_pos"]).sum(axis=1))

    def reward(self, distance_m: np.ndarray, floor_contact: np.ndarray, raw=None) -> tuple[np.ndarray, np.ndarray]:
        """(reward, success), each (N,), from ``distance`` and floor contact (thesis eq. 4.1)."""
        success = distance_m < SUCCESS_DISTANCE_M
        return 1.0 - distance_m + success - floor_contact.astype(np.float64), success

    def scripted_action(self, raw: dict[str, np.ndarray], gain_per_s: float = 4.0) -> np.ndarray:
        """(N, 3) actions of a proportional controller toward the inverse-kinematics pose of the target.

        No learning: it proves the initial pose, the controlled joints and the velocity
        multiplier make the task solvable.
        """
        return track(raw, arm_pose(raw["target_pos"]), CONTROLLED_JOINTS, gain_per_s)
