"""Many iiwa instances stepped in lockstep in one process, as one Stable-Baselines3 ``VecEnv``.

Two cores cannot run 100 subprocesses, so the batch lives in one process: one SAPIEN
scene for numeric batches, one scene per instance when cameras render (see
``robot.IiwaWorld``). All episodes start together and last exactly 250 steps, so every
instance ends its episode on the same step and is reset together.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from vcrl.checkpoints import RunError
from vcrl.envs.robot import EPISODE_STEPS, IMAGE_SIZE, STATE_DIM, IiwaWorld
from vcrl.envs.task import make_task

OBS_MODES = ("numeric", "image")  # what the simulation gives; an observer turns frames into the image-based obs types
ACTION_DIM = 3


def observation_space(obs_mode: str, observer=None) -> gym.spaces.Box:
    """The space of one instance's observation in ``obs_mode``: the numeric state, the camera image, or
    (any other name, with an ``observer``) the observer's vectors of the images."""
    if obs_mode == "numeric":
        return gym.spaces.Box(-1.0, 1.0, (STATE_DIM,), np.float32)
    if obs_mode == "image":
        return gym.spaces.Box(0, 255, (IMAGE_SIZE, IMAGE_SIZE, 3), np.uint8)
    if observer is None:
        raise RunError(
            f"unknown obs_mode {obs_mode!r} without an observer: choose {' or '.join(OBS_MODES)}, or pass the "
            "observer of an image-based observation (features, srl, csrl: vcrl.observers.make_observer)"
        )
    return gym.spaces.Box(-np.inf, np.inf, (observer.dim,), np.float32)


ACTION_SPACE = gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)


class IiwaBatch:
    """``num_envs`` instances of one task, observed as numeric states or camera images.

    ``step`` returns batched arrays; it never resets by itself (the adapters do).
    """

    def __init__(
        self,
        task: str,
        num_envs: int = 1,
        obs_mode: str = "numeric",
        seed: int | None = None,
        observer=None,
        cameras: bool | None = None,
    ):
        """``observer`` (a ``vcrl.observers.VisionObserver``) turns frames and previous actions into the
        observations of the image-based observations ``features``, ``srl`` and ``csrl``. ``cameras``: build the
        instances' cameras (default: where the observations are images), so that ``world.render_images`` can
        draw numeric instances on demand."""
        if not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise RunError(f"num_envs must be a positive integer, got {num_envs!r}")
        self.task = make_task(task)
        self.observation_space = observation_space(obs_mode, observer)
        self.action_space = ACTION_SPACE
        self.num_envs, self.obs_mode = int(num_envs), obs_mode
        self.observer = observer if obs_mode not in OBS_MODES else None
        self.prev_action = np.zeros((self.num_envs, ACTION_DIM), np.float32)
        self.world = IiwaWorld(self.task, self.num_envs, render=obs_mode != "numeric" if cameras is None else cameras)
        self.rng = np.random.default_rng(seed)
        self.elapsed_steps = 0

    @staticmethod
    def observation_shape(obs_mode: str, observer=None) -> tuple[int, ...]:
        """The shape of one instance's observation in ``obs_mode``."""
        return observation_space(obs_mode, observer).shape

    def reset(self, seed: int | None = None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Start a new episode in every instance; returns (observations, info)."""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        target, obj = self.task.sample_spawn(self.rng, self.num_envs)
        self.world.reset(target, obj)
        self.elapsed_steps = 0
        self.prev_action[:] = 0.0
        obs, _, info = self._observe()
        return obs, info

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool, dict[str, np.ndarray]]:
        """Apply (N, 3) actions for one 20 ms control step.

        Returns (observations, rewards (N,), episode_over, info) where info holds
        ``state`` (N, 32), ``distance_m``, ``success`` and ``floor_contact`` (N,).
        """
        actions = self._check_actions(actions)
        self.world.apply_actions(actions)
        self.world.step_physics()
        self.elapsed_steps += 1
        self.prev_action[:] = actions
        obs, reward, info = self._observe()
        return obs, reward, self.elapsed_steps >= EPISODE_STEPS, info

    def _observe(self):
        raw = self.world.refresh()
        contact = self.world.floor_contact() if self.task.penalises_floor_contact else np.zeros(self.num_envs, bool)
        distance = self.task.distance(raw)
        reward, success = self.task.reward(distance, contact, raw)
        state = self.world.normalised_state()
        info = {"state": state, "distance_m": distance, "success": success, "floor_contact": contact}
        if self.obs_mode == "numeric":
            obs = state
        elif self.observer is None:
            obs = self.world.render_images()
        else:
            obs = self.observer.observe(self.world, self.prev_action)
        return obs, reward.astype(np.float32), info

    def _check_actions(self, actions) -> np.ndarray:
        actions = np.asarray(actions, dtype=np.float64)
        if actions.shape == (ACTION_DIM,) and self.num_envs == 1:
            actions = actions[None]
        if actions.shape != (self.num_envs, ACTION_DIM):
            raise RunError(
                f"actions must have shape ({self.num_envs}, {ACTION_DIM}) for {self.num_envs} instance(s), "
                f"got {actions.shape}"
            )
        if not np.isfinite(actions).all():
            bad = sorted({int(i) for i in np.argwhere(~np.isfinite(actions))[:, 0]})
            raise RunError(f"actions contain NaN or infinity (instances {bad}): check the policy's outputs")
        return np.clip(actions, -1.0, 1.0)

    def raw_state(self) -> dict[str, np.ndarray]:
        """Unnormalised state of every instance (see ``IiwaWorld.read``)."""
        return self.world.read()

    def close(self) -> None:
        self.world.close()


class BatchVecEnv(VecEnv):
    """A ``VecEnv`` whose instances share one set of attributes and methods: the batch's own."""

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        return [getattr(self, attr_name)] * len(self._get_indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        result = getattr(self, method_name)(*method_args, **method_kwargs)
        return [result] * len(self._get_indices(indices))

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False] * len(self._get_indices(indices))


class IiwaVecEnv(BatchVecEnv):
    """A Stable-Baselines3 ``VecEnv`` over one ``IiwaBatch``.

    Follows SB3's conventions: auto-reset at the episode's end, with the last observation
    in ``info["terminal_observation"]`` and ``info["TimeLimit.truncated"] = True`` (episodes
    end by the time limit only, so PPO bootstraps from the value of the last state).
    """

    def __init__(self, task: str, num_envs: int = 1, obs_mode: str = "numeric", seed: int | None = None, observer=None):
        self.batch = IiwaBatch(task, num_envs, obs_mode, seed, observer)
        self.render_mode = None
        super().__init__(num_envs, self.batch.observation_space, self.batch.action_space)
        self.task_name, self.obs_mode = task, obs_mode
        self._actions: np.ndarray | None = None
        if seed is not None:
            self.seed(seed)  # SB3's way: applied by the next reset

    def reset(self) -> np.ndarray:
        obs, _ = self.batch.reset(self._seeds[0])  # None: the batch's random stream goes on
        self._reset_seeds()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self):
        obs, rewards, episode_over, info = self.batch.step(self._actions)
        if self.obs_mode == "numeric":
            del info["state"]  # the observation already is the state
        # one Python value per instance and key, built column-wise: this runs every step
        columns = [value.tolist() if value.ndim == 1 else list(value) for value in info.values()]
        infos = [dict(zip(info, values)) for values in zip(*columns)]
        dones = np.zeros(self.num_envs, bool)  # np.zeros, then True in place: np.full costs 4x as much
        if episode_over:
            dones[:] = True
            for k in range(self.num_envs):
                infos[k]["terminal_observation"] = obs[k]
                infos[k]["TimeLimit.truncated"] = True
            obs, _ = self.batch.reset()
        return obs, rewards, dones, infos

    def close(self) -> None:
        self.batch.close()

    def get_images(self) -> Sequence[np.ndarray]:
        return list(self.batch.world.render_images())


