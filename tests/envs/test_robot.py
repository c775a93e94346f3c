"""Observation layout, normalisation, floor contact and the camera, on the real simulator."""

import numpy as np
import pytest

from vcrl.envs.robot import (
    EPISODE_STEPS,
    IMAGE_SIZE,
    STATE_DIM,
    STATE_LAYOUT,
    normalise_state,
    project_to_pixel,
)
from vcrl.envs.task import task_names
from vcrl.envs.vec import IiwaBatch


@pytest.mark.parametrize("task", task_names())
def test_numeric_entries_stay_in_range_over_random_rollouts(task, rng):
    batch = IiwaBatch(task, num_envs=8, obs_mode="numeric", seed=0)
    obs, _ = batch.reset()
    assert obs.shape == (8, STATE_DIM) and obs.dtype == np.float32
    worst = 0.0
    for _ in range(EPISODE_STEPS):
        obs, reward, _, info = batch.step(rng.uniform(-1, 1, (8, 3)))
        # the step's buffered observation is the one of a full read, bit for bit
        np.testing.assert_array_equal(obs, normalise_state(batch.raw_state()))
        unclipped = normalise_state(batch.raw_state(), clip=False)
        worst = max(worst, float(np.abs(unclipped).max()))
        assert reward.shape == (8,) and np.all(np.isfinite(reward))
    # the ranges of thesis Table 4.1 hold without clipping (up to float32 round-off: a joint at its velocity
    # limit normalises to 1.0000002)
    assert worst <= 1.0 + 1e-6, f"an entry left [-1, 1] before clipping: {worst}"
    assert np.abs(obs).max() <= 1.0


def test_state_layout_covers_all_32_entries():
    covered = sorted(i for part in STATE_LAYOUT.values() for i in range(part.start, part.stop))
    assert covered == list(range(STATE_DIM))


def test_reaching_state_at_reset_is_the_upright_pose():
    batch = IiwaBatch("reaching", num_envs=2, seed=0)
    _, info = batch.reset()
    raw = batch.raw_state()
    np.testing.assert_allclose(raw["qpos"], np.deg2rad([[0, 0, 0, 0, 90, 0, 0]] * 2), atol=1e-5)
    assert raw["tip_pos"][0, 2] > 1.2  # the arm stands upright
    np.testing.assert_allclose(raw["tip_dir"][0], [0, 0, 1], atol=1e-4)
    np.testing.assert_allclose(info["state"][:, STATE_LAYOUT["object_pos"]], 0.0)  # no object


def test_uncontrolled_joints_hold_their_initial_angles(rng):
    batch = IiwaBatch("reaching", num_envs=4, seed=0)
    batch.reset()
    for _ in range(100):
        batch.step(rng.uniform(-1, 1, (4, 3)))
    qpos = batch.raw_state()["qpos"]
    held = [2, 4, 5, 6]
    np.testing.assert_allclose(qpos[:, held], np.deg2rad([[0, 90, 0, 0]] * 4), atol=0.02)


def test_controlled_joint_moves_at_the_velocity_multiplier():
    batch = IiwaBatch("reaching", num_envs=1, seed=0)
    batch.reset()
    for _ in range(25):  # 0.5 s at full speed on joint 0
        batch.step(np.array([[1.0, 0.0, 0.0]]))
    assert batch.raw_state()["qpos"][0, 0] == pytest.approx(2.0 * 0.5, abs=0.05)


def test_floor_contact_is_detected_and_costs_one_reward():
    batch = IiwaBatch("reaching", num_envs=2, seed=0)
    batch.reset()
    tilt_down = np.array([[0.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # instance 1 drives its shoulder into the floor
    contacts, penalties = [], []
    for _ in range(80):
        _, reward, _, info = batch.step(tilt_down)
        contacts.append(info["floor_contact"])
        expected_without_contact = 1.0 - info["distance_m"] + info["success"]
        penalties.append(expected_without_contact - reward)
    contacts, penalties = np.array(contacts), np.array(penalties)
    assert not contacts[:, 0].any()
    assert contacts[:, 1].sum() > 10
    np.testing.assert_allclose(penalties[contacts], 1.0, atol=1e-5)
    np.testing.assert_allclose(penalties[~contacts], 0.0, atol=1e-5)


def _render_with_target_at(batch, position):
    sapien = __import__("sapien")
    inst = batch.world.instances[0]
    inst.target.set_pose(sapien.Pose(inst.origin + position))
    return batch.world.render_images()[0].astype(int)


def test_camera_sees_the_reaching_target_where_it_is():
    batch = IiwaBatch("reaching", num_envs=1, obs_mode="image", seed=0)
    images, _ = batch.reset()
    assert images.shape == (1, IMAGE_SIZE, IMAGE_SIZE, 3) and images.dtype == np.uint8
    a, b = np.array([0.7, 0.3, 0.5]), np.array([-0.4, -0.6, 0.5])
    frame_a, frame_b = _render_with_target_at(batch, a), _render_with_target_at(batch, b)
    changed = np.abs(frame_a - frame_b).sum(axis=2) > 60
    (ra, ca), (rb, cb) = project_to_pixel(np.stack([a, b])).round().astype(int)
    rows, cols = np.nonzero(changed)
    assert len(rows) > 10
    near_a = np.hypot(rows - ra, cols - ca) < 8
    near_b = np.hypot(rows - rb, cols - cb) < 8
    assert np.all(near_a | near_b), "pixels changed away from both target positions"
    assert near_a.any() and near_b.any()
    assert frame_a[ra, ca].sum() < 150  # the disk is black (ambient light lifts it to ~40 per channel)
    assert frame_b[ra, ca].sum() > 300  # and gone from there once moved: the grey floor


def test_camera_sees_the_pushing_box_and_square():
    batch = IiwaBatch("pushing", num_envs=1, obs_mode="image", seed=3)
    images, _ = batch.reset()
    raw = batch.raw_state()
    (rt, ct), (ro, co) = (
        project_to_pixel(np.stack([raw["target_pos"][0] * [1, 1, 0], raw["object_pos"][0] * [1, 1, 2]]))
        .round()
        .astype(int)
    )
    red, green = images[0][rt, ct].astype(int), images[0][ro, co].astype(int)
    assert red[0] > red[1] + 80 and red[0] > red[2] + 80
    assert green[1] > green[0] + 60 and green[1] > green[2] + 60
