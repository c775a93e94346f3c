"""Evaluate every snapshot of every PPO agent of a run: ``vcrl eval`` calls ``evaluate_run``.

The study's metric (thesis 5.1): mean distance over the episode, end effector to target
(reaching) or box to target (pushing), on 100 episodes of 250 steps from a fixed
evaluation seed, with deterministic (mean) actions; mean and std over seeds. Also the
success rate (episodes that end within 0.1 m) and the return. The random agent (uniform
actions) is the floor.
"""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from vcrl.checkpoints import RunError, agent_dirs, atomic_path, read_manifest, snapshots, write_csv, write_json
from vcrl.envs.robot import EPISODE_STEPS
from vcrl.envs.vec import ACTION_DIM, IiwaBatch

EVAL_SEED = 1_000_003  # never a training seed
EVAL_EPISODES = 100
MAX_INSTANCES = 100  # episodes run side by side, one per instance
THESIS_MEAN_DISTANCE_M = {("reaching", "numeric"): 0.114, ("pushing", "numeric"): 0.219,
                          ("reaching", "features"): 0.452, ("pushing", "features"): 0.246,
                          ("reaching", "srl"): 0.429, ("pushing", "srl"): 0.194,
                          ("reaching", "csrl"): 0.408, ("pushing", "csrl"): 0.203}  # thesis 5.1 (SPEC 7)


@dataclass
class Score:
    """One policy's result on one task."""

    mean_distance_m: float
    success_rate: float
    mean_return: float


def evaluate_policy(task: str, obs_mode: str, act, episodes: int = EVAL_EPISODES, seed: int = EVAL_SEED,
                    observer=None) -> Score:
    """Score ``act`` ((N, ...) observations -> (N, 3) actions) over ``episodes`` episodes
    (image-based inputs observe through ``observer``)."""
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
    return Score(float(np.mean(distances[:n])), float(np.mean(successes[:n])), float(np.mean(returns[:n])))


def random_actor(seed: int):
    rng = np.random.default_rng(seed)
    return lambda obs: rng.uniform(-1.0, 1.0, (len(obs), ACTION_DIM))


def snapshot_actor(model):
    return lambda obs: model.predict(obs, deterministic=True)[0]


def evaluate_snapshot(run: str | Path, config: dict, path: str | Path, episodes: int = EVAL_EPISODES,
                      seed: int = EVAL_SEED, observers: dict | None = None) -> Score:
    """Score one agent snapshot on ``config["task"]`` with the observations of ``config``
    (an agent manifest's config: its ``obs`` and, for image inputs, where they come from).
    ``observers``: a cache of loaded observers (backbone + encoder) shared between calls."""
    from vcrl.ppo import agent_observer, load_snapshot, resolve_device

    model = load_snapshot(path, device="cpu")
    key = tuple(config.get(k) for k in ("obs", "task", "backbone", "backbone_weights", "encoder_seed"))
    observers = {} if observers is None else observers
    if key not in observers:
        observers[key] = agent_observer(run, config, resolve_device("auto"))
    observer = observers[key]
    expected = IiwaBatch.observation_shape(config["obs"], observer)
    if tuple(model.observation_space.shape) != expected:
        raise RunError(f"{path} expects observations of shape {model.observation_space.shape}, "
                       f"but {config['obs']} observations have shape {expected}: the snapshot belongs to another agent")
    return evaluate_policy(config["task"], config["obs"], snapshot_actor(model), episodes, seed, observer)


