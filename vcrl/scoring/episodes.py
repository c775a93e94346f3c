"""Scoring one agent on episodes: the study's metric (thesis 5.1), mean distance over the episode (end effector to
target, or box to target) on episodes of 250 steps from a fixed evaluation seed, with deterministic (mean)
actions, the success rate (episodes whose last step passes the task's success test) and the return; a snapshot, a
model, a sequence agent at one position of its sequence (its one-hot after the observation, the weights its
method's view gives it), and the random agent, the floor."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vcrl.checkpoints import RunError
from vcrl.envs.robot import EPISODE_STEPS
from vcrl.envs.vec import ACTION_DIM, IiwaBatch

EVAL_SEED = 1_000_003  # never a training seed


OBSERVER_KEYS = ("obs", "task", "backbone", "backbone_weights", "encoder_seed", "encoder_learner")  # one observer each


EVAL_EPISODES = 100


MAX_INSTANCES = 100  # episodes run side by side, one per instance


@dataclass
class Result:
    """One policy's result on one task: mean distance over the episodes, success rate, mean return."""

    mean_distance_m: float
    success_rate: float
    mean_return: float


def evaluate_policy(
    task: str, obs_mode: str, act, episodes: int = EVAL_EPISODES, seed: int = EVAL_SEED, observer=None
) -> Result:
    """Score ``act`` ((N, ...) observations -> (N, 3) actions) over ``episodes`` episodes
    (image-based observations observe through ``observer``)."""
    instances = min(episodes, MAX_INSTANCES)
    batch = IiwaBatch(task, instances, obs_mode, seed=seed, observer=observer)
    distances, successes, returns = [], [], []
    while len(returns) < episodes:
        obs, _ = batch.reset()
        episode_return, episode_distance = np.zeros(instances), np.zeros(instances)
        for _ in range(EPISODE_STEPS):
            obs, reward, _, info = batch.step(act(obs))
            episode_return += reward
            episode_distance += info["distance_m"]
        distances.extend(episode_distance / EPISODE_STEPS)
        successes.extend(info["success"])
        returns.extend(episode_return)
    batch.close()
    n = episodes
    return Result(float(np.mean(distances[:n])), float(np.mean(successes[:n])), float(np.mean(returns[:n])))


def random_actor(seed: int):
    rng = np.random.default_rng(seed)
    return lambda obs: rng.uniform(-1.0, 1.0, (len(obs), ACTION_DIM))


def snapshot_actor(model):
    return lambda obs: model.predict(obs, deterministic=True)[0]


def evaluate_snapshot(
    run: str | Path,
    config: dict,
    path: str | Path,
    episodes: int = EVAL_EPISODES,
    seed: int = EVAL_SEED,
    observers: dict | None = None,
) -> Result:
    """Score one agent snapshot on ``config["task"]`` with the observations of ``config``
    (an agent manifest's config: its ``obs`` and, for image-based observations, where they come from).
    ``observers``: a cache of loaded observers (backbone + encoder) shared between calls."""
    from vcrl.agents import load_snapshot

    return evaluate_model(run, config, load_snapshot(path, device="cpu"), path, episodes, seed, observers)


def evaluate_model(run, config: dict, model, path, episodes: int, seed: int, observers: dict | None = None) -> Result:
    """Score an SB3 ``model`` as ``evaluate_snapshot`` scores a snapshot (``path`` names it in errors)."""
    return evaluate_actor(run, config, snapshot_actor(model), model, path, episodes, seed, observers)


def evaluate_actor(
    run, config: dict, act, model, path, episodes, seed, observers: dict | None, extra: int = 0
) -> Result:
    """Score ``act``, an actor of ``model`` whose input has ``extra`` entries after the observation (a task input),
    on ``config["task"]`` with the observations of ``config`` (an agent manifest's config); ``observers``: a cache
    of loaded observers (backbone + encoder) shared between calls."""
    from vcrl.devices import resolve_device
    from vcrl.observers import agent_observer

    key = tuple(config.get(k) for k in OBSERVER_KEYS)
    observers = {} if observers is None else observers
    if key not in observers:
        observers[key] = agent_observer(run, config, resolve_device("auto"))
    observer = observers[key]
    expected = IiwaBatch.observation_shape(config["obs"], observer)
    wanted = (expected[0] + extra,) if extra else expected
    if tuple(model.observation_space.shape) != wanted:
        told = f" with a {extra}-entry task input" if extra else ""
        raise RunError(
            f"{path} expects observations of shape {model.observation_space.shape}, "
            f"but {config['obs']} observations{told} have shape {wanted}: the snapshot belongs to another agent"
        )
    if config["obs"] != "numeric":
        return evaluate_policy(config["task"], config["obs"], act, episodes, seed, observer)
    from vcrl.processes import torch_threads

    # the numeric agents' small MLP on at most 100 states a step: one thread, as in training (measured: several
    # threads made each layer 5-7x slower where another process held a core)
    with torch_threads(1):
        return evaluate_policy(config["task"], config["obs"], act, episodes, seed, observer)


def evaluate_sequence_model(
    run, cfg: dict, model, protection, position: int, path, episodes: int, seed: int, observers
):
    """Score a sequence agent (``model`` and its method's ``protection``) on position ``position`` of its sequence:
    that position's one-hot after each observation, the weights ``protection.view`` gives it."""
    from vcrl.agents import position_config

    single, num = position_config(cfg, position), len(cfg["tasks"])
    with protection.view(position):
        act = task_input_actor(model, position, num)
        return evaluate_actor(run, single, act, model, path, episodes, seed, observers, extra=num)


def task_input_actor(model, position: int, num_positions: int):
    """The deterministic actor of a ``model`` whose input is the observation and a position's one-hot."""
    from vcrl.envs.vec import with_task_input

    return lambda obs: model.predict(with_task_input(obs, position, num_positions), deterministic=True)[0]
