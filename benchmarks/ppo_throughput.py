"""Environment steps/s of `vcrl ppo` vs plain Stable-Baselines3 PPO, and collection overhead.

In one run, on the numeric reaching task with the study's hyperparameters:
  1. bare:    stepping the SAPIEN scenes of an IiwaBatch with random actions, no policy;
  2. vcrl:    vcrl's PPO setup (one batched VecEnv) - collection alone, and collection + updates;
  3. plain:   SB3 PPO with its default DummyVecEnv over single `vcrl/Reaching-v0` envs
              (one SAPIEN scene each), same policy and hyperparameters.

    .venv/bin/python benchmarks/ppo_throughput.py [--num-envs 100] [--iterations 2]

Goals (2 cores): vcrl collection <= 1.25x the cost of bare stepping; vcrl faster
than plain SB3 (ratio printed); a whole 1M-step numeric run under 20 minutes (estimated
from the measured iteration time: 40 iterations of 25,000 steps).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch


def build(env, seed=0):
    from stable_baselines3 import PPO

    from vcrl.agents import BATCH_SIZE, MAX_GRAD_NORM, N_EPOCHS, N_STEPS, ExponentialDecay
    from vcrl.models.policy import StudyActorCritic

    return PPO(
        StudyActorCritic,
        env,
        learning_rate=ExponentialDecay(),
        n_steps=N_STEPS,
        batch_size=BATCH_SIZE,
        n_epochs=N_EPOCHS,
        max_grad_norm=MAX_GRAD_NORM,
        seed=seed,
        device="cpu",
        verbose=0,
    )


def time_iterations(model, iterations: int) -> tuple[float, float]:
    """(collection seconds, update seconds) per PPO iteration, averaged; one warm-up iteration first."""
    model._setup_learn(model.n_steps * model.n_envs * (iterations + 1))
    callback = model._init_callback(None)
    collect, update = [], []
    for k in range(iterations + 1):
        t0 = time.perf_counter()
        model.collect_rollouts(model.env, callback, model.rollout_buffer, n_rollout_steps=model.n_steps)
        t1 = time.perf_counter()
        model.train()
        t2 = time.perf_counter()
        if k:
            collect.append(t1 - t0)
            update.append(t2 - t1)
    return float(np.mean(collect)), float(np.mean(update))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--num-envs", type=int, default=100)
    parser.add_argument("--iterations", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(1)  # as `vcrl ppo` does on the CPU
    import gymnasium as gym
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

    import vcrl.envs  # noqa: F401  (registers vcrl/Reaching-v0)
    from vcrl.envs import IiwaBatch, make_vec_env

    n, steps_per_iter = args.num_envs, 250 * args.num_envs

    batch = IiwaBatch("reaching", n, seed=0)
    batch.reset()
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for _ in range(250):
        batch.step(rng.uniform(-1, 1, (n, 3)))
    bare_s = time.perf_counter() - t0
    batch.close()

    vcrl_collect, vcrl_update = time_iterations(build(VecMonitor(make_vec_env("reaching", n, seed=0))), args.iterations)
    plain_env = VecMonitor(DummyVecEnv([lambda: gym.make("vcrl/Reaching-v0") for _ in range(n)]))
    plain_collect, plain_update = time_iterations(build(plain_env), args.iterations)

    report = {
        "num_envs": n,
        "bare_steps_per_s": steps_per_iter / bare_s,
        "vcrl_collect_steps_per_s": steps_per_iter / vcrl_collect,
        "vcrl_steps_per_s": steps_per_iter / (vcrl_collect + vcrl_update),
        "plain_sb3_collect_steps_per_s": steps_per_iter / plain_collect,
        "plain_sb3_steps_per_s": steps_per_iter / (plain_collect + plain_update),
        "vcrl_update_s_per_iteration": vcrl_update,
        "collection_cost_over_bare": vcrl_collect / bare_s,
        "vcrl_over_plain_sb3": (plain_collect + plain_update) / (vcrl_collect + vcrl_update),
        "estimated_1m_step_run_min": 1_000_000 / steps_per_iter * (vcrl_collect + vcrl_update) / 60,
        "goals": {
            "collection_cost_over_bare_max": 1.25,
            "vcrl_over_plain_sb3_min": 1.0,
            "estimated_1m_step_run_min_max": 20,
        },
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
