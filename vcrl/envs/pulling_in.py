"""Pulling in: reach beyond the box and drag it toward the base.

Task sheet (ours: a task beside the study's two, for longer continual-learning sequences)
-----------------------------------------------------------------------------------------
- Initial joint angles: joint 1 = -69 deg, joint 3 = 56 deg, joint 4 = 90 deg, the others 0: the tool
  point 0.2 m above the floor, 0.82 m out along +y, beyond the box (the side it pulls from). Controlled
  joints: pushing out's {0, 1, 3} (base yaw, shoulder, elbow).
- Spawn: azimuth ``a ~ U(-0.1 pi, 0.1 pi)`` (pushing out's 0.25 pi sweeps the forearm through the box:
  see AZIMUTH_HALF_RANGE_RAD); pushing's green box at ``r_box ~ U(0.65, 0.72)`` m, pushing's red square
  at ``r_box - 0.15`` m on the same ray.
- Reward and success: pushing out's (``max(1 - 2 d, -1) + 1[d < 0.1]`` less half the tool's distance
  to where a push starts, here beyond the box; ``d < 0.1`` m at the end), and its initial standard
  deviation of the PPO agent's actions, 0.37.

What it asks that the others do not: the same arm, box and ray as pushing out, the opposite
motion: the tool must pass over the box and pull it back, so that what pushing out learnt
(come down between base and box, extend) is exactly what this task must not do.
"""

from __future__ import annotations

import numpy as np

from vcrl.envs.robot import build_box, build_target_square
from vcrl.envs.task import approach_shaped_box_reward, box_to_target_m, push_along_ray, radial_spawn, register_task

NAME = "pulling_in"
# beyond the box: started inside it (pushing out's pose), a 1M-step agent never moved the box (0.250 m): the way
# to where a pull starts leads through the box, and a box pushed out is a lower reward
INITIAL_ANGLES_DEG = (0.0, -69.0, 0.0, 56.0, 90.0, 0.0, 0.0)
CONTROLLED_JOINTS = (0, 1, 3)  # pushing out's, the joints ``push_along_ray`` drives
# the box within 18 deg of the arm's start: from beyond the box, a turn of the base low down sweeps the forearm
# through the box (within pushing out's 45 deg, going straight to where a pull starts disturbed 98 % of the boxes
# and pushed them out, 0.274 m on average; a 1M-step agent learnt to hover 9 cm above that point and never moved
# the box, 0.250 m); within 18 deg the same straight move drags the box in (0.090 m)
AZIMUTH_HALF_RANGE_RAD = 0.1 * np.pi
BOX_RADIUS_RANGE_M = (0.65, 0.72)  # farther, the tool cannot get beyond the box
# 15 cm nearer the base: at 20 cm a 1M-step agent dragged every box 9-12 cm and stopped, the nearer boxes
# (r < 0.67 m) short of the target's 10 cm (after 400k steps 0.07 against 0.93 beyond), 0.34 in all at 1M;
# at 25 cm with a 6 cm tolerance and SB3's initial standard deviation, 0.00
TARGET_OFFSET_M = -0.15  # target radius minus box radius
SUCCESS_DISTANCE_M = 0.1  # pushing's
PPO_LOG_STD_INIT = -1.0  # pushing out's, for the same reason


@register_task
class PullingIn:
    """The pulling-in task: pushing out's box, target, arm and reward, in the other direction."""

    name = NAME
    initial_angles_deg = INITIAL_ANGLES_DEG
    controlled_joints = CONTROLLED_JOINTS
    has_object = True
    penalises_floor_contact = False
    ppo_log_std_init = PPO_LOG_STD_INIT
    version = 2  # 2: the box 15 cm in and success within 10 cm (1: 25 cm in, 6 cm)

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
        """(reward, success), each (N,): pushing out's, less half the tool's distance to where a pull starts
        (beyond the box, at tool height)."""
        return approach_shaped_box_reward(distance_m, SUCCESS_DISTANCE_M, raw)

    def scripted_action(self, raw: dict[str, np.ndarray], gain_per_s: float = 3.0) -> np.ndarray:
        """(N, 3) actions of ``push_along_ray``, which pulls when the target lies nearer the base than the box."""
        return push_along_ray(raw, gain_per_s)
