"""Watch a task: roll out a policy, stream it to Rerun, and save a contact sheet.

``vcrl rollout`` calls ``rollout``. Policies: ``random`` (uniform actions, the study's
floor) and ``scripted`` (the tasks' hand-written controllers, no learning).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from vcrl.checkpoints import RunError
from vcrl.envs.robot import EPISODE_STEPS
from vcrl.envs.vec import ACTION_DIM, IiwaBatch, make_task
from vcrl.plots import contact_sheet
from vcrl.rerun_io import RerunSink, log_state, open_recording

POLICIES = ("random", "scripted")
SHEET_EVERY_STEPS = 25  # one contact-sheet frame per half second of simulated time


@dataclass
class RolloutSummary:
    """What one task's rollout achieved, averaged over episodes and instances."""

    task: str
    policy: str
    episodes: int
    num_envs: int
    mean_return: float
    mean_distance_m: float  # over every step of every episode, as in the study's metric
    final_distance_m: float
    success_rate: float  # fraction of episodes that end within the success distance
    steps_per_s: float


def make_policy(name: str, task_name: str, seed: int):
    """A function (raw_state, num_envs) -> (num_envs, 3) actions."""
    if name == "random":
        rng = np.random.default_rng(seed)
        return lambda raw, n: rng.uniform(-1.0, 1.0, (n, ACTION_DIM))
    if name == "scripted":
        task = make_task(task_name)
        return lambda raw, n: task.scripted_action(raw)
    raise RunError(f"unknown policy {name!r}: choose one of {', '.join(POLICIES)}")


def rollout(
    tasks: list[str],
    policy: str = "random",
    episodes: int = 1,
    num_envs: int = 1,
    seed: int = 0,
    rerun: RerunSink = RerunSink("none"),
    sheet_path: str | Path | None = None,
    progress: bool = True,
) -> list[RolloutSummary]:
    """Roll ``policy`` out on each task; log to ``rerun``; save a contact sheet of instance 0."""
    for task in tasks:
        make_task(task)
    make_policy(policy, tasks[0], seed)
    if episodes < 1:
        raise RunError(f"--episodes must be at least 1, got {episodes}")
    summaries, sheet_rows = [], {}
    with open_recording(rerun, "vcrl-rollout") as rec:
        for task in tasks:
            summary, frames = _rollout_task(task, policy, episodes, num_envs, seed, rec, progress)
            summaries.append(summary)
            sheet_rows[task] = frames
    if sheet_path is not None:
        contact_sheet(sheet_rows, sheet_path)
    return summaries


def _rollout_task(task_name, policy_name, episodes, num_envs, seed, rec, progress):
    import rerun as rr
    from tqdm import tqdm

    batch = IiwaBatch(task_name, num_envs, "image", seed=seed)
    act = make_policy(policy_name, task_name, seed)
    returns, distances, final_distances, successes, frames = [], [], [], [], []
    started = time.perf_counter()
    bar = tqdm(total=episodes * EPISODE_STEPS, desc=f"{task_name} ({policy_name})", disable=not progress, unit="step")
    for episode in range(episodes):
        images, info = batch.reset()
        episode_return = np.zeros(num_envs)
        for t in range(EPISODE_STEPS):
            actions = act(batch.raw_state(), num_envs)
            next_images, reward, _, next_info = batch.step(actions)
            episode_return += reward
            distances.append(next_info["distance_m"])
            if rec is not None:
                rec.set_time("step", sequence=episode * EPISODE_STEPS + t)
                for k in range(num_envs):
                    prefix = f"{task_name}/env{k}"
                    rec.log(f"{prefix}/camera", rr.Image(images[k]))
                    log_state(rec, prefix, info["state"][k])
                    rec.log(f"{prefix}/action", rr.Scalars(np.asarray(actions[k], dtype=np.float64)))
                    rec.log(f"{prefix}/reward", rr.Scalars(float(reward[k])))
                    rec.log(f"{prefix}/distance_m", rr.Scalars(float(next_info["distance_m"][k])))
            if episode == 0 and t % SHEET_EVERY_STEPS == 0:
                frames.append((f"t={t}", images[0]))
            images, info = next_images, next_info
            bar.update(1)
        if episode == 0:
            frames.append((f"t={EPISODE_STEPS}", images[0]))
        returns.append(episode_return)
        final_distances.append(info["distance_m"])
        successes.append(info["success"])
    bar.close()
    elapsed = time.perf_counter() - started
    batch.close()
    summary = RolloutSummary(
        task=task_name,
        policy=policy_name,
        episodes=episodes,
        num_envs=num_envs,
        mean_return=float(np.mean(returns)),
        mean_distance_m=float(np.mean(distances)),
        final_distance_m=float(np.mean(final_distances)),
        success_rate=float(np.mean(successes)),
        steps_per_s=episodes * EPISODE_STEPS * num_envs / elapsed,
    )
    return summary, frames


def summary_table(summaries: list[RolloutSummary]) -> str:
    """A plain-text table of rollout summaries."""
    header = (
        f"{'task':<10} {'policy':<9} {'episodes':>8} {'return':>9} {'mean dist m':>11} {'final dist m':>12} "
        f"{'success':>8}"
    )
    lines = [header, "-" * len(header)]
    for s in summaries:
        lines.append(
            f"{s.task:<10} {s.policy:<9} {s.episodes * s.num_envs:>8} {s.mean_return:>9.1f} "
            f"{s.mean_distance_m:>11.3f} {s.final_distance_m:>12.3f} {s.success_rate:>8.2f}"
        )
    return "\n".join(lines)


def summaries_json(summaries: list[RolloutSummary]) -> dict:
    return {"rollouts": [asdict(s) for s in summaries]}
