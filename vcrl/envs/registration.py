"""Gymnasium front ends: ``vcrl/Reaching-v0``, ``vcrl/Pushing-v0`` and one id per registered task (``task.gym_id``).

``gym.make("vcrl/Reaching-v0", obs_mode="image")`` gives one instance;
``gym.make_vec("vcrl/Reaching-v0", num_envs=16)`` gives a batched gymnasium ``VectorEnv``
(one process, all instances in lockstep); ``vcrl.envs.make_vec_env`` gives the SB3 form.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from vcrl.checkpoints import RunError
from vcrl.envs.task import gym_id, task_names
from vcrl.envs.vec import IiwaBatch, observation_space


class IiwaEnv(gym.Env):
    """One instance of a task as a gymnasium ``Env`` (no termination; truncation at 250 steps)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(self, task: str, obs_mode: str = "numeric", render_mode: str | None = None):
        if render_mode not in (None, "rgb_array"):
            raise RunError(f"unknown render_mode {render_mode!r}: use 'rgb_array' or None")
        self.render_mode = render_mode
        self.observation_space = observation_space(obs_mode)
        # rgb_array rendering needs the camera even when the agent observes numbers; it draws when render() asks
        # (SB3's make_vec_env asks for rgb_array on every env it makes, and a picture every step cost 20x the step)
        self.batch = IiwaBatch(task, 1, obs_mode, cameras=obs_mode != "numeric" or render_mode == "rgb_array")
        self.obs_mode = obs_mode
        self.action_space = self.batch.action_space
        self._frame: np.ndarray | None = None  # the batch's picture of the current state, when it renders

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        obs, info = self.batch.reset(seed)
        return self._obs(obs, info), _first(info)

    def step(self, action):
        obs, reward, episode_over, info = self.batch.step(action)
        return self._obs(obs, info), float(reward[0]), False, episode_over, _first(info)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return self._frame if self._frame is not None else self.batch.world.render_images()[0]

    def close(self):
        self.batch.close()

    def _obs(self, batch_obs, info):
        """The observation from what the batch returned: an image state is rendered once, by the batch; a numeric
        one only if ``render`` asks."""
        self._frame = batch_obs[0] if self.batch.obs_mode == "image" else None
        return batch_obs[0]


class IiwaVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` instances as one gymnasium ``VectorEnv``; resets in the same step."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, task: str, num_envs: int = 1, obs_mode: str = "numeric", **_ignored):
        self.batch = IiwaBatch(task, num_envs, obs_mode)
        self.num_envs = self.batch.num_envs
        self.single_observation_space = self.batch.observation_space
        self.single_action_space = self.batch.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if isinstance(seed, (list, tuple)):
            seed = seed[0]
        return self.batch.reset(seed)

    def step(self, actions):
        obs, rewards, episode_over, info = self.batch.step(actions)
        terminations = np.zeros(self.num_envs, dtype=bool)
        truncations = np.full(self.num_envs, episode_over)
        if episode_over:
            info = dict(info, final_obs=obs, final_info=dict(info))
            obs, _ = self.batch.reset()
        return obs, rewards, terminations, truncations, info

    def close_extras(self, **kwargs):
        self.batch.close()


def _first(info: dict) -> dict:
    return {key: value[0] for key, value in info.items()}


def register() -> None:
    """Register every task's id with gymnasium (idempotent)."""
    for task in task_names():
        env_id = gym_id(task)
        if env_id not in gym.registry:
            gym.register(
                id=env_id,
                entry_point="vcrl.envs.registration:IiwaEnv",
                vector_entry_point="vcrl.envs.registration:IiwaVectorEnv",
                kwargs={"task": task},
            )
