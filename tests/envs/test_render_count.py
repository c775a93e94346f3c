"""Every front end renders each state once: the gymnasium Env, the gymnasium VectorEnv, the SB3 VecEnv, vcrl rollout.

(The sharded workers step an ``IiwaVecEnv`` each, the front end counted here.)
"""

import gymnasium as gym
import numpy as np
import pytest

import vcrl.envs  # noqa: F401  (registers the ids)
from vcrl.envs.robot import IiwaWorld
from vcrl.envs.vec import make_vec_env

STEPS = 4


@pytest.fixture
def renders(monkeypatch):
    count = {"calls": 0}
    original = IiwaWorld.render_images

    def counted(self, *args, **kwargs):
        count["calls"] += 1
        return original(self, *args, **kwargs)

    monkeypatch.setattr(IiwaWorld, "render_images", counted)
    return count


def test_the_gymnasium_env_renders_each_step_once(renders):
    env = gym.make("vcrl/Pushing-v0", obs_mode="image", render_mode="rgb_array")
    obs, _ = env.reset(seed=0)
    for _ in range(STEPS):
        obs, *_ = env.step(env.action_space.sample())
    assert renders["calls"] == 1 + STEPS
    np.testing.assert_array_equal(env.render(), obs)  # the picture of the current state, not drawn again
    assert renders["calls"] == 1 + STEPS
    env.close()


def test_a_numeric_gymnasium_env_with_rgb_array_renders_only_when_asked(renders):
    """SB3's make_vec_env makes every env with render_mode="rgb_array": its steps must not draw pictures."""
    from stable_baselines3.common.env_util import make_vec_env

    env = gym.make("vcrl/Reaching-v0", obs_mode="numeric", render_mode="rgb_array")
    obs, _ = env.reset(seed=0)
    for _ in range(STEPS):
        obs, *_ = env.step(env.action_space.sample())
    assert renders["calls"] == 0 and obs.shape == (32,)
    frame = env.render()
    assert frame.shape == (224, 224, 3) and frame.dtype == np.uint8 and frame.std() > 0
    assert renders["calls"] == 1
    env.close()
    venv = make_vec_env("vcrl/Reaching-v0", n_envs=1, seed=0)
    venv.reset()
    for _ in range(STEPS):
        venv.step(np.zeros((1, 3), np.float32))
    assert renders["calls"] == 1  # none more
    venv.close()


def test_the_gymnasium_vector_env_renders_each_step_once(renders):
    env = gym.make_vec("vcrl/Reaching-v0", num_envs=2, vectorization_mode="vector_entry_point", obs_mode="image")
    env.reset(seed=0)
    for _ in range(STEPS):
        env.step(env.action_space.sample())
    assert renders["calls"] == 1 + STEPS  # one call renders every instance
    env.close()


def test_the_sb3_vec_env_renders_each_step_once(renders):
    env = make_vec_env("reaching", num_envs=2, obs_mode="image", seed=0)
    env.reset()
    for _ in range(STEPS):
        env.step(np.zeros((2, 3)))
    assert renders["calls"] == 1 + STEPS
    env.close()


def test_rollout_renders_each_step_once(renders):
    from vcrl.rollout import rollout

    rollout(["reaching"], "random", episodes=1, num_envs=1, seed=0, progress=False)
    assert renders["calls"] == 1 + 250
