"""Pushing out: push the box straight away from the base with the shoulder and the elbow.

Task sheet (ours: a task beside the study's two, for longer continual-learning sequences)
-----------------------------------------------------------------------------------------
- Initial joint angles: joint 1 = -41 deg, joint 3 = 114 deg, joint 4 = 90 deg, the others 0: the
  tool point hovers 0.2 m above the floor, 0.5 m out along +y (``arm_pose`` of that point).
- Controlled joints: {0, 1, 3} (base yaw, shoulder, elbow): reaching's, not pushing's wrist.
- Spawn: azimuth ``a ~ U(-0.25 pi, 0.25 pi)`` from +y, within 45 deg of where the arm starts (as
  pushing's box lies within 55 deg of its tool); pushing's green box (10 cm, 0.5 kg) on the floor
  at ``r_box ~ U(0.55, 0.6)`` m, pushing's red square at ``r_box + 0.25`` m on the same azimuth.
- Reward: pushing's ``max(1 - 2 d, -1) + 1[d < 0.06]``, ``d = |p_box - p_target|``, less
  ``0.5 min(|p_tip - p_start|, 2)`` where ``p_start`` is where a push starts (the box's far side from
  the target, 12 cm from its centre, 4 cm up); no floor-contact penalty. (Without that term a 1M-step
  PPO agent never touched the box: 0.250 m, the initial distance, like the random agent; with it but
  reaching's upright start, 1.3 m above the base, it nudged the box 6 mm.) The tool starts on the side
  of the box it pushes from, as pushing's does.
- Success: ``d < 0.06`` m at the episode's end. Episodes last 250 steps.

What it asks that the others do not: pushing turns the box about the base with the wrist;
here the tool must come down behind the box and extend the arm outward, and reaching's and
pressing's policies hold the tool still once it arrives.
"""

from __future__ import annotations

import numpy as np

from vcrl.envs.pushing import BOX_HALF_SIZE_M, Pushing
from vcrl.envs.reaching import CONTROLLED_JOINTS, arm_pose, track
from vcrl.envs.task import register_task

# the tool low and in front, as pushing's starts beside its box: from reaching's upright start a 1M-step agent
# spent its episodes coming down
INITIAL_ANGLES_DEG = (0.0, -41.0, 0.0, 114.0, 90.0, 0.0, 0.0)
# the box within 45 deg of the arm's start: over pressing's +-144 deg a 1M-step agent spent its 40 updates on
# turning toward the box and moved it 4 cm of 25 on average
AZIMUTH_HALF_RANGE_RAD = 0.25 * np.pi
BOX_RADIUS_RANGE_M = (0.55, 0.6)  # nearer, the tool cannot get behind the box: the elbow stops at 120 deg
TARGET_OFFSET_M = 0.25  # target radius minus box radius: out (here) or in (pulling_in.py)
SUCCESS_DISTANCE_M = 0.06
TOOL_HEIGHT_M = 0.04  # the tool point while it pushes: low on the box's face
APPROACH_HEIGHT_M = 0.15  # ... and while it moves around the box
STANDOFF_M = BOX_HALF_SIZE_M + 0.07  # tool point to box centre, along the push, before it pushes


def radial_spawn(
    rng: np.random.Generator, n: int, box_range, offset: float, azimuth_half_range: float = AZIMUTH_HALF_RANGE_RAD
) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) target and box positions on one ray from the base, the target ``offset`` farther out, the ray
    within ``azimuth_half_range`` of +y (where the arm starts)."""
    alpha = rng.uniform(-azimuth_half_range, azimuth_half_range, n)
    radius = rng.uniform(*box_range, n)
    ray = np.stack([np.sin(alpha), np.cos(alpha), np.zeros(n)], axis=1)
    height = np.array([0.0, 0.0, BOX_HALF_SIZE_M])
    return (radius + offset)[:, None] * ray + height, radius[:, None] * ray + height


def push_start(raw: dict[str, np.ndarray]) -> np.ndarray:
    """(N, 3) where the tool point starts a push: on the box's far side from the target, at tool height."""
    flat = np.array([1.0, 1.0, 0.0])
    push = (raw["target_pos"] - raw["object_pos"]) * flat
    push /= np.maximum(np.linalg.norm(push, axis=1, keepdims=True), 1e-6)
    return raw["object_pos"] * flat - STANDOFF_M * push + [0.0, 0.0, TOOL_HEIGHT_M]


