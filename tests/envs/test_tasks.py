"""Spawn distributions, rewards at constructed states and scripted solvers of both tasks."""

import numpy as np
import pytest
import sapien

from vcrl.envs.pushing import SPAWN_ANGLE_RANGE_RAD, SPAWN_RADIUS_M, Pushing
from vcrl.envs.reaching import Reaching
from vcrl.envs.robot import BOX_HALF_SIZE_M, EPISODE_STEPS
from vcrl.envs.task import STUDY_TASKS, task_names
from vcrl.envs.vec import IiwaBatch


def test_reaching_spawns_inside_the_spec_ranges_over_many_seeds():
    for seed in range(50):
        target, obj = Reaching().sample_spawn(np.random.default_rng(seed), 200)
        radius = np.linalg.norm(target[:, :2], axis=1)
        assert obj is None
        assert np.all((radius >= 0.5) & (radius <= 1.0))
        np.testing.assert_allclose(target[:, 2], 0.5)
    angles = np.arctan2(target[:, 0], target[:, 1])
    assert angles.min() < -2.5 and angles.max() > 2.5  # the whole circle is used


def test_pushing_spawns_box_between_arm_and_target_on_both_sides():
    sides = []
    for seed in range(50):
        target, box = Pushing().sample_spawn(np.random.default_rng(seed), 200)
        for points in (target, box):
            np.testing.assert_allclose(np.linalg.norm(points[:, :2], axis=1), SPAWN_RADIUS_M)
            np.testing.assert_allclose(points[:, 2], BOX_HALF_SIZE_M)
        target_angle = np.arctan2(target[:, 0], target[:, 1])  # from the arm's initial direction (+y)
        box_angle = np.arctan2(box[:, 0], box[:, 1])
        side = np.sign(target_angle)
        low, high = SPAWN_ANGLE_RANGE_RAD
        assert np.all((np.abs(target_angle) >= low - 1e-9) & (np.abs(target_angle) <= high + 1e-9))
        np.testing.assert_allclose(target_angle - box_angle, side * 0.25 * np.pi, atol=1e-9)
        assert np.all(np.abs(box_angle) < np.abs(target_angle))  # the box lies between arm and target
        sides.append(side)
    assert set(np.concatenate(sides)) == {-1.0, 1.0}


@pytest.mark.parametrize("task", task_names())
def test_simulated_props_stand_where_they_were_spawned(task):
    batch = IiwaBatch(task, num_envs=6, seed=11)
    batch.reset()
    expected_target, expected_obj = batch.task.sample_spawn(np.random.default_rng(11), 6)
    raw = batch.raw_state()
    np.testing.assert_allclose(raw["target_pos"], expected_target, atol=1e-5)
    if expected_obj is not None:
        np.testing.assert_allclose(raw["object_pos"], expected_obj, atol=2e-3)


def _reward_with(batch, entity, position, floor_contact=False):
    """(reward, success) of instance 0 after moving ``entity`` to ``position`` (base frame)."""
    entity.set_pose(sapien.Pose(batch.world.instances[0].origin + position))
    distance = batch.task.distance(batch.raw_state())
    reward, success = batch.task.reward(distance, np.array([floor_contact]))
    return float(reward[0]), bool(success[0])


def test_reaching_reward_at_constructed_states():
    batch = IiwaBatch("reaching", num_envs=1, seed=0)
    batch.reset()
    target = batch.world.instances[0].target
    tip = batch.raw_state()["tip_pos"][0]
    assert _reward_with(batch, target, tip) == (pytest.approx(2.0, abs=1e-4), True)  # on the target: 1 - 0 + 1
    assert _reward_with(batch, target, tip + [0.6, 0.8, 0.0]) == (pytest.approx(0.0, abs=1e-4), False)  # 1 m away
    # the floor contact costs 1
    assert _reward_with(batch, target, tip + [0.6, 0.8, 0.0], floor_contact=True)[0] == pytest.approx(-1.0, abs=1e-4)


def test_pushing_reward_at_constructed_states():
    batch = IiwaBatch("pushing", num_envs=1, seed=0)
    batch.reset()
    box = batch.world.instances[0].obj
    target = batch.raw_state()["target_pos"][0]
    assert _reward_with(batch, box, target) == (pytest.approx(2.0, abs=1e-4), True)  # max(1 - 0, -1) + 1
    assert _reward_with(batch, box, target + [0.3, 0.0, 0.0]) == (pytest.approx(0.4, abs=1e-4), False)  # 1 - 0.6
    assert _reward_with(batch, box, target + [1.5, 0.0, 0.0]) == (pytest.approx(-1.0), False)  # 1 - 3, clipped
    # pushing has no floor-contact penalty
    assert _reward_with(batch, box, target, floor_contact=True)[0] == pytest.approx(2.0, abs=1e-4)


@pytest.mark.parametrize("task", task_names())
def test_scripted_controller_solves_most_of_20_seeded_episodes(task):
    batch = IiwaBatch(task, num_envs=20, seed=2024)
    batch.reset()
    for _ in range(EPISODE_STEPS):
        _, _, over, info = batch.step(batch.task.scripted_action(batch.raw_state()))
    assert over
    print(f"{task}: {info['success'].sum()}/20 solved, final distances {np.round(info['distance_m'], 3)}")
    assert info["success"].sum() >= 16


@pytest.mark.parametrize("task", [t for t in task_names() if t not in STUDY_TASKS])
def test_each_added_tasks_scripted_controller_solves_95_of_100_seeded_episodes(task):
    """Every task beside the study's two is solvable as specified, and its random floor is low."""
    solved = {}
    for policy in ("scripted", "random"):
        batch = IiwaBatch(task, num_envs=100, seed=2024)
        batch.reset()
        rng = np.random.default_rng(0)
        for _ in range(EPISODE_STEPS):
            raw = batch.raw_state()
            actions = batch.task.scripted_action(raw) if policy == "scripted" else rng.uniform(-1, 1, (100, 3))
            _, _, over, info = batch.step(actions)
        assert over
        solved[policy] = int(info["success"].sum())
        batch.close()
    print(f"{task}: scripted {solved['scripted']}/100, random {solved['random']}/100")
    assert solved["scripted"] >= 95 and solved["random"] <= 10


def test_random_actions_rarely_solve_pushing():
    """The floor the scripted controller is measured against: random pushing mostly fails."""
    batch = IiwaBatch("pushing", num_envs=20, seed=2024)
    batch.reset()
    rng = np.random.default_rng(0)
    for _ in range(EPISODE_STEPS):
        _, _, _, info = batch.step(rng.uniform(-1, 1, (20, 3)))
    assert info["success"].sum() <= 4
