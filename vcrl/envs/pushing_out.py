"""Pushing out: push the box straight away from the base with the shoulder and the elbow.

Task sheet (ours: a task beside the study's two, for longer continual-learning sequences)
-----------------------------------------------------------------------------------------
- Initial joint angles: joint 1 = -41 deg, joint 3 = 114 deg, joint 4 = 90 deg, the others 0: the
  tool point hovers 0.2 m above the floor, 0.5 m out along +y (``arm_pose`` of that point).
- Controlled joints: {0, 1, 3} (base yaw, shoulder, elbow): reaching's, not pushing's wrist.
- Spawn: azimuth ``a ~ U(-0.25 pi, 0.25 pi)`` from +y, within 45 deg of where the arm starts (as
  pushing's box lies within 55 deg of its tool); pushing's green box (10 cm, 0.5 kg) on the floor
  at ``r_box ~ U(0.55, 0.6)`` m, pushing's red square at ``r_box + 0.2`` m on the same azimuth.
- Reward: pushing's ``max(1 - 2 d, -1) + 1[d < 0.1]``, ``d = |p_box - p_target|``, less
  ``0.5 min(|p_tip - p_start|, 2)`` where ``p_start`` is where a push starts (the box's far side from
  the target, 12 cm from its centre, 4 cm up); no floor-contact penalty. (Without that term a 1M-step
  PPO agent never touched the box: 0.250 m, the initial distance, like the random agent; with it but
  reaching's upright start, 1.3 m above the base, it nudged the box 6 mm.) The tool starts on the side
  of the box it pushes from, as pushing's does.
- Success: pushing's ``d < 0.1`` m at the episode's end. Episodes last 250 steps.
- PPO: the actions' initial standard deviation 0.37 (log-std -1; Stable-Baselines3's 1 pushes the box by
  its noise: a 1M-step agent's sampled actions succeeded 0.79, its mean actions 0.06).

What it asks that the others do not: pushing turns the box about the base with the wrist;
here the tool must come down behind the box and extend the arm outward, and reaching's and
pressing's policies hold the tool still once it arrives.
"""

from __future__ import annotations

import numpy as np

from vcrl.envs.robot import build_box, build_target_square
from vcrl.envs.task import approach_shaped_box_reward, box_to_target_m, push_along_ray, radial_spawn, register_task

NAME = "pushing_out"
# the tool low and in front, as pushing's starts beside its box: from reaching's upright start a 1M-step agent
# spent its episodes coming down
INITIAL_ANGLES_DEG = (0.0, -41.0, 0.0, 114.0, 90.0, 0.0, 0.0)
CONTROLLED_JOINTS = (0, 1, 3)  # reaching's, the joints ``push_along_ray`` drives
# the box within 45 deg of the arm's start: over pressing's +-144 deg a 1M-step agent spent its 40 updates on
# turning toward the box and moved it 4 cm of 25 on average
AZIMUTH_HALF_RANGE_RAD = 0.25 * np.pi
BOX_RADIUS_RANGE_M = (0.55, 0.6)  # nearer, the tool cannot get behind the box: the elbow stops at 120 deg
# 20 cm farther out, and pushing's tolerance: at 25 cm and 6 cm a 1M-step agent reached success 0.01 (0.154 m)
TARGET_OFFSET_M = 0.2  # target radius minus box radius
SUCCESS_DISTANCE_M = 0.1
# SB3's initial standard deviation 1 kept at ~0.9 all run: the box moved by the noise (sampled actions 0.79,
# the mean action 0.06); at 0.37 the mean action succeeds 0.97 (docs/environments.md)
PPO_LOG_STD_INIT = -1.0


@register_task
class PushingOut:
    """The pushing-out task: pushing's box and target on one ray, reaching's arm and joints."""

    name = NAME
    initial_angles_deg = INITIAL_ANGLES_DEG
    controlled_joints = CONTROLLED_JOINTS
    has_object = True
    penalises_floor_contact = False
    ppo_log_std_init = PPO_LOG_STD_INIT
    version = 2  # 2: the box 20 cm out and success within 10 cm (1: 25 cm out, 6 cm)

    def build_props(self, sapien, scene):
        """Pushing's red target square (visual, drawn on the floor) and green box (``robot.py``'s props)."""
        return build_target_square(sapien, scene), build_box(sapien, scene)

    def sample_spawn(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(n, 3) target and box positions relative to the base (box centre height)."""
        return radial_spawn(rng, n, BOX_RADIUS_RANGE_M, TARGET_OFFSET_M, AZIMUTH_HALF_RANGE_RAD)

    def distance(self, raw: dict[str, np.ndarray]) -> np.ndarray:
        """(N,) box-to-target distance in metres."""
        return box_to_target_m(raw)

    def reward(self, distance_m: np.ndarray, floor_contact: np.ndarray, raw=None) -> tuple[np.ndarray, np.ndarray]:
        """(reward, success), each (N,): pushing's shape with this task's tolerance, less half the tool's distance
        to where a push starts (the box's far side from the target, at tool height): unlike pushing, whose tool
        starts beside the box, here the tool starts on another azimuth and the box moves only when touched."""
        return approach_shaped_box_reward(distance_m, SUCCESS_DISTANCE_M, raw)

    def scripted_action(self, raw: dict[str, np.ndarray], gain_per_s: float = 3.0) -> np.ndarray:
        """(N, 3) actions of ``push_along_ray``; at 4/s the box slid off its line in 4-5 % of the episodes (at 3/s
        100/100 over two seeds of 100)."""
        return push_along_ray(raw, gain_per_s)
