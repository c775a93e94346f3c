"""An environment split over worker processes is its shards side by side, and fails loudly."""

import functools
import os
import signal

import numpy as np
import pytest
import torch

from vcrl.checkpoints import RunError
from vcrl.envs.robot import EPISODE_STEPS
from vcrl.envs.sharded import ShardedVecEnv, shard_seed, shard_sizes
from vcrl.envs.vec import make_vec_env, observation_space
from vcrl.observers import ObservationSource, make_observer
from vcrl.ppo import PPOConfig, env_workers


def _shards(task, sizes, obs_mode, seed, observer=None):
    return [make_vec_env(task, n, obs_mode, seed=shard_seed(seed, k), observer=observer) for k, n in enumerate(sizes)]


def test_instances_split_evenly_and_seeds_differ_per_shard():
    assert shard_sizes(100, 2) == [50, 50] and shard_sizes(5, 3) == [2, 2, 1]
    assert shard_seed(3, 0) != shard_seed(3, 1) and shard_seed(3, 1) == shard_seed(3, 1) and shard_seed(None, 1) is None


def test_a_numeric_sharded_env_steps_exactly_like_its_shards_through_an_episode_end(rng):
    sharded = ShardedVecEnv("pushing", 5, "numeric", 7, None, observation_space("numeric"), workers=2)
    shards = _shards("pushing", [3, 2], "numeric", 7)
    np.testing.assert_array_equal(sharded.reset(), np.concatenate([s.reset() for s in shards]))
    for step in range(EPISODE_STEPS + 3):  # across the auto-reset
        actions = rng.uniform(-1, 1, (5, 3))
        obs, rewards, dones, infos = sharded.step(actions)
        parts = [s.step(actions[a:b]) for s, (a, b) in zip(shards, [(0, 3), (3, 5)])]
        np.testing.assert_array_equal(obs, np.concatenate([p[0] for p in parts]))
        np.testing.assert_array_equal(rewards, np.concatenate([p[1] for p in parts]))
        np.testing.assert_array_equal(dones, np.concatenate([p[2] for p in parts]))
        theirs = [i for p in parts for i in p[3]]
        assert [i["distance_m"] for i in infos] == [i["distance_m"] for i in theirs]
        if step == EPISODE_STEPS - 1:
            assert dones.all() and all(i["TimeLimit.truncated"] for i in infos)
            np.testing.assert_array_equal(
                np.stack([i["terminal_observation"] for i in infos]),
                np.stack([i["terminal_observation"] for i in theirs]),
            )
    sharded.seed(11)
    for s, k in zip(shards, range(2)):
        s.seed(shard_seed(11, k))
    np.testing.assert_array_equal(sharded.reset(), np.concatenate([s.reset() for s in shards]))
    sharded.close()
    for s in shards:
        s.close()


def test_a_features_sharded_env_gives_its_shards_backbone_features(rng):
    source = ObservationSource("features", "reaching")
    observer = make_observer(source)
    sharded = ShardedVecEnv(
        "reaching",
        3,
        "features",
        2,
        functools.partial(make_observer, source),
        observation_space("features", observer),
        workers=2,
    )
    shards = _shards("reaching", [2, 1], "features", 2, observer)
    assert sharded.observation_space.shape == (1280,)
    ours, theirs = sharded.reset(), np.concatenate([s.reset() for s in shards])
    np.testing.assert_allclose(ours, theirs, rtol=1e-3, atol=1e-3)
    for _ in range(3):
        actions = rng.uniform(-1, 1, (3, 3))
        ours = sharded.step(actions)[0]
        theirs = np.concatenate([shards[0].step(actions[:2])[0], shards[1].step(actions[2:])[0]])
        np.testing.assert_allclose(ours, theirs, rtol=1e-3, atol=1e-3)
    frames = sharded.get_images()
    assert len(frames) == 3 and frames[0].shape == (224, 224, 3)
    sharded.close()
    for s in shards:
        s.close()


def test_a_worker_that_cannot_start_or_dies_is_a_one_line_error(rng):
    bad = ObservationSource("srl", "reaching", encoder="/nonexistent/oracle.ckpt")
    with pytest.raises(RunError, match=r"environment worker 0 failed during start: .*nonexistent"):
        ShardedVecEnv(
            "reaching", 2, "srl", 0, functools.partial(make_observer, bad), observation_space("numeric"), workers=2
        )

    env = ShardedVecEnv("reaching", 4, "numeric", 0, None, observation_space("numeric"), workers=2)
    env.reset()
    os.kill(env.processes[1].pid, signal.SIGKILL)
    env.processes[1].join(10)
    with pytest.raises(RunError, match=r"environment worker 1 died during step \(exit code -9\)"):
        env.step(rng.uniform(-1, 1, (4, 3)))
    env.close()  # with a dead worker: returns, leaves nothing running
    assert not any(p.is_alive() for p in env.processes)


def test_image_agents_on_the_cpu_get_one_worker_per_torch_thread_from_16_instances():
    threads = torch.get_num_threads()
    config = PPOConfig(task="reaching", obs="features", num_envs=16)
    assert env_workers(config, "cpu") == min(16, threads)
    assert env_workers(PPOConfig(task="reaching", obs="features", num_envs=8), "cpu") == 1
    assert env_workers(config, "cuda") == 1
    assert env_workers(PPOConfig(task="reaching", obs="numeric"), "cpu") == 1
    assert env_workers(PPOConfig(task="reaching", obs="features", num_envs=8, env_workers=3), "cpu") == 3
    assert env_workers(PPOConfig(task="reaching", obs="features", num_envs=1), "cpu") == 1
