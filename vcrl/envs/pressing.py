"""Pressing: push the tool down onto a button on the floor and hold it there.

Task sheet (ours: a task beside the study's two, for longer continual-learning sequences)
-----------------------------------------------------------------------------------------
- Initial joint angles and controlled joints: reaching's (joint 4 = 90 deg, the others 0;
  joints {0, 1, 3}: base yaw, shoulder, elbow), so the two tasks share an arm and a state.
- Button: a magenta disk, 12 cm across, flat on the floor (visual only) at ``(r sin a, r cos a)``
  with ``a ~ U(-0.8 pi, 0.8 pi)`` (joint 0 stops at +-170 deg), ``r ~ U(0.45, 0.85)`` m; the
  point to press is 2 cm above its centre.
- Reward: ``1 - d + 1[d < 0.04]``, ``d = |p_tip - p_button|`` in metres; no floor-contact
  penalty (the tool must come down to the floor).
- Success: ``d < 0.04`` m at the episode's end (held, not touched in passing). Episodes last 250 steps.

What it asks that reaching does not: reaching's targets hover at 0.5 m, where the arm reaches
with the forearm level; a button needs the shoulder bent far forward and the tool pointing down,
and a policy that reaches at 0.5 m misses it by half a metre.
"""

from __future__ import annotations

import numpy as np

from vcrl.envs.robot import arm_pose, build_target_disk, track
from vcrl.envs.task import register_task

NAME = "pressing"
INITIAL_ANGLES_DEG = (0.0, 0.0, 0.0, 0.0, 90.0, 0.0, 0.0)  # reaching's: the two tasks share an arm and a state
CONTROLLED_JOINTS = (0, 1, 3)  # reaching's
BUTTON_DIAMETER_M = 0.12  # ~40 pixels of the 224 x 224 frame (8 cm: 17)
BUTTON_RADIUS_RANGE_M = (0.45, 0.85)
PRESS_HEIGHT_M = 0.02  # the point the tool must hold, above the button's centre
SUCCESS_DISTANCE_M = 0.04
BUTTON_COLOR = [0.85, 0.1, 0.85, 1.0]  # magenta: apart from the blue and orange arm
AZIMUTH_LIMIT_RAD = 0.8 * np.pi  # spawns stay clear of joint 0's +-170 deg stop, where the base cannot turn


@register_task
class Pressing:
    """The pressing task: reaching's arm and joints, a button on the floor."""

    name = NAME
    initial_angles_deg = INITIAL_ANGLES_DEG
    controlled_joints = CONTROLLED_JOINTS
    has_object = False
    penalises_floor_contact = False  # the tool must come down to the floor

    def build_props(self, sapien, scene):
        """The button (a 3 mm visual disk on the floor; its actor's origin is the point to press); no object."""
        button = build_target_disk(
            sapien, scene, BUTTON_DIAMETER_M, BUTTON_COLOR, half_thickness_m=0.0015, centre_z_m=0.0015 - PRESS_HEIGHT_M
        )
        return button, None

    def sample_spawn(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, None]:
        """(n, 3) points to press, relative to the base."""
        alpha = rng.uniform(-AZIMUTH_LIMIT_RAD, AZIMUTH_LIMIT_RAD, n)
        radius = rng.uniform(*BUTTON_RADIUS_RANGE_M, n)
        return np.stack([radius * np.sin(alpha), radius * np.cos(alpha), np.full(n, PRESS_HEIGHT_M)], axis=1), None

    def distance(self, raw: dict[str, np.ndarray]) -> np.ndarray:
        """(N,) tip-to-button distance in metres (to the point to press)."""
        return np.sqrt(np.square(raw["tip_pos"] - raw["target_pos"]).sum(axis=1))

    def reward(self, distance_m: np.ndarray, floor_contact: np.ndarray, raw=None) -> tuple[np.ndarray, np.ndarray]:
        """(reward, success), each (N,): reaching's shape with the button's tolerance and no contact penalty."""
        success = distance_m < SUCCESS_DISTANCE_M
        return 1.0 - distance_m + success, success

    def scripted_action(self, raw: dict[str, np.ndarray], gain_per_s: float = 4.0) -> np.ndarray:
        """(N, 3) actions: toward a point over the button that comes down as the tool closes in on it
        sideways (twice the sideways distance, at most 15 cm), so the tool ends pressing straight down."""
        button = raw["target_pos"]
        lateral = np.linalg.norm(raw["tip_pos"][:, :2] - button[:, :2], axis=1)
        goal = button + np.minimum(2.0 * lateral, 0.15)[:, None] * [0.0, 0.0, 1.0]
        return track(raw, arm_pose(goal), CONTROLLED_JOINTS, gain_per_s)
