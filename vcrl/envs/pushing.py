"""Pushing: sweep a green box onto a red square by turning the arm about its base.

Task sheet (thesis 4.1.4)
-------------------------
- Initial joint angles: joint 1 = -118.8 deg, joint 3 = -18 deg, joint 4 = 90 deg, others 0:
  the upper arm lies nearly parallel to the floor and the tool sweeps ~1.6 cm above it,
  reaching 0.885 m from the base.
- Controlled joints: {0, 5, 6} (base yaw and the two wrist joints); the others are held.
- Spawn: side ``s ~ {-1, 1}``, ``a ~ U(0.25 pi + 0.2, 0.5 pi + 0.2)``, radius 0.8 m
  (thesis: 0.9 m; see ``SPAWN_RADIUS_M`` for why ours is smaller).
  Angles are measured from the arm's initial horizontal direction (+y) and mirrored by
  ``s``: the red square (visual only) at angle ``s a``, the green box (10 cm, 0.5 kg,
  resting on the floor) at ``s (a - 0.25 pi)``. The box always lies between the arm and
  the target; turning the base the way ``s`` says pushes it there. (The thesis writes
  ``s`` as a point reflection, which for ``s = -1`` puts both behind the arm; we mirror,
  which keeps the box between the arm and the target on either side.)
- Reward: ``max(1 - 2 d, -1) + 1[d < 0.1]``, ``d = |p_box - p_target|`` in metres
  (thesis eq. 4.2); the target point is at the box centre's height, so ``d`` is planar
  while the box stands upright. No floor-contact penalty.
- Success: ``d < 0.1`` m. Episodes always last 250 steps.
"""

from __future__ import annotations

import numpy as np

from vcrl.envs.robot import BOX_HALF_SIZE_M, VELOCITY_MULTIPLIER_RAD_S, build_box, build_target_square
from vcrl.envs.task import box_to_target_m, register_task

NAME = "pushing"
INITIAL_ANGLES_DEG = (0.0, -118.8, 0.0, -18.0, 90.0, 0.0, 0.0)
CONTROLLED_JOINTS = (0, 5, 6)
# Thesis 4.1.4 says 0.9 m (its Unity arm). Our URDF's tool reaches only 0.885 m at floor
# height, so a box centred at 0.9 m meets the rounded tool end and is shoved outward out of
# reach (measured: 0/20 scripted successes at 0.9 and 0.85 m, 20/20 at 0.8 m). At 0.8 m the
# flat side of the tool meets the box face: the thesis's sweep about the base, kept with our link lengths.
SPAWN_RADIUS_M = 0.8
SPAWN_ANGLE_RANGE_RAD = (0.25 * np.pi + 0.2, 0.5 * np.pi + 0.2)
BOX_TO_TARGET_ANGLE_RAD = 0.25 * np.pi
SUCCESS_DISTANCE_M = 0.1


def _on_circle(angle: np.ndarray, height: float) -> np.ndarray:
    """(n, 3) points at ``angle`` from +y toward +x on the spawn circle."""
    return np.stack(
        [SPAWN_RADIUS_M * np.sin(angle), SPAWN_RADIUS_M * np.cos(angle), np.full(len(angle), height)], axis=1
    )


@register_task
class Pushing:
    """The pushing task: props, spawn, reward and a scripted solver."""

    name = NAME
    initial_angles_deg = INITIAL_ANGLES_DEG
    controlled_joints = CONTROLLED_JOINTS
    has_object = True
    penalises_floor_contact = False

    def build_props(self, sapien, scene):
        """The red target square (visual, drawn on the floor) and the green box (``robot.py``'s props)."""
        return build_target_square(sapien, scene), build_box(sapien, scene)

    def sample_spawn(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(n, 3) target and box positions relative to the base (box centre height)."""
        side = rng.choice([-1.0, 1.0], n)
        alpha = rng.uniform(*SPAWN_ANGLE_RANGE_RAD, n)
        target = _on_circle(side * alpha, BOX_HALF_SIZE_M)
        box = _on_circle(side * (alpha - BOX_TO_TARGET_ANGLE_RAD), BOX_HALF_SIZE_M)
        return target, box

    def distance(self, raw: dict[str, np.ndarray]) -> np.ndarray:
        """(N,) box-to-target distance in metres."""
        return box_to_target_m(raw)

    def reward(self, distance_m: np.ndarray, floor_contact: np.ndarray, raw=None) -> tuple[np.ndarray, np.ndarray]:
        """(reward, success), each (N,), from ``distance``; no contact penalty (thesis eq. 4.2)."""
        success = distance_m < SUCCESS_DISTANCE_M
        return np.maximum(1.0 - 2.0 * distance_m, -1.0) + success, success

    def scripted_action(self, raw: dict[str, np.ndarray], speed: float = 0.3) -> np.ndarray:
        """(N, 3) actions that turn the base until the box's angle reaches the target's.

        The wrist (joint 5, which swings the tool sideways in this pose) curls the tool
        forward, more so when the box drifts outward, so the box stays on its circle. No
        learning: it proves the pose and the velocity multiplier make pushing solvable.
        """
        box_angle = np.arctan2(raw["object_pos"][:, 0], raw["object_pos"][:, 1])
        target_angle = np.arctan2(raw["target_pos"][:, 0], raw["target_pos"][:, 1])
        remaining = np.angle(np.exp(1j * (target_angle - box_angle)))
        direction = np.sign(remaining)  # +1: toward +x; joint 0 turns the other way (azimuth = -q0)
        box_radius = np.linalg.norm(raw["object_pos"][:, :2], axis=1)
        curl = direction * np.clip(0.3 + 8.0 * (box_radius - SPAWN_RADIUS_M), 0.0, 1.2)
        actions = np.zeros((len(remaining), 3))
        actions[:, 0] = -np.clip(remaining / 0.15, -1.0, 1.0) * speed
        actions[:, 1] = np.clip(4.0 * (curl - raw["qpos"][:, 5]) / VELOCITY_MULTIPLIER_RAD_S, -1.0, 1.0)
        return actions
