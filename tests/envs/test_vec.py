"""The batched SB3 VecEnv and the gymnasium ids: shapes, episode length, seeding, bad input."""

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.env_checker import check_env

import vcrl.envs  # noqa: F401  (registers the gymnasium ids)
from vcrl.envs import IiwaBatch, make_vec_env
from vcrl.envs.robot import EPISODE_STEPS, STATE_DIM
from vcrl.envs.task import task_names


def test_vecenv_episodes_are_exactly_250_steps_and_auto_reset():
    env = make_vec_env("reaching", num_envs=3, seed=5)
    first = env.reset()
    rng = np.random.default_rng(0)
    done_steps = []
    for step in range(1, 2 * EPISODE_STEPS + 1):
        obs, rewards, dones, infos = env.step(rng.uniform(-1, 1, (3, 3)))
        assert obs.shape == (3, STATE_DIM) and rewards.shape == (3,)
        if dones.any():
            assert dones.all()
            assert all(info["TimeLimit.truncated"] for info in infos)
            assert infos[0]["terminal_observation"].shape == (STATE_DIM,)
            done_steps.append(step)
            # the returned observation starts the next episode: the arm is back upright
            np.testing.assert_allclose(obs[:, 6:13], first[:, 6:13], atol=1e-4)
    assert done_steps == [EPISODE_STEPS, 2 * EPISODE_STEPS]


@pytest.mark.parametrize("task", task_names())
def test_same_seed_gives_the_same_trajectory(task):
    def trajectory(seed):
        env = make_vec_env(task, num_envs=2, seed=seed)
        obs = [env.reset()]
        rng = np.random.default_rng(99)
        for _ in range(60):
            obs.append(env.step(rng.uniform(-1, 1, (2, 3)))[0])
        return np.stack(obs)

    a, b, c = trajectory(7), trajectory(7), trajectory(8)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a[0], c[0])  # another seed, other spawns


def test_vecenv_seed_method_controls_the_next_reset():
    env = make_vec_env("pushing", num_envs=2)
    env.seed(3)
    a = env.reset()
    env.seed(3)
    b = env.reset()
    np.testing.assert_array_equal(a, b)


def test_image_observations_carry_the_numeric_state():
    env = make_vec_env("pushing", num_envs=2, obs_mode="image", seed=0)
    obs = env.reset()
    assert obs.shape == (2, 224, 224, 3) and obs.dtype == np.uint8
    obs, _, _, infos = env.step(np.zeros((2, 3)))
    assert infos[0]["state"].shape == (STATE_DIM,)


def test_gymnasium_ids_make_single_and_vector_envs():
    env = gym.make("vcrl/Reaching-v0", obs_mode="numeric")
    check_env(env.unwrapped)  # SB3's checker: spaces, dtypes, reset/step contract
    obs, info = env.reset(seed=1)
    assert obs.shape == (STATE_DIM,) and obs.dtype == np.float32 and "distance_m" in info
    truncated, steps = False, 0
    while not truncated:
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert not terminated
        steps += 1
    assert steps == EPISODE_STEPS

    image_env = gym.make("vcrl/Pushing-v0", obs_mode="image")
    obs, _ = image_env.reset(seed=0)
    assert obs.shape == (224, 224, 3) and obs.dtype == np.uint8

    vec = gym.make_vec("vcrl/Pushing-v0", num_envs=4, vectorization_mode="vector_entry_point")
    obs, info = vec.reset(seed=0)
    assert obs.shape == (4, STATE_DIM)
    for _ in range(EPISODE_STEPS):
        obs, rewards, terminations, truncations, info = vec.step(vec.action_space.sample())
    assert truncations.all() and not terminations.any() and "final_obs" in info


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"task": "stacking"}, "unknown task 'stacking'"),
        ({"task": "reaching", "obs_mode": "depth"}, "unknown obs_mode 'depth'"),
        ({"task": "reaching", "num_envs": 0}, "num_envs must be a positive integer"),
        ({"task": "reaching", "num_envs": -3}, "num_envs must be a positive integer"),
    ],
)
def test_bad_construction_arguments_say_what_to_do(kwargs, message):
    with pytest.raises(ValueError, match=message):
        IiwaBatch(**kwargs)


def test_bad_actions_are_refused_with_a_clear_message():
    batch = IiwaBatch("reaching", num_envs=2)
    batch.reset()
    with pytest.raises(ValueError, match=r"actions must have shape \(2, 3\)"):
        batch.step(np.zeros((2, 4)))
    with pytest.raises(ValueError, match=r"NaN or infinity \(instances \[1\]\)"):
        batch.step(np.array([[0.0, 0.0, 0.0], [0.0, np.nan, 0.0]]))
    batch.step(np.zeros((2, 3)))  # the batch still works afterwards


def test_rgb_array_rendering_beside_numeric_observations():
    env = gym.make("vcrl/Reaching-v0", obs_mode="numeric", render_mode="rgb_array")
    obs, _ = env.reset(seed=0)
    frame = env.render()
    assert obs.shape == (STATE_DIM,) and frame.shape == (224, 224, 3) and frame.dtype == np.uint8
