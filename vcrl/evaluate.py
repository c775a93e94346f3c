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

from vcrl.checkpoints import (
    RunError,
    agent_dirs,
    atomic_path,
    read_manifest,
    regenerated_agent_dirs,
    snapshots,
    write_csv,
    write_json,
)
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


def evaluate_policy(task: str, obs_mode: str, act, episodes: int = EVAL_EPISODES, seed: int = EVAL_SEED) -> Score:
    """Score ``act`` ((N, ...) observations -> (N, 3) actions) over ``episodes`` episodes."""
    instances = min(episodes, MAX_INSTANCES)
    batch = IiwaBatch(task, instances, obs_mode, seed=seed)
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
                      seed: int = EVAL_SEED) -> Score:
    """Score one agent snapshot on ``config["task"]`` with the observations of ``config``
    (an agent manifest's config: its ``obs`` and, for image inputs, where they come from)."""
    from vcrl.ppo import load_snapshot

    model = load_snapshot(path, device="cpu")
    expected = IiwaBatch.observation_shape(config["obs"])
    if tuple(model.observation_space.shape) != expected:
        raise RunError(f"{path} expects observations of shape {model.observation_space.shape}, "
                       f"but {config['obs']} observations have shape {expected}: the snapshot belongs to another agent")
    return evaluate_policy(config["task"], config["obs"], snapshot_actor(model), episodes, seed)


def evaluate_run(run: str | Path, episodes: int = EVAL_EPISODES, seed: int = EVAL_SEED, progress: bool = True,
                 tasks: list[str] | None = None, obs: list[str] | None = None) -> dict:
    """Score every snapshot of every agent in ``run`` (optionally only some tasks or inputs);
    write RUN/eval/ppo/*; return the report."""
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
    for task in sorted({cfg["task"] for _, cfg, _, _ in work}):
        key = f"random|{task}|{episodes}|{seed}"
        if key not in cache:
            cache[key] = asdict(evaluate_policy(task, "numeric", random_actor(seed), episodes, seed))
        floors[task] = cache[key]
    for agent, cfg, step, path in tqdm(work, desc="eval snapshots", disable=not progress, unit="snapshot"):
        score = _cached_score(cache, cache_path, run, cfg, path, episodes, seed)
        rows.append({"agent": agent.name, "task": cfg["task"], "obs": cfg["obs"], "seed": cfg["seed"], "step": step} | score)
    regenerated = _score_regenerated(run, cache, cache_path, episodes, seed, tasks, obs, progress)
    write_json(cache_path, cache)
    report = _aggregate(rows, floors, episodes, seed)
    report |= comparison(report, regenerated)
    _write_outputs(out_dir, rows, report)
    _write_comparison(run / "eval", report)
    return report


def _cached_score(cache: dict, cache_path: Path, run: Path, cfg: dict, path: Path, episodes: int, seed: int) -> dict:
    """The score of one snapshot, from the cache when this file was scored before with these settings."""
    stat = path.stat()
    key = f"{path.resolve()}|{stat.st_size}|{stat.st_mtime_ns}|{episodes}|{seed}"
    if key not in cache:
        cache[key] = asdict(evaluate_snapshot(run, cfg, path, episodes, seed))
        write_json(cache_path, cache)  # an interrupted evaluation keeps what it scored
    return cache[key]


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


# --- continual RL: regenerated agents beside the baselines (thesis 5.3, Figure 5.3, Tables 5.1/5.2) ---
OBS_ORDER = ("numeric", "features", "srl", "csrl")  # thesis 5.1
KINDS = ("baseline", "hypernetwork", "hypernetwork-noreg")  # noreg: fitted without the output regulariser


def _score_regenerated(run: Path, cache: dict, cache_path: Path, episodes: int, seed: int, tasks: list[str] | None,
                       obs: list[str] | None, progress: bool) -> list[dict]:
    """Score every agent regenerated by ``vcrl hyperfit --regenerate`` on its task (RUN/hyperfit/*/agents/*)."""
    from tqdm import tqdm

    work = []
    for directory in regenerated_agent_dirs(run):
        manifest = read_manifest(directory)
        cfg, info = manifest["config"], manifest["regenerated"]
        if (tasks and cfg["task"] not in tasks) or (obs and cfg["obs"] not in obs):
            continue
        taken = snapshots(directory)
        if not taken:
            raise RunError(f"{directory} holds no snapshot (an interrupted regeneration): rerun "
                           f"`vcrl hyperfit --run {run} --obs {cfg['obs']} --seed {info['hyperfit_seed']} --regenerate`")
        work.append((cfg, info, *taken[-1]))
    rows = []
    for cfg, info, step, path in tqdm(work, desc="eval regenerated agents", disable=not progress, unit="agent"):
        score = _cached_score(cache, cache_path, run, cfg, path, episodes, seed)
        rows.append({"fit": info["fit"], "task": cfg["task"], "obs": cfg["obs"], "hyperfit_seed": info["hyperfit_seed"],
                     "kind": "hypernetwork" if info["regulariser"] else "hypernetwork-noreg",
                     "source_agent": info["source_agent"], "step": step,
                     "weight_relative_error": info["weight_match"]["relative_error"]} | score)
    return rows