def push_along_ray(raw: dict[str, np.ndarray], gain_per_s: float = 3.0) -> np.ndarray:
    """(N, 3) actions that push the box along its ray from the base toward the target (out or in).

    The tool point goes to the box's far side from the target (the side it pushes from) at 15 cm,
    comes down to 4 cm, then moves along the ray until the box's centre is within 2 cm of the target,
    and holds still there; it lifts and comes round again whenever the box has slid off its line.
    """
    box, target, tip = raw["object_pos"], raw["target_pos"], raw["tip_pos"]
    flat = np.array([1.0, 1.0, 0.0])
    push = (target - box) * flat
    push /= np.maximum(np.linalg.norm(push, axis=1, keepdims=True), 1e-6)
    behind = box * flat - STANDOFF_M * push  # where the tool point starts its push from
    to_tool = (tip - box) * flat
    along = np.sum(to_tool * push, axis=1)  # < 0: on the pushing side of the box
    across = np.linalg.norm(to_tool - along[:, None] * push, axis=1)
    remaining = np.sum((target - box) * push, axis=1)
    low = tip[:, 2] < TOOL_HEIGHT_M + 0.03
    in_place = (along < -BOX_HALF_SIZE_M) & (across < np.where(low, 0.05, 0.03))  # once down, some slack
    goal = behind + [0.0, 0.0, APPROACH_HEIGHT_M]
    goal = np.where((in_place & ~low)[:, None], behind + [0.0, 0.0, TOOL_HEIGHT_M], goal)
    stroke = box * flat + (np.clip(remaining - 0.01, 0.0, 0.06) - STANDOFF_M + 0.02)[:, None] * push
    goal = np.where((in_place & low)[:, None], stroke + [0.0, 0.0, TOOL_HEIGHT_M], goal)
    left = np.linalg.norm((target - box) * flat, axis=1)
    slow = np.where(left < 0.12, 0.5, 1.0)[:, None]  # the box slides on after a fast push
    actions = slow * track(raw, arm_pose(goal), CONTROLLED_JOINTS, gain_per_s)
    return np.where((left < 0.02)[:, None], 0.0, actions)  # there: hold still, or the next push overshoots


@register_task
class PushingOut(Pushing):
    """The pushing-out task: pushing's box and target on one ray, reaching's arm and joints."""

    name = "pushing_out"
    initial_angles_deg = INITIAL_ANGLES_DEG
    controlled_joints = CONTROLLED_JOINTS
    penalises_floor_contact = False

    def sample_spawn(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(n, 3) target and box positions relative to the base (box centre height)."""
        return radial_spawn(rng, n, BOX_RADIUS_RANGE_M, TARGET_OFFSET_M)

    def reward(self, distance_m: np.ndarray, floor_contact: np.ndarray, raw=None) -> tuple[np.ndarray, np.ndarray]:
        """(reward, success), each (N,): pushing's shape with this task's tolerance, less half the tool's distance
        to where a push starts (the box's far side from the target, at tool height): unlike pushing, whose tool
        starts beside the box, here the tool starts on another azimuth and the box moves only when touched."""
        success = distance_m < SUCCESS_DISTANCE_M
        reward = np.maximum(1.0 - 2.0 * distance_m, -1.0) + success
        if raw is not None:
            reward = reward - 0.5 * np.minimum(np.linalg.norm(raw["tip_pos"] - push_start(raw), axis=1), 2.0)
        return reward, success

    def scripted_action(self, raw: dict[str, np.ndarray], gain_per_s: float = 3.0) -> np.ndarray:
        """(N, 3) actions of ``push_along_ray``; at 4/s the box slid off its line in 4-5 % of the episodes (at 3/s
        100/100 over two seeds of 100)."""
        return push_along_ray(raw, gain_per_s)