def make_vec_env(
    task: str, num_envs: int = 100, obs_mode: str = "numeric", seed: int | None = None, observer=None
) -> IiwaVecEnv:
    """``num_envs`` instances of ``task`` as one SB3 ``VecEnv`` (the study uses 100); image-based
    observations (features, srl, csrl) need ``observer`` (``vcrl.observers.make_observer``)."""
    return IiwaVecEnv(task, num_envs, obs_mode, seed, observer)


def with_task_input(obs: np.ndarray, position: int, num_positions: int) -> np.ndarray:
    """(N, D) observations followed by the one-hot of ``position`` among ``num_positions``: (N, D + num_positions)."""
    code = np.zeros((len(obs), num_positions), np.float32)
    code[:, position] = 1.0
    return np.concatenate([obs, code], axis=1)


class TaskInputVecEnv(BatchVecEnv):
    """Instances of one or several tasks as one SB3 ``VecEnv``, each observation followed by the one-hot of its
    position in a task sequence (Continual World's task input): one position's instances while an agent learns
    that position, every position's at once for multitask training.

    ``parts``: (a ``VecEnv`` of vector observations, its position in ``0 .. num_positions - 1``), stepped one
    after another; the terminal observations SB3 bootstraps from carry the one-hot too.
    """

    def __init__(self, parts: list[tuple[VecEnv, int]], num_positions: int):
        first = parts[0][0].observation_space
        if len(first.shape) != 1 or any(env.observation_space.shape != first.shape for env, _ in parts):
            raise RunError("a task input follows vector observations of one width in every part")
        self.parts, self.num_positions = parts, num_positions
        width = first.shape[0] + num_positions
        space = gym.spaces.Box(
            np.concatenate([np.broadcast_to(first.low, first.shape), np.zeros(num_positions)]).astype(np.float32),
            np.concatenate([np.broadcast_to(first.high, first.shape), np.ones(num_positions)]).astype(np.float32),
            (width,),
            np.float32,
        )
        self.render_mode = None
        super().__init__(sum(env.num_envs for env, _ in parts), space, ACTION_SPACE)
        self._actions: np.ndarray | None = None

    def reset(self) -> np.ndarray:
        return np.concatenate([with_task_input(env.reset(), k, self.num_positions) for env, k in self.parts])

    def seed(self, seed: int | None = None) -> list:
        """Seed every part (part i with ``seed + 7919 i``), applied at the next reset."""
        for i, (env, _) in enumerate(self.parts):
            env.seed(None if seed is None else seed + 7919 * i)
        return [seed] * self.num_envs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self):
        out_obs, out_rewards, out_dones, out_infos, start = [], [], [], [], 0
        for env, k in self.parts:
            obs, rewards, dones, infos = env.step(self._actions[start : start + env.num_envs])
            start += env.num_envs
            for info in infos:
                if "terminal_observation" in info:
                    info["terminal_observation"] = with_task_input(
                        info["terminal_observation"][None], k, self.num_positions
                    )[0]
            out_obs.append(with_task_input(obs, k, self.num_positions))
            out_rewards.append(rewards)
            out_dones.append(dones)
            out_infos.extend(infos)
        return np.concatenate(out_obs), np.concatenate(out_rewards), np.concatenate(out_dones), out_infos

    def close(self) -> None:
        for env, _ in self.parts:
            env.close()