def _obs_key(obs: str) -> tuple:
    return (OBS_ORDER.index(obs) if obs in OBS_ORDER else len(OBS_ORDER), obs)


def agent_label(obs: str, kind: str) -> str:
    """How a group of agents is named in the tables: the input, plus the kind unless a baseline."""
    return obs if kind == "baseline" else f"{obs} {kind}"


def comparison(report: dict, regenerated: list[dict]) -> dict:
    """Baselines, hypernetwork agents and the random agent side by side, and the ratio matrices.

    ``comparison``: per task, input and kind the mean and std distance over seeds (baselines:
    PPO seeds at their final snapshot; hypernetwork agents: hypernetwork seeds). ``ratios``:
    per task, cell [row][col] = distance_col / distance_row (thesis Tables 5.1 and 5.2, so a
    better row agent gives more than 1).
    """
    groups = [{"task": r["task"], "obs": r["obs"], "kind": "baseline", "seeds": r["seeds"],
               "mean_distance_m": r["mean_distance_m"], "std_distance_m": r["std_distance_m"], "success_rate": r["success_rate"]}
              for r in report["final"]]
    by_group = defaultdict(list)
    for row in regenerated:
        by_group[(row["task"], row["obs"], row["kind"])].append(row)
    for (task, obs, kind), rows in by_group.items():
        d = np.array([r["mean_distance_m"] for r in rows])
        groups.append({"task": task, "obs": obs, "kind": kind, "seeds": len(rows), "mean_distance_m": float(d.mean()),
                       "std_distance_m": float(d.std()), "success_rate": float(np.mean([r["success_rate"] for r in rows]))})
    groups.sort(key=lambda g: (g["task"] != "reaching", g["task"], _obs_key(g["obs"]), KINDS.index(g["kind"])))
    ratios = {}
    for task in sorted({g["task"] for g in groups}, key=lambda t: (t != "reaching", t)):
        mine = [g for g in groups if g["task"] == task]
        d = np.array([g["mean_distance_m"] for g in mine])
        ratios[task] = {"agents": [agent_label(g["obs"], g["kind"]) for g in mine], "seeds": [g["seeds"] for g in mine],
                        "mean_distance_m": d.tolist(), "std_distance_m": [g["std_distance_m"] for g in mine],
                        "matrix": (d[None, :] / d[:, None]).tolist()}
    return {"hypernetwork": regenerated, "comparison": groups, "ratios": ratios}


def ratio_tables(report: dict) -> str:
    """Markdown ratio matrices per task, like thesis Tables 5.1 and 5.2."""
    lines = ["# Final performance ratios (like thesis Tables 5.1 and 5.2)", "",
             ("Cell (row, column) = mean distance of the column agent / mean distance of the row agent: above 100 % the "
              "row agent is better. Distances are mean ± std over seeds (baselines: PPO seeds at their final snapshot; "
              f"hypernetwork agents: hypernetwork seeds), {report['episodes']} episodes each.")]
    for task, table in report["ratios"].items():
        agents = table["agents"]
        lines += ["", f"## {task}", "", "| agent | seeds | mean distance (m) | " + " | ".join(agents) + " |",
                  "|---|---|---|" + "---|" * len(agents)]
        for i, agent in enumerate(agents):
            cells = " | ".join(f"{100 * v:.1f}%" for v in table["matrix"][i])
            lines.append(f"| {agent} | {table['seeds'][i]} | {table['mean_distance_m'][i]:.3f} ± {table['std_distance_m'][i]:.3f} | {cells} |")
    return "\n".join(lines)


def _write_comparison(out_dir: Path, report: dict) -> None:
    if report["hypernetwork"]:
        write_csv(out_dir / "hyperfit_eval.csv", report["hypernetwork"])
    with atomic_path(out_dir / "ratios.md") as tmp:
        tmp.write_text(ratio_tables(report) + "\n")
    for task, table in report["ratios"].items():
        write_csv(out_dir / f"ratios_{task}.csv", [
            {"agent": agent, "seeds": table["seeds"][i], "mean_distance_m": table["mean_distance_m"][i],
             "std_distance_m": table["std_distance_m"][i],
             **{f"ratio_vs_{other.replace(' ', '_')}": table["matrix"][i][j] for j, other in enumerate(table["agents"])}}
            for i, agent in enumerate(table["agents"])])
    from vcrl.plots import comparison_bars

    comparison_bars(report, out_dir / "comparison.png")