def evaluate_run(run: str | Path, episodes: int = EVAL_EPISODES, seed: int = EVAL_SEED, progress: bool = True,
                 tasks: list[str] | None = None, obs: list[str] | None = None, vision_episodes: int | None = None) -> dict:
    """Score every snapshot of every agent in ``run`` (optionally only some tasks or inputs);
    write RUN/eval/ppo/*; return the report. ``vision_episodes``: fewer episodes for the
    image-based agents, whose every step renders and runs the backbone (default: ``episodes``)."""
    from tqdm import tqdm

    run = Path(run)
    agents = agent_dirs(run)
    if not agents:
        raise RunError(f"{run} holds no PPO agents (no {run}/ppo/*/manifest.json): train one with `vcrl ppo --run {run}`")
    out_dir = run / "eval" / "ppo"
    cache_path = out_dir / "cache.json"
    cache = json.loads(cache_path.read_text()) if cache_path.is_file() else {}
    rows, floors = [], {}
    configs = {a: read_manifest(a)["config"] for a in agents}
    for wanted, key in ((tasks, "task"), (obs, "obs")):
        if wanted:
            have = sorted({c[key] for c in configs.values()})
            missing = [w for w in wanted if w not in have]
            if missing:
                raise RunError(f"{run} has no agents with {key} {', '.join(missing)} (it has {', '.join(have)})")
            configs = {a: c for a, c in configs.items() if c[key] in wanted}
    work = [(a, cfg, step, path) for a, cfg in configs.items() for step, path in snapshots(a)]
    observers: dict = {}  # one backbone and encoder per input source, not one per snapshot
    for task in sorted({cfg["task"] for _, cfg, _, _ in work}):
        key = f"random|{task}|{episodes}|{seed}"
        if key not in cache:
            cache[key] = asdict(evaluate_policy(task, "numeric", random_actor(seed), episodes, seed))
        floors[task] = cache[key]
    for agent, cfg, step, path in tqdm(work, desc="eval snapshots", disable=not progress, unit="snapshot"):
        stat = path.stat()
        n = episodes if cfg["obs"] == "numeric" or vision_episodes is None else vision_episodes
        key = f"{path.resolve()}|{stat.st_size}|{stat.st_mtime_ns}|{n}|{seed}"
        if key not in cache:
            cache[key] = asdict(evaluate_snapshot(run, cfg, path, n, seed, observers))
            write_json(cache_path, cache)  # an interrupted evaluation keeps what it scored
        rows.append({"agent": agent.name, "task": cfg["task"], "obs": cfg["obs"], "seed": cfg["seed"], "step": step} | cache[key])
    write_json(cache_path, cache)
    report = _aggregate(rows, floors, episodes, seed)
    _write_outputs(out_dir, rows, report)
    return report


def _aggregate(rows: list[dict], floors: dict, episodes: int, seed: int) -> dict:
    by_group_step = defaultdict(list)
    for row in rows:
        by_group_step[(row["task"], row["obs"], row["step"])].append(row)
    curves = defaultdict(list)
    for (task, obs, step), group in sorted(by_group_step.items()):
        d = np.array([r["mean_distance_m"] for r in group])
        curves[(task, obs)].append({
            "step": step, "seeds": len(group),
            "mean_distance_m": float(d.mean()), "std_distance_m": float(d.std()),
            "success_rate": float(np.mean([r["success_rate"] for r in group])),
            "mean_return": float(np.mean([r["mean_return"] for r in group])),
        })
    final = []
    for task, obs in sorted(curves):
        last_step = max(r["step"] for r in rows if r["task"] == task and r["obs"] == obs)
        last = [r for r in rows if r["task"] == task and r["obs"] == obs and r["step"] == last_step]
        d = np.array([r["mean_distance_m"] for r in last])
        final.append({
            "task": task, "obs": obs, "seeds": len(last), "step": last_step,
            "mean_distance_m": float(d.mean()), "std_distance_m": float(d.std()),
            "success_rate": float(np.mean([r["success_rate"] for r in last])),
            "mean_return": float(np.mean([r["mean_return"] for r in last])),
            "random_mean_distance_m": floors[task]["mean_distance_m"],
            "thesis_mean_distance_m": THESIS_MEAN_DISTANCE_M.get((task, obs)),
        })
    return {"episodes": episodes, "eval_seed": seed, "final": final, "random": floors,
            "curves": {f"{t}|{o}": c for (t, o), c in curves.items()}}


def final_table(report: dict) -> str:
    """Markdown table of the final snapshots, beside the random floor and the thesis."""
    lines = ["| task | input | seeds | steps | mean distance (m) | success | return | random agent (m) | thesis (m) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in report["final"]:
        thesis = f"{r['thesis_mean_distance_m']:.3f}" if r["thesis_mean_distance_m"] is not None else "–"
        lines.append(f"| {r['task']} | {r['obs']} | {r['seeds']} | {r['step']:,} | {r['mean_distance_m']:.3f} ± {r['std_distance_m']:.3f} "
                     f"| {r['success_rate']:.2f} | {r['mean_return']:.1f} | {r['random_mean_distance_m']:.3f} | {thesis} |")
    return "\n".join(lines)


def _write_outputs(out_dir: Path, rows: list[dict], report: dict) -> None:
    write_json(out_dir / "ppo_eval.json", report | {"snapshots": rows})
    write_csv(out_dir / "ppo_eval.csv", rows)
    with atomic_path(out_dir / "table.md") as tmp:
        tmp.write_text(final_table(report) + "\n")
    from vcrl.plots import learning_curves

    learning_curves(report, out_dir / "learning_curves.png")
